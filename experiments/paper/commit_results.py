"""Copy a finished baseline set from its run folder into the committed results, in the layout the tests re-check.

Usage::

    python experiments/paper/commit_results.py RUN_SET_DIR RESULTS_SET_DIR [--also-root CLONE ...]

for example ``python experiments/paper/commit_results.py runs/paper-reading/2mm/lin
experiments/paper/results/paper-reading/2mm/lin``. Copies the set's ``table.csv``, ``table.md``,
``summary.json``, ``set.json`` and ``sheet.png`` (those the run has written: a set still running has none), the
level's ``pareto.png`` and ``sets.md``, and for every finished design ``design_<dd>/result.json``,
``baseline.json``, ``config.json`` and ``design.npz`` holding the design variables ``x`` alone (float64,
compressed), so that ``gripforge analyze SCENE --design .../design.npz`` reproduces the row and
:mod:`restore_results` can put the design back into a run folder. A design folder without ``result.json``
(unfinished) is left out and named. Machine paths in the copied JSON are written relative to the repository, or
to a clone of it named by ``--also-root`` (a long set runs from a clone, so that edits to the repository do not
reach it). Prints what it copied as JSON.
"""

from __future__ import annotations

import argparse
import json
import shutil
import sys
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[2]
sys.path.insert(0, str(ROOT))

from experiments.bench.machine import emit, repo_relative  # noqa: E402

SET_FILES = ("table.csv", "table.md", "summary.json", "set.json", "sheet.png")
LEVEL_FILES = ("pareto.png", "sets.md")


#: The small files of a finished design, copied beside its design variables.
DESIGN_FILES = ("result.json", "baseline.json", "config.json")


def relative_paths(value, roots: tuple[Path, ...]):
    """``value`` with every string that is an absolute path inside one of ``roots`` made relative to it."""
    if isinstance(value, dict):
        return {k: relative_paths(v, roots) for k, v in value.items()}
    if isinstance(value, list):
        return [relative_paths(v, roots) for v in value]
    if isinstance(value, str) and value.startswith("/"):
        for root in roots:
            if Path(value).is_relative_to(root):
                return str(Path(value).relative_to(root))
    return value


def copy_json(src: Path, dst: Path, roots: tuple[Path, ...] = (ROOT,)) -> None:
    from fem.output.io import atomic_write_json

    atomic_write_json(dst, relative_paths(json.loads(src.read_text()), roots))


def main(argv: list[str] | None = None) -> int:
    from fem.output.io import atomic_save_npz

    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("run_set", help="the set's run folder, e.g. runs/paper-reading/2mm/lin")
    parser.add_argument("results_set", help="where it is committed, e.g. experiments/paper/results/paper-reading/2mm/"
                        "lin")
    parser.add_argument("--also-root", action="append", default=[], metavar="CLONE",
                        help="another checkout of the repository the set ran from (repeatable): paths inside it are "
                        "written relative to it too")
    args = parser.parse_args(argv)
    src, dst = Path(args.run_set).resolve(), Path(args.results_set).resolve()
    roots = (ROOT, *(Path(r).resolve() for r in args.also_root))
    if not (src / "set.json").is_file():
        parser.error(f"{args.run_set}: no set.json; is it a baseline set folder (runs/<...>/<level>/<set>)?")
    dst.mkdir(parents=True, exist_ok=True)
    copied, missing = [], []
    for name in SET_FILES:
        if (src / name).is_file():
            if name.endswith(".json"):
                copy_json(src / name, dst / name, roots)
            else:
                shutil.copyfile(src / name, dst / name)
            copied.append(name)
    for name in LEVEL_FILES:
        if (src.parent / name).is_file():
            shutil.copyfile(src.parent / name, dst.parent / name)
            copied.append(f"../{name}")
    designs = []
    for ddir in sorted(src.glob("design_*")):
        if not (ddir / "result.json").is_file():
            missing.append(ddir.name)
            continue
        out = dst / ddir.name
        out.mkdir(exist_ok=True)
        for name in DESIGN_FILES:
            if (ddir / name).is_file():
                copy_json(ddir / name, out / name, roots)
        with np.load(ddir / "design.npz") as data:
            atomic_save_npz(out / "design.npz", x=np.asarray(data["x"], dtype=np.float64))
        designs.append(ddir.name)
    emit({"from": repo_relative(src), "to": repo_relative(dst), "files": copied, "designs": designs,
          "unfinished": missing}, None)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
