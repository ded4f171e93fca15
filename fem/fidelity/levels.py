"""Named fidelity levels: one base 3D scene, resampled to what a run can afford.

A campaign screens thousands of seeds and can afford seconds per design; a
final design deserves the paper's mesh or finer. A level states what it
models, its grid, the linear solver and its tolerance, the optimiser's
iteration cap and the pressure model; :func:`level` builds it from a base 3D
scene (``experiments/scenes/gripper.toml``: the paper's half-model, 50 x 50 x
100 mm at 2 mm, 25 x 25 x 50 hexes) and :func:`resample_design` moves a design
between levels (:mod:`fem.fidelity.resample`: conservative cell averaging, extrusion
and section).

======  ===========================  ==================  ===========  ========
level   models                       grid (gripper)      solver tol   max_iter
======  ===========================  ==================  ===========  ========
2d      plane-strain (x, z) section  25 x 50 quads       1e-10 (*)    150
4mm     3D, 4 mm hexes               12 x 12 x 25        1e-8         150
2mm     3D, the paper mesh           25 x 25 x 50        3e-8 (**)    200
1mm     3D, 1 mm hexes               50 x 50 x 100       3e-8 (**)    300
======  ===========================  ==================  ===========  ========

(*) a float64 factor: the solve is exact, 1e-10 is the backward-error check.
(**) the multigrid CG's relative residual (the solver ``'auto'``, below).

What each level models
----------------------
* ``2d``: the section of :mod:`fem.fidelity.section` at 2 mm, thickness ``L_y``:
  valid for designs extruded along y (the CPPN patterns are), with sealed end
  caps (no leak through y = 0 and y = L_y) and ``eps_yy = 0``, which makes it
  stiffer than the 3D body with free ends (by up to ``1/(1 - nu^2) = 1.25``
  for nu = 0.45 where the structure bends in the section).
* ``4mm``, ``2mm``, ``1mm``: the 3D scene on grids of those element sizes
  (:mod:`fem.fidelity.regrid`); ``4mm`` reproduces ``experiments/scenes/gripper_4mm.toml``
  (12 x 12 x 25 hexes of 4.17 x 4.17 x 4 mm), ``2mm`` is ``gripper.toml`` itself,
  ``1mm`` has 250,000 hexes (788,103 dofs).

Lengths
-------
The filter radius and the Darcy drainage length are physical (mm): every level
filters the base's 3 mm, except where its mesh cannot resolve it, where the
floor ``1.5 h`` binds (4 mm: 6 mm, the neighbour set of ``gripper_4mm.toml``; a
3 mm cone on 4.17 mm elements would reach no neighbour, an identity filter, and
checkerboards). Likewise the drainage length is the base's 4 mm floored at two
elements (4 mm: 8 mm). See :mod:`fem.fidelity.regrid`.

Solver tolerance
----------------
The 2d and 4mm levels use the direct solver (:mod:`fem.solve.direct`), robust to
the 1e6 modulus contrast of crisp designs. The tolerance is the relative residual
the solve reaches: in 3D a float32 factor refined by CG in float64 to
``refine_tol = 1e-8`` (the solver's default, with which the peer values and
gradient checks of the README were measured). Loosening it buys nothing: on the
4 mm mesh (a CPPN start) the elastic solve took 2 refinement steps at both 1e-8
and 1e-6, in the same time, and the factorisation dominates; so the coarse 3D
level keeps it and stays ``gripper_4mm.toml``. In 2D (2,652 dofs) a float64
factor costs milliseconds, so the solve is exact. The 2mm and 1mm levels say
``'auto'``: the multigrid CG (:mod:`fem.solve.multigrid`) for every system of
50,000 dofs or more, at its default relative residual of 3e-8, the direct
factor below (at 2 mm the Darcy system's 29,400 dofs); a direct factor of the
1 mm system would not fit in memory.

Iteration caps
--------------
Measured with the linear cost (n = 1, move 0.1): on the 4 mm linear set (20
CPPN starts, ``runs/paper/4mm/lin``) the median run had 95 % of its cost
improvement by iteration 60 and 99 % by about 105, with 150 as that set's cap;
on the 2D section (six starts, ``default_rng([2024, d])``, d = 0-5, cap 400)
the median reached 95 % by iteration 59 and 99 % by 143, and four of the six
converged at 204-230. Both coarse levels get 150: in the iterations the 2D
section settles no faster than the 4 mm mesh (it has the paper mesh's in-plane
resolution), it is only 5-10 times cheaper per iteration. Finer 3D meshes
resolve finer members that take longer to settle: 200 at 2 mm (the
optimiser's default), 300 at 1 mm (16 s an iteration with the multigrid CG; the direct factor had not finished
one in 14 minutes, with 14 GB resident).

Memory
------
Every scene is checked against the machine's memory before anything is built
(:meth:`fem.mesh.grid.Grid.check_memory`), for the solver the scene names. The
2 mm and 1 mm levels say ``'auto'``, which is the multigrid CG on these grids: the
1 mm level is estimated at 4.8 GB (stencil assembly, the multigrid's levels, the
Darcy problem, the filter; ``experiments/bench/level_1mm.json`` measured a 3.6 GB
peak and 16 s per iteration), the 2 mm level at 2.3 GB (1.53 GB measured). With
the direct solver the 1 mm level would be estimated at 20 GB (a float64 factor
bounded at 14.6 GB; a float32 factor once measured 14 GB resident and over 14
minutes per iteration).

Pressure model
--------------
Every level keeps the Darcy model by default (``pressure='darcy'``): the
paper's costs penalise its energy loss, and sealing, which the lab's vacuum
depends on, exists only through it. ``pressure='fixed'`` replaces it with the
load of a membrane sealing the vacuum face (:mod:`fem.physics.sealed_load`), a
design-independent load with the Darcy load's resultant; it allows the
``'unpen'`` and ``'compliance'`` costs only.
"""

from __future__ import annotations

from collections.abc import Mapping
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from fem.errors import FemError
from fem.fidelity.regrid import regrid_scene_dict, scene_grid
from fem.fidelity.resample import resample_design
from fem.fidelity.section import section_scene_dict
from fem.optim.optimize import Settings
from fem.physics.sealed_load import sealed_scene_dict
from fem.scene import Scene, load_scene, scene_from_dict
from fem.solve import SolverOption

__all__ = ["LEVELS", "PRESSURE_MODELS", "FidelityLevel", "LevelSetup", "describe_levels", "extrusion_level",
           "get_level", "level", "level_scene_dict", "resample_design"]

#: ``'darcy'``: the design-dependent Darcy pressure load; ``'fixed'``: the sealed-membrane load of the vacuum face.
PRESSURE_MODELS = ("darcy", "fixed")


@dataclass(frozen=True)
class FidelityLevel:
    """One rung of the fidelity ladder.

    Parameters
    ----------
    name : str
        ``'2d'``, ``'4mm'``, ``'2mm'`` or ``'1mm'``.
    dimension : int
        2 (the plane-strain section) or 3.
    element_size_mm : float
        Target element size; an axis of length ``L`` gets ``floor(L / h)`` elements of ``L / n`` mm.
    max_iter : int
        The optimiser's iteration cap on this level.
    solver : option
        Linear solver of the elastic and the pressure problem (``'direct'``, ``('direct', {...})``, or ``'auto'``:
        the multigrid CG for systems of 50,000 dofs and more, the direct factor below; :mod:`fem.solve`).
    solver_tol : float
        The relative residual the elastic solve reaches (a float64 factor: the backward error).
    pressure : {'darcy', 'fixed'}
        The default pressure model.
    models : str
        What the level models, in one sentence.
    """

    name: str
    dimension: int
    element_size_mm: float
    max_iter: int
    solver: SolverOption
    solver_tol: float
    pressure: str = "darcy"
    models: str = ""


#: The levels, coarsest (cheapest) first.
LEVELS: dict[str, FidelityLevel] = {lv.name: lv for lv in (
    FidelityLevel("2d", 2, 2.0, 150, ("direct", {"precision": "double"}), 1e-10, "darcy",
                  "2D plane-strain (x, z) section at 2 mm, thickness = depth: an extruded design with sealed ends"),
    FidelityLevel("4mm", 3, 4.0, 150, "direct", 1e-8, "darcy", "3D at 4 mm (12 x 12 x 25 hexes on the gripper)"),
    FidelityLevel("2mm", 3, 2.0, 200, "auto", 3e-8, "darcy", "3D at 2 mm, the paper mesh (25 x 25 x 50 hexes)"),
    FidelityLevel("1mm", 3, 1.0, 300, "auto", 3e-8, "darcy", "3D at 1 mm (50 x 50 x 100 = 250,000 hexes)"),
)}


def get_level(name: str) -> FidelityLevel:
    """The level called ``name``; an unknown name is a :class:`FemError` listing the valid ones."""
    if name not in LEVELS:
        raise FemError(f"fidelity level {name!r} is unknown; choose one of {', '.join(LEVELS)}")
    return LEVELS[name]


def extrusion_level(name: str) -> FidelityLevel:
    """The 3D level a design of level ``name`` is extruded to: itself when 3D, else the 3D level of its element size."""
    lv = get_level(name)
    if lv.dimension == 3:
        return lv
    for other in LEVELS.values():
        if other.dimension == 3 and other.element_size_mm == lv.element_size_mm:
            return other
    raise FemError(f"fidelity level {name!r} has no 3D level of its element size")  # pragma: no cover


def _base_dict(base: Scene | Mapping[str, Any] | str | Path) -> dict:
    if isinstance(base, Scene):
        return dict(base.raw)
    if isinstance(base, Mapping):
        return dict(base)
    return dict(load_scene(base).raw)


def _with_solver(data: dict, option: SolverOption) -> dict:
    value = option if isinstance(option, str) else [option[0], dict(option[1])]
    data["elasticity"] = {**data["elasticity"], "solver": value}
    if "darcy" in data:
        data["darcy"] = {**data["darcy"], "solver": value}
    return data


def level_scene_dict(name: str, base: Scene | Mapping[str, Any] | str | Path, pressure: str | None = None) -> dict:
    """The scene dictionary of level ``name`` built from a base 3D scene (a Scene, its dict, or a TOML path).

    The steps: regrid to the level's element size (:func:`fem.fidelity.regrid.regrid_scene_dict`), the
    section for 2D levels (:func:`fem.fidelity.section.section_scene_dict`), the level's solver, then the
    fixed pressure load if asked (:func:`fem.physics.sealed_load.sealed_scene_dict`). A level whose grid
    and solver are the base's keeps the base's name; others are named ``<base>_<level>``.
    """
    lv = get_level(name)
    pressure = lv.pressure if pressure is None else pressure
    if pressure not in PRESSURE_MODELS:
        raise FemError(f"fidelity pressure model {pressure!r} is unknown; choose one of {', '.join(PRESSURE_MODELS)}")
    data = _base_dict(base)
    if data.get("dimension") != 3:
        raise FemError(f"fidelity levels are built from a 3D base scene; {data.get('name', 'the scene')!r} has "
                       f"dimension {data.get('dimension')!r} (use experiments/scenes/gripper.toml)")
    base_grid = scene_grid(data)
    out = regrid_scene_dict(data, lv.element_size_mm)
    if lv.dimension == 2:
        out = section_scene_dict(out)
    before = (out["elasticity"].get("solver", "direct"), (out.get("darcy") or {}).get("solver", "direct"))
    out = _with_solver(out, lv.solver)
    after = (out["elasticity"]["solver"], (out.get("darcy") or {}).get("solver", "direct"))
    if pressure == "fixed":
        out = sealed_scene_dict(out)
    same = lv.dimension == 3 and scene_grid(out).shape == base_grid.shape and before == after and pressure == "darcy"
    base_name = str(data.get("name", "scene"))
    if not same:
        suffix = name if pressure == "darcy" else f"{name}_fixed"
        out["name"] = f"{base_name}_{suffix}"
        text = str(data.get("description", "")).strip()
        what = lv.models + ("; fixed sealed-membrane pressure load" if pressure == "fixed" else "")
        out["description"] = f"{text} [fidelity level {name}: {what}]".strip()
    return out


@dataclass(frozen=True)
class LevelSetup:
    """A level resolved on a base scene: the validated scene and the optimiser settings.

    Attributes
    ----------
    level : FidelityLevel
    scene : Scene
    settings : Settings
        The level's ``max_iter`` under the caller's table (which wins where it names a key).
    pressure : str
        The pressure model in use.
    """

    level: FidelityLevel
    scene: Scene
    settings: Settings
    pressure: str

    def summary(self) -> dict:
        """JSON-ready description: level, what it models, grid, element size, solver, caps, pressure."""
        g = self.scene.grid
        return {"level": self.level.name, "models": self.level.models, "dimension": g.dim,
                "shape": list(g.shape), "element_size_mm": list(g.h), "n_elements": g.n_elements,
                "n_dofs": g.n_dofs, "filter_radius_mm": self.scene.filter_radius_mm,
                "solver": self.level.solver if isinstance(self.level.solver, str) else list(self.level.solver),
                "solver_tol": self.level.solver_tol, "max_iter": self.settings.max_iter,
                "pressure": self.pressure, "scene": self.scene.name}


def level(name: str, base_scene: Scene | Mapping[str, Any] | str | Path, settings: Mapping[str, Any] | None = None,
          pressure: str | None = None) -> LevelSetup:
    """Build fidelity level ``name`` from a base 3D scene.

    Parameters
    ----------
    name : str
        A key of :data:`LEVELS`; anything else is a :class:`FemError` listing them.
    base_scene : Scene, dict or path
        The base 3D scene (its ``raw`` dictionary is resampled, never changed).
    settings : mapping, optional
        An ``[optimize]`` table (:meth:`fem.optim.optimize.Settings.from_dict`); keys it names win over
        the level's (``max_iter``).
    pressure : {'darcy', 'fixed'}, optional
        Override of the level's pressure model.

    Returns
    -------
    LevelSetup
        ``.scene`` (a validated :class:`~fem.scene.Scene`) and ``.settings``.
    """
    lv = get_level(name)
    pressure = lv.pressure if pressure is None else pressure
    scene = scene_from_dict(level_scene_dict(name, _base_dict(base_scene), pressure))
    table = {"max_iter": lv.max_iter, **dict(settings or {})}
    opt = Settings.from_dict(table, f"optimize (fidelity level {name})")
    if pressure == "fixed" and opt.cost in ("lin", "exp"):
        raise FemError(f"fidelity level {name} with pressure = 'fixed' has no Darcy model, so cost {opt.cost!r} "
                       "(an energy-loss penalty) is undefined; use cost 'unpen' or 'compliance', or pressure 'darcy'")
    return LevelSetup(lv, scene, opt, pressure)


def describe_levels() -> str:
    """A printable table of the levels (name, dimension, element size, solver tolerance, cap, what it models)."""
    rows = [f"{'level':<6} {'dim':>3} {'h (mm)':>7} {'tol':>7} {'max_iter':>8}  models"]
    for lv in LEVELS.values():
        rows.append(f"{lv.name:<6} {lv.dimension:>3} {lv.element_size_mm:>7g} {lv.solver_tol:>7.0e} "
                    f"{lv.max_iter:>8}  {lv.models}")
    return "\n".join(rows)
