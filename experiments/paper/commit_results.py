"""Copy a finished baseline set from its run folder into the committed results, in the layout the tests re-check.

Usage::

    python experiments/paper/commit_results.py RUN_SET_DIR RESULTS_SET_DIR

for example ``python experiments/paper/commit_results.py runs/paper-reading/2mm/lin
experiments/paper/results/paper-reading/2mm/lin``. Copies the set's ``table.csv``, ``table.md``,
``summary.json``, ``set.json`` and ``sheet.png``, the level's ``pareto.png`` and ``sets.md``, and for every
finished design ``design_<dd>/result.json`` and ``design_<dd>/design.npz`` holding the design variables ``x``
alone (float64, compressed), so that ``gripforge analyze SCENE --design .../design.npz`` reproduces the row.
A design folder without ``result.json`` (unfinished) is left out and named. Machine paths in the copied JSON are
written relative to the repository (``RUN_SET_DIR`` must lie inside it). Prints what it copied as JSON.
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


def relative_paths(value, root: Path):
    """``value`` with every string that is an absolute path inside ``root`` made relative to it."""
    if isinstance(value, dict):
        return {k: relative_paths(v, root) for k, v in value.items()}
    if isinstance(value, list):
        return [relative_paths(v, root) for v in value]
    if isinstance(value, str) and value.startswith("/") and Path(value).is_relative_to(root):
        return str(Path(value).relative_to(root))
    return value


def copy_json(src: Path, dst: Path) -> None:
    from fem.output.io import atomic_write_json

    atomic_write_json(dst, relative_paths(json.loads(src.read_text()), ROOT))


def main(argv: list[str] | None = None) -> int:
    from fem.output.io import atomic_save_npz

    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("run_set", help="the set's run folder, e.g. runs/paper-reading/2mm/lin")
    parser.add_argument("results_set", help="where it is committed, e.g. experiments/paper/results/paper-reading/2mm/"
                        "lin")
    args = parser.parse_args(argv)
    src, dst = Path(args.run_set).resolve(), Path(args.results_set).resolve()
    if not (src / "table.csv").is_file():
        parser.error(f"{args.run_set}: no table.csv; is it a baseline set folder (runs/<...>/<level>/<set>)?")
    dst.mkdir(parents=True, exist_ok=True)
    copied, missing = [], []
    for name in SET_FILES:
        if (src / name).is_file():
            (copy_json if name.endswith(".json") else shutil.copyfile)(src / name, dst / name)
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
        copy_json(ddir / "result.json", out / "result.json")
        with np.load(ddir / "design.npz") as data:
            atomic_save_npz(out / "design.npz", x=np.asarray(data["x"], dtype=np.float64))
        designs.append(ddir.name)
    emit({"from": repo_relative(src), "to": repo_relative(dst), "files": copied, "designs": designs,
          "unfinished": missing}, None)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
