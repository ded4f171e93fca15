"""``gripforge campaign run|status|report``: closed-loop (or open-loop) design campaigns.

::

    gripforge campaign run CONFIG [--quiet]
    gripforge campaign status NAME [--root DIR] [--json]
    gripforge campaign report NAME [--root DIR] [--out DIR]

``NAME`` is a campaign folder, the campaign's config file, or a campaign name
under ``--root`` (default ``./campaigns``). ``run`` starts a campaign or
resumes it where it stopped; exit status 0 when every round is done, 3 when a
rig round waits for its logs.
"""

from __future__ import annotations

import argparse
import json
from pathlib import Path

from loop.errors import LoopError

DEFAULT_ROOT = "campaigns"


def resolve(name: str, root: str = DEFAULT_ROOT) -> Path:
    """The campaign folder named by ``name`` (a folder, a config file or a name under ``root``)."""
    p = Path(name)
    if p.suffix == ".toml" and p.is_file():
        from loop.campaign.config import load_config

        return load_config(p).campaign_dir
    if (p / "campaign.json").is_file():
        return p
    q = Path(root) / name
    if (q / "campaign.json").is_file():
        return q
    raise LoopError(f"campaign {name!r}: no campaign folder {q} (nor {p}); give the campaign folder, its config "
                    "file, or --root DIR")


def cmd_run(args: argparse.Namespace) -> int:
    from loop.campaign.config import load_config
    from loop.campaign.runner import run_campaign

    cfg = load_config(args.config)
    result = run_campaign(cfg, log=None if args.quiet else print)
    if result.waiting:
        return 3
    from loop.campaign.report import write_report
    from loop.campaign.state import CampaignPaths

    status = write_report(CampaignPaths(cfg.campaign_dir))
    print(f"report: {Path(status['files']['designs_md']).parent}")
    return 0


def _fmt(v: float | None) -> str:
    return "-" if v is None else f"{v:.4g}"


def cmd_status(args: argparse.Namespace) -> int:
    from loop.campaign.report import campaign_status
    from loop.campaign.runner import campaign_folder

    status = campaign_status(campaign_folder(resolve(args.name, args.root)))
    if args.json:
        print(json.dumps(status, indent=2))
        return 0
    print(f"campaign {status['name']} ({status['mode'].replace('_', ' ')}): {status['rounds_done']}/"
          f"{status['rounds_planned']} round(s) done; surrogate {status['surrogate_current'] or 'none'}; "
          f"storage {status['storage']}")
    for r in status["rounds"]:
        t = r["trials"]
        sc = r["scorer"] or {}
        scorer = f"surrogate {sc['version']}" if sc.get("version") else f"prior:{sc['prior']}" if sc else "-"
        print(f"  round {r['round']}: {r['status']}; trials {t.get('complete', 0)} complete, {t.get('failed', 0)} "
              f"failed ({t.get('interrupted', 0)} interrupted), {t.get('running', 0)} running, "
              f"{t.get('seeded', 0)} seeded; scorer {scorer}; {len(r['batch'])} tested, best "
              f"{_fmt(r['best_measured_N'])} N; surrogate {r['surrogate'] or r['surrogate_note'] or '-'}")
    first = status["objectives"][0]
    if status["best"]:
        print(f"best measured designs ({first}):")
        for b in status["best"][:5]:
            print(f"  {b['design_id']} (round {b['round']}, trial {b['trial']}, {b['layers']} layer(s)): "
                  f"{_fmt(b['measured'][first])} N")
    return 0


def cmd_report(args: argparse.Namespace) -> int:
    from loop.campaign.report import write_report
    from loop.campaign.runner import campaign_folder

    status = write_report(campaign_folder(resolve(args.name, args.root)), args.out)
    files = status["files"]
    print(f"report of campaign {status['name']}: {len(status['tested'])} tested design(s) -> "
          f"{Path(files['json']).parent}")
    for key in ("history", "pareto", "designs_md"):
        if key in files:
            print(f"  {key}: {files[key]}")
    return 0


def register(subparsers: argparse._SubParsersAction) -> None:
    """Add ``campaign`` with its sub-commands ``run``, ``status`` and ``report``."""
    p = subparsers.add_parser("campaign", help="closed-loop design campaigns (Optuna, surrogate, lab rounds)",
                              description="Evolve CPPN genomes with Optuna, guided by the grip-force surrogate, "
                                          "with lab rounds; stop and resume at any point.")
    sub = p.add_subparsers(dest="campaign_command", required=True)

    r = sub.add_parser("run", help="start or resume a campaign")
    r.add_argument("config", metavar="CONFIG", help="campaign config (TOML)")
    r.add_argument("--quiet", action="store_true", help="print only the report's location")
    r.set_defaults(func=cmd_run)

    for name, func, text in (("status", cmd_status, "rounds, trials, best measured designs, surrogate version"),
                             ("report", cmd_report, "history plot, Pareto front, the designs tested")):
        s = sub.add_parser(name, help=text)
        s.add_argument("name", metavar="NAME", help="campaign folder, config file, or name under --root")
        s.add_argument("--root", default=DEFAULT_ROOT, help=f"folder of campaigns (default ./{DEFAULT_ROOT})")
        if name == "status":
            s.add_argument("--json", action="store_true", help="print one JSON object")
        else:
            s.add_argument("--out", help="report folder (default <campaign>/report)")
        s.set_defaults(func=func)
