"""The fidelity study: the cost of each level of :mod:`fem.fidelity.levels` and its distance to the finest.

A fixed set of CPPN starts (design ``d`` of the set: ``genome_for_design(stride * d,
numpy.random.default_rng([set_seed, d]))``, as in the paper's baseline sets) is
optimised on every chosen level, each run in its own process, and measured per level:
seconds per design, peak memory, and against the finest level run of the same start the
errors in SE, D, EL, the thresholded material map (IoU, on the finest grid) and the
virtual lab's retention force (sphere, centre pose, ``--lab-repeats`` grasps; 2D designs
are extruded to 3D for it, with the sealing end caps the section assumes), plus the
Spearman rank correlation of the designs with the finest level's
(``fidelity_measures``). Writes ``report.md``, ``report.json`` and ``fidelity.png`` to
``--out`` and recommends a screening level: the cheapest whose rank correlation reaches
``--min-rho`` in every ``--screen-by`` metric.

Resumable: run folders ``<runs>/<level>/seed_<dd>/``; finished ones are skipped (and
must have been run with the same settings), an interrupted one resumes its checkpoint.

Usage::

    python experiments/fidelity/study.py                      # 10 starts, levels 2d, 4mm, 2mm
    python experiments/fidelity/study.py --levels 2d,4mm,2mm,1mm --seeds 5 --max-iter 100 \
        --runs runs/fidelity-1mm --out experiments/fidelity/with-1mm   # the 1 mm reference, every level capped
    python experiments/fidelity/study.py --report-only        # rebuild the report from the run folders
    python experiments/fidelity/study.py --designs 0-4 &      # two processes share the runs
    python experiments/fidelity/study.py --designs 5-9
    MKL_NUM_THREADS=1 python experiments/fidelity/study.py --seeds 2 --levels 2d,4mm --max-iter 5 \\
        --runs runs/fid-smoke/runs --out runs/fid-smoke/report   # a smoke test

The default leaves out ``1mm``: on this 2-core machine a 1 mm iteration (250,000 hexes, 0.8 M dofs, the
multigrid CG) takes about 16 s with both cores, so a 300-iteration 1 mm run takes over an hour per design.
"""

from __future__ import annotations

import argparse
import datetime
import json
import os
import subprocess
import sys
import time
from pathlib import Path

HERE = Path(__file__).resolve().parent
ROOT = HERE.parents[1]
sys.path.insert(0, str(HERE))

import fidelity_measures as measures  # noqa: E402
import fidelity_report as report  # noqa: E402
import fidelity_run as one  # noqa: E402

sys.path.insert(0, str(ROOT))
from experiments.bench.machine import machine, repo_relative  # noqa: E402

DEFAULT_LEVELS = "2d,4mm,2mm"
THREAD_VARS = ("MKL_NUM_THREADS", "OMP_NUM_THREADS", "OPENBLAS_NUM_THREADS")


def parse_args(argv: list[str] | None = None) -> argparse.Namespace:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    sub = p.add_subparsers(dest="command")
    for q in (p, sub.add_parser("one", help="(internal) one design on one level, in its own process")):
        q.add_argument("--base", default=str(ROOT / "experiments/scenes/gripper.toml"), help="base 3D scene")
        q.add_argument("--runs", default=str(ROOT / "runs/fidelity"), help="run folders: <runs>/<level>/seed_<dd>")
        q.add_argument("--set-seed", type=int, default=2024, help="seed of the CPPN starts (default 2024)")
        q.add_argument("--stride", type=int, default=5, help="design d gets the paper's genome ii = stride * d")
        q.add_argument("--cost", default="lin", help="cost function (default lin, the paper's linear penalty)")
        q.add_argument("--n", type=float, default=1.0, help="strain-energy exponent (default 1)")
        q.add_argument("--max-iter", type=int, dest="max_iter",
                       help="one iteration cap for every level (default: each level's own; for smoke tests)")
        q.add_argument("--no-lab", action="store_true", help="leave the virtual lab out")
        q.add_argument("--lab-repeats", type=int, default=3, help="grasps per design (default 3)")
        q.add_argument("--lab-seed", type=int, default=0, help="seed of the lab's noise")
        q.add_argument("--no-end-caps", action="store_true",
                       help="extrude 2D designs for the lab without the sealing end caps the section assumes")
    one_p = sub.choices["one"]
    one_p.add_argument("--level", required=True)
    one_p.add_argument("--design", type=int, required=True)
    p.add_argument("--levels", default=DEFAULT_LEVELS, help=f"comma list (default {DEFAULT_LEVELS})")
    p.add_argument("--seeds", type=int, default=10, help="number of CPPN starts (default 10)")
    p.add_argument("--designs", help="run only these of the starts, e.g. 5-7,9 (default all): to share the runs "
                   "between processes; the report covers every start that has finished")
    p.add_argument("--reference", help="the level errors are measured against (default the finest chosen)")
    p.add_argument("--out", default=str(HERE), help="folder of report.md, report.json, fidelity.png")
    p.add_argument("--min-rho", type=float, default=0.7, help="rank correlation a screening level needs")
    p.add_argument("--screen-by", default="cost,force",
                   help=f"metrics whose rank correlation decides, from {','.join(measures.RANKED)}")
    p.add_argument("--report-only", action="store_true", help="write the report from the finished runs only")
    return p.parse_args(argv)


def settings_table(args: argparse.Namespace) -> dict:
    table = {"cost": args.cost, "n": float(args.n)}
    if args.max_iter is not None:
        table["max_iter"] = int(args.max_iter)
    return table


def check_reusable(folder: Path, key: dict) -> None:
    """A finished folder must have been run with the same settings, genome rule and base scene."""
    if not one.finished(folder):
        return
    old = json.loads((folder / "fidelity.json").read_text()).get("key")
    if old != json.loads(json.dumps(key)):
        raise SystemExit(f"{folder} was finished with {old}, not {key}: delete it or choose another --runs folder")


def design_subset(spec: str | None, count: int) -> list[int]:
    """The design indices of ``--designs`` (comma list of indices and ranges ``a-b``), all ``count`` if None."""
    if spec is None:
        return list(range(count))
    chosen: set[int] = set()
    for part in (p.strip() for p in spec.split(",") if p.strip()):
        lo, dash, hi = part.partition("-")
        try:
            first, last = int(lo), int(hi if dash else lo)
        except ValueError:
            raise SystemExit(f"study: --designs: {part!r} is not an index or a range a-b (for example 5-7,9)") from None
        if not 0 <= first <= last < count:
            raise SystemExit(f"study: --designs: {part!r} lies outside the {count} starts 0-{count - 1} (--seeds)")
        chosen.update(range(first, last + 1))
    return sorted(chosen)


def run_all(args: argparse.Namespace, levels: list[str]) -> None:
    runs = Path(args.runs)
    key = one.run_key(settings_table(args), args.set_seed, args.stride, args.base)
    todo = []
    for name in levels:
        for d in design_subset(args.designs, args.seeds):
            folder = one.run_dir(runs, name, d)
            check_reusable(folder, key)
            need_lab = not args.no_lab and not one.lab_done(folder, not args.no_end_caps)
            if not one.finished(folder) or need_lab:
                todo.append((name, d))
    print(f"fidelity study: {len(todo)} of {len(levels) * args.seeds} run(s) to do under {runs}", flush=True)
    passthrough = ["--base", args.base, "--runs", str(runs), "--set-seed", str(args.set_seed), "--stride",
                   str(args.stride), "--cost", args.cost, "--n", str(args.n), "--lab-repeats", str(args.lab_repeats),
                   "--lab-seed", str(args.lab_seed)] + (["--max-iter", str(args.max_iter)] if args.max_iter else []) \
        + (["--no-lab"] if args.no_lab else []) + (["--no-end-caps"] if args.no_end_caps else [])
    for name, d in todo:
        t0 = time.perf_counter()
        proc = subprocess.run([sys.executable, str(Path(__file__).resolve()), "one", "--level", name, "--design",
                               str(d), *passthrough], check=False)
        folder = one.run_dir(runs, name, d)
        status = "error" if proc.returncode else json.loads((folder / "result.json").read_text())["status"]
        extra = ""
        if proc.returncode and (folder / "error.json").is_file():
            extra = " (" + json.loads((folder / "error.json").read_text())["error"] + ")"
        print(f"  {name} seed_{d:02d}: {status} in {time.perf_counter() - t0:.1f} s{extra}", flush=True)


def write_report(args: argparse.Namespace, levels: list[str], reference: str) -> dict:
    from fem.fidelity.levels import LEVELS, level
    from fem.output.io import atomic_write_json, atomic_write_text
    from fem.scene import load_scene

    runs = Path(args.runs)
    setups = {n: level(n, args.base, settings_table(args)) for n in levels}
    loaded = {n: {d: measures.load_run(one.run_dir(runs, n, d)) for d in range(args.seeds)} for n in levels}
    grids = {n: s.scene.grid.shape for n, s in setups.items()}
    rows, per_level = measures.compare(loaded, reference, grids)
    screen_by = [m.strip() for m in args.screen_by.split(",") if m.strip()]
    if args.no_lab:
        screen_by = [m for m in screen_by if m != "force"] or ["cost"]
    rec = measures.recommend(per_level, reference, [n for n in LEVELS if n in levels], screen_by, args.min_rho)
    rss = [r["rss_after_imports_MB"] for r in rows if r.get("rss_after_imports_MB")]
    meta = {
        "command": " ".join(["python", "experiments/fidelity/study.py", *sys.argv[1:]]),
        "base": repo_relative(args.base), "base_name": load_scene(args.base).name, "designs": args.seeds,
        "genome_rule": one.GENOME_RULE, "set_seed": args.set_seed, "stride": args.stride,
        "settings": settings_table(args), "levels": levels, "reference": reference, "screen_by": screen_by,
        "min_rho": args.min_rho, "lab": None if args.no_lab else {
            "object": "sphere", "pose": "centre", "repeats": args.lab_repeats, "seed": args.lab_seed,
            "2d_end_caps": not args.no_end_caps},
        "machine": machine(),
        "threads": {k: os.environ.get(k) for k in THREAD_VARS},
        "date": datetime.datetime.now(datetime.UTC).strftime("%Y-%m-%d %H:%M UTC"),
        "rss_after_imports_MB": min(rss) if rss else None,
    }
    if args.seeds < 5:
        meta["warning"] = (f"only {args.seeds} designs: rank correlations need at least 3 pairs and say little "
                           "below 10; a smoke test, not a measurement.")
    if args.max_iter is not None:
        meta["warning"] = (meta.get("warning", "") + f" Every level was capped at {args.max_iter} iterations "
                           "(--max-iter), not at its own cap.").strip()
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    plot_name = None
    if any(per_level[n]["speedup"] for n in levels if n != reference):
        plot_name = report.plot(per_level, reference, out / "fidelity.png").name
    text = report.markdown(meta, {n: s.summary() for n, s in setups.items()}, per_level, rows, reference, rec,
                           plot_name)
    atomic_write_text(out / "report.md", text)
    atomic_write_json(out / "report.json", {"meta": meta, "levels": {n: s.summary() for n, s in setups.items()},
                                            "results": per_level, "designs": rows, "recommendation": rec})
    return {"levels": per_level, "recommendation": rec, "report": str(out / "report.md")}


def main(argv: list[str] | None = None) -> int:
    args = parse_args(argv)
    if args.command == "one":
        return one.main_one(args.level, args.design, args.base, Path(args.runs), settings_table(args),
                            args.set_seed, args.stride, args.lab_repeats, args.lab_seed, not args.no_lab,
                            not args.no_end_caps)
    from fem.errors import FemError
    from fem.fidelity.levels import LEVELS, get_level

    try:
        levels = [s.strip() for s in args.levels.split(",") if s.strip()]
        for name in levels:
            get_level(name)
    except FemError as exc:
        print(f"study: --levels: {exc}", file=sys.stderr)
        return 2
    levels = [n for n in LEVELS if n in levels]  # coarsest first
    reference = args.reference or levels[-1]
    if reference not in levels:
        print(f"study: --reference {reference} is not among --levels {levels}", file=sys.stderr)
        return 2
    if not args.report_only:
        run_all(args, levels)
    summary = write_report(args, levels, reference)
    for name, lv in summary["levels"].items():
        rho = lv["rho"]
        print(f"{name:>4}: {lv['finished']}/{lv['designs']} done, {report._f(lv['seconds_median'])} s/design, "
              f"peak {report._f(lv['peak_rss_MB_median'], '.0f')} MiB, err SE {report._f(lv['err_SE_median'])}, "
              f"D {report._f(lv['err_D_median'])}, EL {report._f(lv['err_EL_median'])}, IoU "
              f"{report._f(lv['iou_solid_median'], '.2f')}, F {report._f(lv['force_median_N'])} N, rho cost "
              f"{report._f(rho['cost']['rho'], '.2f')}")
    print(f"recommended screening level: {summary['recommendation']['level']}: {summary['recommendation']['reason']}")
    print(f"report: {summary['report']}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
