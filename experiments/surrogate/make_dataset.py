"""Build the surrogate's acceptance dataset: CPPN-seeded TO runs at 4 mm, answered by the virtual lab.

Usage (from the repository root; resumable, a re-run skips finished work)::

    python experiments/surrogate/make_dataset.py [--out runs/surrogate-dataset] [--workers 2]
                                                 [--designs-per-set 20] [--max-iter 40] [--no-retrain]
                                                 [--from-sets SET_DIR...] [--from-runs CAMPAIGN_DIR...]
                                                 [--response]

(the acceptance datasets of ``experiments/surrogate/README.md``: ``--from-sets`` with the baseline's five sets
and ``--from-runs`` with the closed-loop benchmark's six campaigns)

Steps
-----
1. **Designs.** Five sets of CPPN-seeded optimisations on the 4 mm gripper
   (``experiments/scenes/gripper_4mm.toml``), one per cost function of the
   paper's five sets (``unpen``, ``lin`` n = 1,
   ``exp`` n = 1, 2, 4), each with its own seed so that no two sets share
   their initial patterns, run by the baseline runner
   (:func:`loop.baseline.run.run_set`) with ``max_iter`` MMA iterations.
2. **Archive.** A flat design archive ``OUT/designs/<set>-d<dd>`` of links
   to the run folders (the design id is the link's name).
3. **Grasps.** Two campaign rounds (designs 0-9 of every set in ``r01``,
   the rest in ``r02``), each a reduced plan of the paper's protocol: the
   three objects at five poses (0: centre; 2: dy = 5 mm; 10: dx = 5 mm;
   24: dx = dy = 10 mm; 30: tilt 15 deg / 15 deg), three repeats, no
   durability block; answered by the virtual lab (seed 0) into
   ``OUT/logs/sets/<round>.parquet`` (campaign designs: ``OUT/logs/campaigns/<round>.parquet``).
4. **Actuated response.** ``gripforge lab respond OUT/designs``: each design's
   ``response.json`` / ``response.npz`` (the lab's mechanics without an object,
   :mod:`loop.lab.response`), the inputs of ``--response`` models.
5. **Report.** ``gripforge surrogate retrain`` with design-grouped 5-fold
   cross-validation of the deep ensemble (with ``--response``: on the response
   and contact features too) against the paper's linear fit,
   its report written to ``--report`` (default ``experiments/surrogate/acceptance-520/`` with ``--from-runs``,
   ``acceptance/`` with ``--from-sets`` alone, else ``acceptance-40it/``).

With ``--from-sets`` step 1 is skipped and the designs are those of the given baseline set folders.
With ``--from-runs`` it is skipped too and the designs are every finished run folder under the
``designs/`` folder of each given campaign (``runs/campaign-bench-v3/bench-open-s3`` ...; design ids
``<campaign>-<run>``, one round per campaign, ``c<kk>`` in the order given); both may be given together,
and ``--logs OUT/logs/sets`` then scores the sets' designs alone.
"""

from __future__ import annotations

import argparse
import os
import subprocess
import sys
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[2]
SCENE = ROOT / "experiments" / "scenes" / "gripper_4mm.toml"
REPORT = ROOT / "experiments" / "surrogate" / "acceptance"
REPORT_40IT = ROOT / "experiments" / "surrogate" / "acceptance-40it"
REPORT_520 = ROOT / "experiments" / "surrogate" / "acceptance-520"

# (set name, cost, n, seed): the paper's five cost functions plus lin at n = 2
SETS = (("unpen", "unpen", 1.0, 101), ("lin1", "lin", 1.0, 102),
        ("exp1", "exp", 1.0, 104), ("exp2", "exp", 2.0, 105), ("exp4", "exp", 4.0, 106))
POSES = "0,2,10,24,30"
OBJECTS = "sphere,cube,coin"
REPEATS = 3


def set_config(out: Path, name: str, cost: str, n: float, seed: int, designs: int, max_iter: int) -> Path:
    """Write one set config (the baseline runner's TOML) and return its path."""
    path = out / "configs" / f"{name}.toml"
    path.parent.mkdir(parents=True, exist_ok=True)
    path.write_text(
        f'name = "{name}"\nlabel = "{cost}, n = {n:g} (surrogate dataset)"\nseed = {seed}\n'
        f'designs = {designs}\nstride = 5\ninit = "cppn"\nout = "{(out / "sets").as_posix()}"\nlevel = "4mm"\n\n'
        f'[levels]\n4mm = "{SCENE.as_posix()}"\n\n'
        f'[optimize]\ncost = "{cost}"\nn = {n!r}\nmax_iter = {max_iter}\nmove = 0.1\nmean_change_tol = 0\n')
    return path


def link_campaigns(out: Path, campaign_dirs: list[Path]) -> dict[str, list[str]]:
    """Link every finished run folder of each campaign's ``designs/`` into ``OUT/designs``; ids per round."""
    archive = out / "designs"
    archive.mkdir(parents=True, exist_ok=True)
    rounds: dict[str, list[str]] = {}
    for k, camp in enumerate(campaign_dirs):
        runs = sorted(p for p in (camp / "designs").glob("*") if (p / "result.json").is_file())
        if not runs:
            raise SystemExit(f"--from-runs {camp}: no finished run folders under {camp / 'designs'}")
        ids = rounds.setdefault(f"c{k + 1:02d}", [])
        for run in runs:
            design_id = f"{camp.name}-{run.name}"
            link = archive / design_id
            if not link.exists():
                link.symlink_to(os.path.relpath(run, archive))
            ids.append(design_id)
    return rounds


def link_archive(out: Path, designs: int, set_dirs: list[Path] | None = None) -> dict[str, list[str]]:
    """Link every finished run folder into ``OUT/designs``; return the design ids per round.

    The run folders are ``OUT/sets/4mm/<set>/design_<dd>`` (step 1), or those of the given set folders
    (the baseline's ``runs/paper/4mm/lin``, say; design ids ``<folder name>-d<dd>``).
    """
    archive = out / "designs"
    archive.mkdir(parents=True, exist_ok=True)
    rounds: dict[str, list[str]] = {"r01": [], "r02": []}
    if set_dirs is None:
        sets = [(name, out / "sets" / "4mm" / name) for name, *_ in SETS]
    else:
        sets = [(p.name, p) for p in set_dirs]
    for name, folder in sets:
        for d in range(designs):
            run = folder / f"design_{d:02d}"
            if not (run / "result.json").is_file():
                continue
            design_id = f"{name}-d{d:02d}"
            link = archive / design_id
            if not link.exists():
                link.symlink_to(os.path.relpath(run, archive))
            rounds["r01" if d < designs // 2 else "r02"].append(design_id)
    return rounds


def default_report(from_runs: bool, from_sets: bool, response: bool) -> str:
    """The report folder when ``--report`` is not given (``-response`` appended for ``--response``)."""
    base = REPORT_520 if from_runs else REPORT if from_sets else REPORT_40IT
    return f"{base}-response" if response else str(base)


def gripforge(*args: str) -> None:
    """Run one gripforge command of this environment, stopping the script if it fails."""
    exe = Path(sys.executable).with_name("gripforge")
    subprocess.run([str(exe), *args], check=True)


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("--out", default=str(ROOT / "runs" / "surrogate-dataset"))
    parser.add_argument("--workers", type=int, default=2)
    parser.add_argument("--designs-per-set", type=int, default=20)
    parser.add_argument("--max-iter", type=int, default=40)
    parser.add_argument("--no-retrain", action="store_true")
    parser.add_argument("--response", action="store_true",
                        help="retrain on the actuated response and contact features too (gripforge lab respond)")
    parser.add_argument("--report", default=None,
                        help="retrain report folder (default acceptance-520/ with --from-runs, acceptance/ with "
                             "--from-sets alone, else acceptance-40it/)")
    parser.add_argument("--from-sets", nargs="+", default=None, metavar="SET_DIR",
                        help="take the designs of these baseline set folders (runs/paper/4mm/lin ...) instead of "
                             "running step 1")
    parser.add_argument("--from-runs", nargs="+", default=None, metavar="CAMPAIGN_DIR",
                        help="take every finished run folder of these campaigns' designs/ (with --from-sets: as well)")
    args = parser.parse_args(argv)
    out = Path(args.out).resolve()

    from loop.baseline.run import load_config, run_set

    t0 = time.perf_counter()
    if args.from_sets is None and args.from_runs is None:
        for name, cost, n, seed in SETS:
            cfg = load_config(set_config(out, name, cost, n, seed, args.designs_per_set, args.max_iter))
            run_set(cfg, workers=args.workers)
    t_designs = time.perf_counter() - t0

    rounds: dict[str, list[str]] = {}  # "sets/r01", "campaigns/c01", ...: log file (no suffix) -> design ids
    if args.from_sets is not None or args.from_runs is None:
        sets = link_archive(out, args.designs_per_set,
                            None if args.from_sets is None else [Path(p).resolve() for p in args.from_sets])
        rounds.update({f"sets/{r}": ids for r, ids in sets.items()})
    if args.from_runs is not None:
        camps = link_campaigns(out, [Path(p).resolve() for p in args.from_runs])
        rounds.update({f"campaigns/{r}": ids for r, ids in camps.items()})
    logs = out / "logs"
    t1 = time.perf_counter()
    for rnd, ids in rounds.items():
        log = logs / f"{rnd}.parquet"
        if log.is_file() or not ids:
            continue
        plan = out / "plans" / f"{rnd}.csv"
        plan.parent.mkdir(parents=True, exist_ok=True)
        log.parent.mkdir(parents=True, exist_ok=True)
        plan_id = f"{rnd.split('/')[-1]}-dataset"  # the round, as campaign_round reads it
        gripforge("lab", "plan", *ids, "--designs", str(out / "designs"), "--objects", OBJECTS, "--poses", POSES,
                  "--repeats", str(REPEATS), "--no-durability", "--plan-id", plan_id, "--out", str(plan))
        gripforge("lab", "emulate", str(plan), "--designs", str(out / "designs"), "--out", str(log))
    t_lab = time.perf_counter() - t1
    n_designs = sum(len(v) for v in rounds.values())
    print(f"dataset: {n_designs} designs in {t_designs:.0f} s of TO, grasps emulated in {t_lab:.0f} s -> {logs}")

    gripforge("lab", "respond", str(out / "designs"))
    if not args.no_retrain:
        gripforge("surrogate", "retrain", "--logs", str(logs), "--designs", str(out / "designs"),
                  "--registry", str(out / "registry"), "--folds", "5", "--report",
                  args.report or default_report(args.from_runs is not None, args.from_sets is not None, args.response),
                  *(["--response"] if args.response else ["--no-response"]))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
