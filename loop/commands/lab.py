"""``gripforge lab plan|import|emulate|report|respond``: test plans, log ingest, the virtual lab, grasp reports.

::

    gripforge lab plan DESIGNS... [--objects sphere,cube,coin] [--repeats 10] [--poses all]
                       [--vacuum-kPa -74] [--durability-cycles 250 | --no-durability] [--designs DIR] [--out FILE]
    gripforge lab import LOGS... [--store DIR] [--designs DIR]
    gripforge lab emulate PLAN [--designs DIR] [--out LOG] [--seed S] [--config TOML]
    gripforge lab report (LOGS... | --store DIR) [--designs DIR] [--out DIR] [--object sphere]
    gripforge lab respond (DESIGNS_DIR | RUN_DIR)... [--vacuum-kPa -74] [--config TOML]

Everything the commands write goes below ``runs/`` in the current folder unless an option names
another place (:mod:`loop.defaults`): plans to ``runs/plans/<plan_id>.csv``, the log store to
``runs/grasp_logs``, reports to ``runs/lab_report``; the design archive is ``runs`` itself (its run
folders; the other folders there are not designs). Design ids are names, never paths
(:func:`surrogate.schema.check_design_id`). A folder that cannot be written is one line, and leaves
nothing half-written.
"""

from __future__ import annotations

import argparse
import json
from pathlib import Path

from loop.defaults import RUNS_ROOT, under_runs
from loop.errors import LoopError

#: Default output places (below :data:`loop.defaults.RUNS_ROOT`).
DEFAULT_STORE = under_runs("grasp_logs")
DEFAULT_REPORT = under_runs("lab_report")
DEFAULT_PLANS = under_runs("plans")


def _archive(path: str | None, required: bool = False):
    from loop.lab.archive import DesignArchive

    if path is None:
        if required:
            raise LoopError("--designs DIR: give the folder of run folders (the design archive)")
        return None
    return DesignArchive(path)


def cmd_plan(args: argparse.Namespace) -> int:
    """Write a test plan; prints its id, size and where it went."""
    from loop.lab.outputs import created_folders, writing
    from loop.lab.plan import build_plan, plan_file_name, write_plan
    from surrogate.schema import check_design_id

    ids = []
    for d in args.designs:
        p = Path(d)
        ids.append(check_design_id(p.name if (p / "config.json").is_file() else d, "DESIGNS", LoopError))
    archive = _archive(args.archive)
    if archive is not None:
        missing = [d for d in ids if d not in archive]
        if missing:
            raise LoopError(f"DESIGNS {missing} are not run folders of --designs {archive.root}")
    objects = [o.strip() for o in args.objects.split(",") if o.strip()]
    rows = build_plan(ids, objects, args.repeats, args.poses, args.vacuum_kPa,
                      None if args.no_durability else args.durability_cycles, args.start_cycle, args.plan_id)
    out = Path(args.out) if args.out else DEFAULT_PLANS / plan_file_name(rows[0]["plan_id"])
    created = created_folders(out.parent) if not args.out else []
    with writing(out, "--out", created):
        if created:  # the default place: made here; a folder named by --out must exist
            out.parent.mkdir(parents=True, exist_ok=True)
        write_plan(out, rows)
    per = len(rows) // len(ids)
    print(f"plan {rows[0]['plan_id']}: {len(rows)} grasps ({len(ids)} design(s) x {per}; objects "
          f"{','.join(objects)}, {args.repeats} repeat(s)) -> {out}")
    return 0


def cmd_import(args: argparse.Namespace) -> int:
    """Import logs into a store; prints the one summary. Exit 1 when rows were quarantined.

    A log that holds nothing to import (an empty file, no header) is an error: when no file could be
    read at all, the command says why in one line and exits 2.
    """
    from loop.lab.store import LogStore

    archive = _archive(args.archive)
    report = LogStore(args.store).import_files(args.logs, None if archive is None else archive.ids())
    if report.files and all(f.status == "unreadable" for f in report.files):
        notes = "; ".join(f.note for f in report.files)
        raise LoopError(f"nothing was imported into {args.store}: {notes}")
    print(report.summary())
    return 0 if report.ok else 1


def cmd_emulate(args: argparse.Namespace) -> int:
    """Answer a plan with the virtual lab; writes the log and a summary JSON beside it."""
    from fem.output.io import atomic_write_json, json_safe
    from loop.lab.outputs import writing
    from loop.lab.plan import read_plan
    from loop.lab.schema import write_log
    from loop.lab.virtual import emulate
    from loop.lab.virtual_config import load_config

    plan = read_plan(args.plan)
    cfg = load_config(args.config)
    plan_path = Path(args.plan)
    out = Path(args.out) if args.out else plan_path.with_name(plan_path.stem + ".log.parquet")
    if not out.parent.is_dir():
        raise LoopError(f"--out {out}: folder {out.parent} does not exist")
    table, reports = emulate(plan, _archive(args.archive, required=True), cfg, seed=args.seed)
    summary = {"plan": str(plan_path), "seed": args.seed, "config": cfg.as_dict(),
               "designs": [json_safe({k: v for k, v in r.__dict__.items() if k != "pose_force_N"}) for r in reports]}
    existed = out.exists()
    with writing(out, "--out"):
        write_log(out, table)
        try:
            atomic_write_json(out.with_name(out.name + ".summary.json"), summary)
        except BaseException:
            if not existed:  # the log and its summary come as a pair
                out.unlink(missing_ok=True)
            raise
    print(f"emulated {table.num_rows} grasps of plan {plan[0]['plan_id']} (seed {args.seed}) -> {out}")
    for r in reports:
        rows = [x for x in table.to_pylist() if x["design_id"] == r.design_id]
        held = sum(not x["failed"] for x in rows)
        best = max((x["force_N"] for x in rows), default=0.0)
        print(f"  {r.design_id}: {held}/{len(rows)} held, best {best:.3f} N, vacuum "
              f"{min(r.vacuum_at_gripper_kPa.values()):.1f} kPa, {r.contact_nodes} contact nodes, "
              f"cycles to failure {r.cycles_to_failure:.3g}, {r.timings_s['total_s']:.1f} s")
    return 0


def cmd_report(args: argparse.Namespace) -> int:
    """Write the report figures and report.json."""
    import pyarrow as pa

    from loop.lab.reports import write_reports
    from loop.lab.schema import ARROW_SCHEMA, read_log_file, rows_to_table, validate_rows
    from loop.lab.store import LogStore

    if bool(args.logs) == bool(args.store):
        raise LoopError("report: give log files or --store DIR (one of the two)")
    if args.store:
        table = LogStore(args.store).read()
    else:
        tables, bad = [], 0
        for path in args.logs:
            raw, cols, first = read_log_file(path)
            good, rejected = validate_rows(raw, cols, Path(path).name, first)
            bad += len(rejected)
            tables.append(rows_to_table(good))
        table = pa.concat_tables(tables) if tables else ARROW_SCHEMA.empty_table()
        if bad:
            print(f"report: {bad} row(s) failed validation and were left out (gripforge lab import shows why)")
    archive = _archive(args.archive)
    metrics = None
    if archive is not None:
        metrics = {}
        for d in archive.ids():
            design = archive.load(d)
            se, disp = design.metric("strain_energy_mJ"), design.metric("output_displacement_mm")
            if se is not None and disp is not None:
                metrics[d] = (se, disp)
    summary = write_reports(table, args.out, metrics, durability_cycles=args.durability_cycles,
                            fit_object=args.object)
    print(f"report of {table.num_rows} grasps, {len(summary['designs'])} design(s) -> {args.out}")
    if "fit" in summary:
        print(f"  force vs simulation ({args.object}): R^2 = {summary['fit']['r2']} over {summary['fit']['n']} "
              f"design(s) (paper 0.192); coefficients {json.dumps(summary['fit']['beta'])}")
    return 0


def run_folders(paths: list[str]) -> list[Path]:
    """Run folders named by ``paths``: each a run folder itself or a design archive (its run folders)."""
    from loop.lab.archive import DesignArchive

    out: list[Path] = []
    for text in paths:
        p = Path(text)
        if (p / "config.json").is_file() and (p / "design.npz").is_file():
            out.append(p)
        elif p.is_dir():
            found = [p / d for d in DesignArchive(p).ids()]
            if not found:
                raise LoopError(f"{p}: neither a run folder (config.json, design.npz) nor a folder of run folders")
            out += found
        else:
            raise LoopError(f"{p}: no such folder; give run folders or the design archive that holds them")
    return out


def cmd_respond(args: argparse.Namespace) -> int:
    """Write the actuated response (``response.json``) into run folders that lack a current one."""
    from loop.lab.response import ensure_responses
    from loop.lab.virtual_config import load_config

    dirs = run_folders(args.designs)
    cfg = load_config(args.config)

    def progress(done: int, total: int) -> None:
        if done % 50 == 0 or done == total:
            print(f"  {done}/{total} run folders", flush=True)

    written = ensure_responses(dirs, cfg, args.vacuum_kPa, progress)
    print(f"actuated response at {args.vacuum_kPa:g} kPa: wrote {written}, {len(dirs) - written} already current")
    return 0


def _guarded(func):
    """Run a command; an :class:`OSError` no step turned into a message (a file that cannot be read or
    written) becomes one :class:`LoopError` line naming the path."""

    def run(args: argparse.Namespace) -> int:
        from loop.lab.outputs import os_reason

        try:
            return func(args)
        except OSError as exc:
            raise LoopError(f"lab {args.lab_command}: {os_reason(exc)}") from None

    run.__doc__ = func.__doc__
    return run


def register(subparsers: argparse._SubParsersAction) -> None:
    """Add ``lab`` with its sub-commands ``plan``, ``import``, ``emulate``, ``report`` and ``respond``."""
    lab = subparsers.add_parser("lab", help="grasp test plans, log import, the virtual lab, reports",
                                description="Grasp tests: plans for a rig, validated log import, the virtual "
                                            "lab and the paper's grasp figures. What the commands write goes "
                                            f"below {RUNS_ROOT}/ in the current folder unless an option names "
                                            f"another place ({DEFAULT_PLANS}/, {DEFAULT_STORE}, "
                                            f"{DEFAULT_REPORT}); design ids are run-folder names (letters, "
                                            "digits and . _ -), never paths.")
    sub = lab.add_subparsers(dest="lab_command", required=True)

    p = sub.add_parser("plan", help="write the paper's grasp protocol (or a smaller plan) for designs")
    p.add_argument("designs", nargs="+", metavar="DESIGNS",
                   help="design ids (run-folder names: letters, digits and . _ -) or run folders")
    p.add_argument("--objects", default="sphere,cube,coin", help="comma list, in test order (default all three)")
    p.add_argument("--repeats", type=int, default=10, help="grasps per pose (default 10)")
    p.add_argument("--poses", default="all", help="all | translations | rotations | centre | indices '0,5,25'")
    p.add_argument("--vacuum-kPa", dest="vacuum_kPa", type=float, default=-74.0, help="vacuum set point (gauge)")
    p.add_argument("--durability-cycles", type=int, default=250, help="cycle count of the centre retest")
    p.add_argument("--no-durability", action="store_true", help="leave the durability retest out")
    p.add_argument("--start-cycle", type=int, default=0, help="the grippers' cycle count before the plan")
    p.add_argument("--plan-id", help="plan id (default: a digest of the plan)")
    p.add_argument("--designs", dest="archive", help="design archive to check the ids against")
    p.add_argument("--out", help=f"plan file, .csv or .jsonl, in an existing folder (default "
                                 f"{DEFAULT_PLANS}/<plan_id>.csv)")
    p.set_defaults(func=_guarded(cmd_plan))

    p = sub.add_parser("import", help="validate grasp logs and append the good rows to the log store")
    p.add_argument("logs", nargs="+", metavar="LOGS", help="log files (.parquet, .csv, .jsonl)")
    p.add_argument("--store", default=str(DEFAULT_STORE), help=f"log store folder (default {DEFAULT_STORE})")
    p.add_argument("--designs", dest="archive", help="design archive: rows of unknown designs are rejected")
    p.set_defaults(func=_guarded(cmd_import))

    p = sub.add_parser("emulate", help="answer a plan with the virtual lab")
    p.add_argument("plan", metavar="PLAN", help="plan file written by gripforge lab plan")
    p.add_argument("--designs", dest="archive", default=str(RUNS_ROOT),
                   help=f"design archive: the folder of run folders (default {RUNS_ROOT})")
    p.add_argument("--out", help="log file, .parquet or .csv (default <plan>.log.parquet)")
    p.add_argument("--seed", type=int, default=0, help="seed of wear scatter and noise (default 0)")
    p.add_argument("--config", help="TOML with a [virtual_lab] table (see experiments/lab/virtual_lab.toml)")
    p.set_defaults(func=_guarded(cmd_emulate))

    p = sub.add_parser("report", help="pose heatmaps, durability and force-versus-simulation figures")
    p.add_argument("logs", nargs="*", metavar="LOGS", help="log files (or --store)")
    p.add_argument("--store", help="log store folder")
    p.add_argument("--designs", dest="archive", help="design archive (SE and D for the linear fit)")
    p.add_argument("--out", default=str(DEFAULT_REPORT), help=f"output folder (default {DEFAULT_REPORT})")
    p.add_argument("--object", default="sphere", help="object of the force-versus-simulation fit")
    p.add_argument("--durability-cycles", type=int, default=250, help="start cycle of the durability retest")
    p.set_defaults(func=_guarded(cmd_report))

    p = sub.add_parser("respond", help="simulate each design's actuated response (response.json) for the surrogate")
    p.add_argument("designs", nargs="+", metavar="DESIGNS", help="design archive(s) or run folder(s)")
    p.add_argument("--vacuum-kPa", dest="vacuum_kPa", type=float, default=-74.0, help="vacuum set point (gauge)")
    p.add_argument("--config", help="TOML with a [virtual_lab] table (the mechanics' settings)")
    p.set_defaults(func=_guarded(cmd_respond))
