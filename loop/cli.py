"""The ``gripforge`` command line.

Every mistake a user can make (a scene, a design file, a path) ends in one
line on stderr and a non-zero exit code, never a traceback.
"""

from __future__ import annotations

import argparse
import errno
import importlib
import json
import sys
from collections.abc import Callable, Sequence
from pathlib import Path

import numpy as np

from fem.errors import FemError, GripforgeError

#: The one base of the three packages' error types (FemError, SurrogateError, LoopError): a mistake a user can
#: make, printed in one line.
USER_ERRORS: tuple[type[Exception], ...] = (GripforgeError,)


def load_design_file(path: str | Path, n_materials: int, option: str = "--design") -> np.ndarray:
    """Read the design variables of a ``design.npz`` (key ``x``, shape ``(m, ...)``)."""
    from fem.output.io import read_npz_array

    x = read_npz_array(path, "x", option)
    if x.ndim == 0 or x.shape[0] != n_materials:
        raise FemError(f"{option} {path}: holds {x.shape[0] if x.ndim else 0} material field(s), "
                       f"the scene has {n_materials}")
    return x


def cmd_analyze(args: argparse.Namespace) -> int:
    """One analysis at the scene's initial design (or the given one)."""
    from fem.analysis import Model
    from fem.output.io import json_safe
    from fem.scene import load_scene

    scene = with_solver(load_scene(args.scene), args.solver)
    model = Model(scene)
    x = scene.uniform_design() if args.design is None else load_design_file(args.design, scene.n_materials)
    ev = model.evaluate(x, gradients=("strain_energy", "output_displacement") if args.gradients else ())
    out = {"scene": scene.name, "n_elements": scene.grid.n_elements, "n_dofs": scene.grid.n_dofs, **ev.summary()}
    if scene.output is not None:  # positive when the gripper closes, as result.json records it
        out["closing_displacement_mm"] = scene.output.closing_sign * ev.output_displacement_mm
    if args.json:
        print(json.dumps(json_safe(out), indent=2, allow_nan=False))  # JSON has no NaN: a missing value is null
    else:
        print(f"scene {scene.name}: {scene.grid.n_elements} elements, {scene.grid.n_dofs} dofs")
        print(f"  strain energy SE      {ev.strain_energy_mJ:.6e} mJ (structure {ev.structural_strain_energy_mJ:.6e}, "
              f"output spring {ev.spring_energy_mJ:.6e})")
        print(f"  output displacement D {ev.output_displacement_mm:.6e} mm"
              + (f" (closing {out['closing_displacement_mm']:.6e} mm)" if "closing_displacement_mm" in out else ""))
        print(f"  energy loss EL        {ev.energy_loss:.6e} ({ev.energy_loss_W:.6e} W)")
        print("  volume fractions      " + ", ".join(f"{v:.4f}" for v in ev.volume_fractions))
        for s in ev.solves:
            print(f"  solve {s['method']}: residual {s['relative_residual']:.1e}, "
                  f"setup {s['setup_seconds']:.2f} s, solve {s['seconds']:.2f} s")
        print(f"  {'converged' if ev.converged else 'NOT converged: ' + ev.reason} in {ev.seconds:.2f} s")
    return 0 if ev.converged else 1


def with_solver(scene, solver: str | None):
    """``scene`` with ``solver`` ('direct' or 'mg', default options) for the elastic and the Darcy system
    (None: the scene's own)."""
    if solver is None:
        return scene
    import dataclasses

    return dataclasses.replace(scene, elastic_solver=solver, pressure_solver=solver)


def load_settings(path: str | None, overrides: dict, defaults: dict | None = None, scene=None):
    """Optimiser settings: ``defaults`` (a fidelity level's), a TOML file's ``[optimize]`` table, then overrides.

    Without a cost anywhere, ``scene`` picks it (:func:`fem.optim.optimize.default_cost`).
    """
    from fem.config import read_table_file
    from fem.optim.optimize import Settings, default_cost

    table: dict = dict(defaults or {})
    if path is not None:
        table.update(read_table_file(Path(path), "optimize", "--settings"))
    table.update({k: v for k, v in overrides.items() if v is not None})
    if "cost" not in table and scene is not None:
        table["cost"] = default_cost(scene)
    return Settings.from_dict(table)


#: Statuses of a run that found a design (exit 0); the others exit 1.
GOOD_STATUSES = ("converged", "max_iter", "stalled")


def _print_run(status: str, reason: str, cost, initial, iterations: int, seconds: float, se, d, el,
               out: Path) -> None:
    def num(v) -> str:
        return "n/a" if v is None else f"{v:.6g}"

    print(f"{status}: {reason}")
    print(f"  cost {num(cost)} (initial {num(initial)}) after {iterations} iterations, {seconds:.1f} s")
    print(f"  SE {num(se)} mJ, D {num(d)} mm, EL {num(el)}")
    print(f"  run folder: {out}")


def cmd_optimize(args: argparse.Namespace) -> int:
    """Optimise a scene's design and write the run folder."""
    from fem.analysis import Model
    from fem.optim.optimize import optimize
    from fem.output.run_folder import RunFolder, write_run
    from fem.scene import load_scene
    from loop.defaults import under_runs

    scene = load_scene(args.scene)
    defaults = {}
    if args.level is not None:  # the scene is the base of a fidelity level (fem.fidelity.levels)
        from fem.fidelity.levels import level

        setup = level(args.level, scene)
        scene, defaults = setup.scene, {"max_iter": setup.level.max_iter}
    scene = with_solver(scene, args.solver)
    settings = load_settings(args.settings, {"cost": args.cost, "n": args.n, "max_iter": args.max_iter,
                                             "move": args.move, "optimizer": args.optimizer}, defaults, scene)
    out = Path(args.out) if args.out else under_runs(scene.name)
    folder = RunFolder(out, overwrite=args.overwrite)
    folder.check(scene, settings)  # another run's folder is refused before the model is built
    model = Model(scene)
    x0 = scene.uniform_design() if args.init is None else load_design_file(args.init, scene.n_materials, "--init")
    if args.level is not None and x0.shape[1:] != scene.grid.shape and x0.ndim in (3, 4):
        from fem.fidelity.levels import resample_design

        print(f"--init {args.init}: resampled from grid {x0.shape[1:]} to the level's {scene.grid.shape}")
        x0 = resample_design(x0, x0.shape[1:], scene.grid)
    x0 = model.check_design(x0, f"--init {args.init}" if args.init else "initial design")
    folder.check(scene, settings, x0)
    done = None if args.overwrite else folder.finished_result(settings)
    if done is not None:
        print(f"already finished: {out} holds this run ({done.get('iterations')} iterations); nothing to do "
              "(a larger --max-iter continues a run stopped at its cap; --overwrite starts it over)")
        _print_run(done.get("status", "?"), done.get("reason", ""), done.get("cost"), done.get("initial_cost"),
                   int(done.get("iterations") or 0), float(done.get("seconds") or 0.0),
                   done.get("strain_energy_mJ"), done.get("output_displacement_mm"), done.get("energy_loss"), out)
        return 0 if done.get("status") in GOOD_STATUSES else 1
    try:
        folder.start(scene, settings, x0)
        design = optimize(scene, x0, settings, out_dir=out, model=model)
        write_run(out, model, design, settings, x0)
    except BaseException:
        folder.discard()  # a run that could not even start leaves no folder behind
        raise
    ev = design.evaluation
    _print_run(design.status, design.reason, design.cost_value, design.initial_cost, design.iterations,
               design.seconds, ev.strain_energy_mJ, None if scene.output is None else ev.output_displacement_mm,
               ev.energy_loss, out)
    return 0 if design.status in GOOD_STATUSES else 1


SOLVER_CHOICES = ("direct", "mg")
SOLVER_HELP = ("linear solver of the elastic and the Darcy system with its default options, instead of the scene's: "
               "'direct' (sparse Cholesky) or 'mg' (multigrid-preconditioned CG)")

#: Modules of :mod:`loop.commands` whose ``register(subparsers)`` adds more sub-commands.
COMMAND_MODULES: tuple[str, ...] = ("loop.commands.export", "loop.commands.baseline", "loop.commands.surrogate",
                                      "loop.commands.lab", "loop.commands.campaign")


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(prog="gripforge", description=__doc__.splitlines()[0])
    sub = parser.add_subparsers(dest="command", required=True)
    p = sub.add_parser("analyze", help="one Darcy + elastic analysis of a scene")
    p.add_argument("scene", help="scene file (TOML)")
    p.add_argument("--design", help="design.npz with the variables 'x' (default: the scene's uniform design)")
    p.add_argument("--json", action="store_true", help="print one JSON object")
    p.add_argument("--gradients", action="store_true", help="also compute the adjoint gradients of SE and D")
    p.add_argument("--solver", choices=SOLVER_CHOICES, help=SOLVER_HELP)
    p.set_defaults(func=cmd_analyze)

    p = sub.add_parser("optimize", help="topology optimisation of a scene (resumes a run folder's checkpoint)")
    p.add_argument("scene", help="scene file (TOML)")
    start = p.add_mutually_exclusive_group()
    start.add_argument("--init", help="design.npz whose 'x' is the initial design")
    start.add_argument("--uniform", action="store_true", help="start from the scene's uniform design (default)")
    p.add_argument("--out", help="run folder (default runs/<scene name> under the current folder); the same "
                                 "run resumes there, a folder holding a run of another scene, settings or start "
                                 "is refused (see --overwrite)")
    p.add_argument("--overwrite", action="store_true",
                   help="replace the run in --out even if its scene or settings differ (its run files are removed)")
    p.add_argument("--settings", help="TOML file with an [optimize] table")
    p.add_argument("--cost", choices=("compliance", "unpen", "lin", "exp"),
                   help="cost function; by default it follows the scene: 'lin' with an [output] edge and a "
                        "[darcy] model, 'unpen' with an output but no Darcy model, 'compliance' without an output")
    p.add_argument("--n", type=float, help="strain-energy exponent of the cost")
    p.add_argument("--max-iter", type=int, dest="max_iter")
    p.add_argument("--move", type=float, help="MMA move limit in (0, 1]")
    p.add_argument("--optimizer", choices=("mma", "nlopt_mma", "nlopt_ccsaq"))
    p.add_argument("--level", help="fidelity level built from the (3D) scene: 2d, 4mm, 2mm or 1mm (fem.fidelity); "
                                   "sets the grid, solver and iteration cap, and resamples --init to it")
    p.add_argument("--solver", choices=SOLVER_CHOICES, help=SOLVER_HELP + " (after --level)")
    p.set_defaults(func=cmd_optimize)
    for name in COMMAND_MODULES:
        importlib.import_module(name).register(sub)
    return parser


def _os_hint(exc: OSError) -> str:
    """What to do about an :class:`OSError`, by its errno."""
    if exc.errno in (errno.ENOSPC, errno.EDQUOT):
        return "; free some space or write to another folder"
    if exc.errno in (errno.EACCES, errno.EPERM, errno.EROFS):
        return "; the folder is not writable: choose another output folder"
    return ""


def main(argv: Sequence[str] | None = None) -> int:
    parser = build_parser()
    args = parser.parse_args(argv)
    func: Callable[[argparse.Namespace], int] = args.func
    try:
        return func(args)
    except USER_ERRORS as exc:
        print(f"gripforge {args.command}: error: {exc}", file=sys.stderr)
        return 2
    except OSError as exc:  # last resort: a read-only or full folder, a vanished file
        from fem.output.io import describe_os_error

        print(f"gripforge {args.command}: error: {describe_os_error(exc)}{_os_hint(exc)}", file=sys.stderr)
        return 2
    except MemoryError:
        print(f"gripforge {args.command}: error: out of memory; use a coarser grid or a smaller problem",
              file=sys.stderr)
        return 2
    except KeyboardInterrupt:
        print(f"gripforge {args.command}: interrupted", file=sys.stderr)
        return 130


if __name__ == "__main__":  # pragma: no cover
    sys.exit(main())
