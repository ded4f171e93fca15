"""Put committed designs of a baseline set back into its run folder, so that an unfinished set resumes where it was.

Usage::

    python experiments/paper/restore_results.py RESULTS_SET_DIR CONFIG [--level LEVEL] [--out RUNS]

for example ``python experiments/paper/restore_results.py experiments/paper/results/paper-reading/2mm/lin
experiments/paper/reading/lin.toml``, then ``gripforge baseline experiments/paper/reading/lin.toml`` runs only the
designs that are not committed. A paper-mesh set takes longer than one sitting of this project's machine, and run
folders do not outlive the machine; :mod:`commit_results` commits each finished design's ``result.json``,
``baseline.json``, ``config.json`` and its design variables ``x``. This script rebuilds the rest of the run folder
``runs/<...>/<level>/<set>/design_<dd>/`` that the set's tables and pictures read: one analysis of ``x`` on the
set's scene gives the filtered densities ``r``, the material map and the pressure, and the start ``x_init`` is the
set's own CPPN pattern of that design (the same seed and genome as the run). A design whose run folder already has
``result.json`` is left alone. Prints what it restored as JSON.
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

ROOT = Path(__file__).resolve().parents[2]
sys.path.insert(0, str(ROOT))

from experiments.bench.machine import emit, repo_relative  # noqa: E402

#: The small files of a committed design, copied back as they are.
COPIED = ("result.json", "baseline.json", "config.json")


def restore_design(cfg, model, committed: Path, d: int) -> None:
    """Rebuild the run folder of design ``d`` from its committed folder."""
    from fem.output.io import atomic_write_json, atomic_write_text
    from fem.output.run_folder import save_design_npz, threshold_volumes
    from loop.baseline.run import initial_variables
    from loop.cli import load_design_file

    x = load_design_file(committed / "design.npz", model.scene.n_materials)
    x_init, _, genome = initial_variables(cfg, model.scene, d)
    ev = model.evaluate(x, gradients=())
    ddir = cfg.design_dir(d)
    ddir.mkdir(parents=True, exist_ok=True)
    if genome is not None:
        atomic_write_text(ddir / "genome.json", genome.to_json(indent=2) + "\n")
    for name in COPIED:
        if (committed / name).is_file():
            atomic_write_json(ddir / name, json.loads((committed / name).read_text()))
    save_design_npz(ddir / "design.npz", model, x, ev, x_init, threshold_volumes(model, ev.r)[0])


def main(argv: list[str] | None = None) -> int:
    from fem.analysis import Model
    from loop.baseline.config import load_config, set_scene

    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("results_set", help="the committed set, e.g. experiments/paper/results/paper-reading/2mm/lin")
    parser.add_argument("config", help="the set's config, e.g. experiments/paper/reading/lin.toml")
    parser.add_argument("--level", help="the fidelity level of the set (default: the config's)")
    parser.add_argument("--out", help="output root of the runs (default: the config's 'out', as for gripforge "
                        "baseline)")
    args = parser.parse_args(argv)
    src = Path(args.results_set)
    if not src.is_dir():
        parser.error(f"{args.results_set}: no such folder; name a committed set (experiments/paper/results/...)")
    cfg = load_config(args.config, level=args.level, out=args.out)
    if not (src / "set.json").is_file() or json.loads((src / "set.json").read_text()).get("name") != cfg.name:
        parser.error(f"{args.results_set}: its set.json is not the set {cfg.name!r} of {args.config}")
    model, restored, present = None, [], []
    for committed in sorted(src.glob("design_*")):
        if not ((committed / "result.json").is_file() and (committed / "design.npz").is_file()):
            continue
        d = int(committed.name.removeprefix("design_"))
        if (cfg.design_dir(d) / "result.json").is_file():
            present.append(committed.name)
            continue
        model = model or Model(set_scene(cfg.scene_path))
        restore_design(cfg, model, committed, d)
        restored.append(committed.name)
    emit({"from": repo_relative(src), "to": repo_relative(cfg.set_dir), "restored": restored,
          "already_there": present}, None)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
