"""``gripforge baseline CONFIG [--workers N] [--designs a-b] [--level L] [--init cppn|uniform] [--out DIR]``.

Runs (or finishes) one set of the paper's open-loop baseline, see :mod:`loop.baseline.run`.
"""

from __future__ import annotations

import argparse

from loop.baseline.run import INITS, load_config, parse_designs, run_set


def cmd_baseline(args: argparse.Namespace) -> int:
    """Run a set; prints one line per design and where the table went."""
    if args.workers is not None and args.workers < 1:
        from loop.errors import LoopError

        raise LoopError(f"--workers {args.workers}: give at least 1")
    cfg = load_config(args.config, level=args.level, init=args.init, out=args.out)
    designs = parse_designs(args.designs, cfg.designs)
    report = run_set(cfg, designs, workers=args.workers)
    div = report.diversity["all"]
    ok = sum(1 for r in report.rows if r["status"] in ("converged", "max_iter", "stalled"))
    returned = sum(1 for r in report.rows if r.get("returned_initial"))
    print(f"{cfg.name}: {len(report.rows)} of {cfg.designs} designs finished, {ok} succeeded, {returned} returned "
          f"the initial topology (the paper's failure); diversity (Hamming) "
          f"{'-' if div['hamming'] is None else format(div['hamming'], '.4g')}")
    for name in ("table.md", "pareto.png"):
        if name in report.files:
            print(f"  {name}: {report.files[name]}")
    return 1 if any(o.status == "error" for o in report.outcomes) else 0


def register(subparsers: argparse._SubParsersAction) -> None:
    """Add the ``baseline`` sub-command."""
    p = subparsers.add_parser(
        "baseline", help="run a set of CPPN-seeded optimisations in parallel (resumable)",
        description="Run one set of the paper's baseline (experiments/paper/*.toml): finished designs are "
                    "skipped, half-finished ones resume from their checkpoint; writes the set's table, "
                    "pictures, diversity and the level's Pareto plot.")
    p.add_argument("config", help="set config (TOML)")
    p.add_argument("--workers", type=int, help="worker processes (default: one per core)")
    p.add_argument("--designs", help="designs to run: 'a-b' (inclusive), 'a', or '0-4,9' (default all)")
    p.add_argument("--level", help="fidelity level, a key of the config's [levels] (default: its 'level')")
    p.add_argument("--init", choices=INITS, help="start from CPPN patterns or uniform densities "
                   "(uniform on a CPPN config runs the set '<name>-uniform')")
    p.add_argument("--out", help="output root (default: the config's 'out'); the set goes to OUT/<level>/<name>")
    p.set_defaults(func=cmd_baseline)
