"""``gripforge campaign run|worker|status|report``: closed-loop (or open-loop) design campaigns.

::

    gripforge campaign run CONFIG [--quiet] [--poll S] [--stale-after S] [--artifacts DIR|s3://BUCKET]
                                  [--storage-secret FILE] [--retry-for S]
    gripforge campaign worker NAME --storage URL [--workdir DIR] [--artifacts DIR|s3://BUCKET]
                                  [--storage-secret FILE] [--retry-for S] [--poll S] [--wait S] [--summary FILE]
    gripforge campaign status NAME [--root DIR] [--json]
    gripforge campaign report NAME [--root DIR] [--out DIR]

``NAME`` is a campaign folder, the campaign's config file, or a campaign name
under ``--root`` (default ``./campaigns``); for ``worker`` it is the
campaign's name in the storage. ``run`` starts a campaign or resumes it where
it stopped (it is the coordinator when the config's storage is an RDB URL
shared with workers); exit status 0 when every round is done, 3 when a rig
round waits for its logs. ``worker`` evaluates the trials of a campaign whose
coordinator runs elsewhere (:mod:`loop.campaign.worker`); exit status 0 when
the coordinator says done.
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


def _options(args: argparse.Namespace, **extra: object) -> object:
    import os

    from loop.campaign.record import ClusterOptions
    from loop.campaign.retry import RetryPolicy
    from loop.campaign.secrets import ENV_PASSWORD_FILE

    if args.storage_secret:  # the status and report written at the end open the storage too
        os.environ[ENV_PASSWORD_FILE] = str(Path(args.storage_secret).expanduser().resolve())
    if args.retry_for < 0:
        raise LoopError(f"--retry-for {args.retry_for}: give seconds >= 0 (how long storage calls are retried)")
    return ClusterOptions(artifacts=args.artifacts, storage_secret=args.storage_secret,
                          retry=RetryPolicy(give_up_s=args.retry_for), **extra)


def cmd_run(args: argparse.Namespace) -> int:
    from loop.campaign.config import load_config
    from loop.campaign.runner import run_campaign

    if args.stale_after <= 0 or args.poll <= 0:
        raise LoopError("--stale-after and --poll take seconds > 0")
    cfg = load_config(args.config)
    result = run_campaign(cfg, log=None if args.quiet else print, poll_s=args.poll,
                          options=_options(args, stale_after_s=args.stale_after))
    if result.waiting:
        return 3
    from loop.campaign.report import write_report
    from loop.campaign.state import CampaignPaths

    status = write_report(CampaignPaths(cfg.campaign_dir))
    print(f"report: {Path(status['files']['designs_md']).parent}")
    return 0


def cmd_worker(args: argparse.Namespace) -> int:
    import os
    import signal

    from loop.campaign.worker import run_worker

    url = args.storage or os.environ.get("GRIPFORGE_STORAGE")
    if not url:
        raise LoopError("campaign worker needs --storage URL (or GRIPFORGE_STORAGE), the coordinator's RDB storage")
    if args.poll <= 0 or args.wait < 0:
        raise LoopError("--poll takes seconds > 0, --wait seconds >= 0")

    def stop(signum: int, _frame: object) -> None:  # SIGTERM: fail the running trial and re-ask it, as Ctrl-C does
        raise KeyboardInterrupt

    signal.signal(signal.SIGTERM, stop)
    result = run_worker(args.name, url, _options(args), args.workdir, log=None if args.quiet else print,
                        poll_s=args.poll, wait_s=args.wait)
    if args.summary:
        from fem.io import atomic_write_json

        atomic_write_json(Path(args.summary), result.as_dict())
    per = (f"{1000 * result.trial_storage_s / result.trials:.0f} ms and "
           f"{result.trial_storage_calls / result.trials:.0f} call(s) per trial") if result.trials else "no trial"
    print(f"worker: {result.trials} trial(s) in {result.seconds:.1f} s; storage round trips {per}; "
          f"{result.storage_calls} call(s), {result.storage_s:.2f} s in all (polling included)")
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
    """Add ``campaign`` with its sub-commands ``run``, ``worker``, ``status`` and ``report``."""
    p = subparsers.add_parser("campaign", help="closed-loop design campaigns (Optuna, surrogate, lab rounds)",
                              description="Evolve CPPN genomes with Optuna, guided by the grip-force surrogate, "
                                          "with lab rounds; stop and resume at any point.")
    sub = p.add_subparsers(dest="campaign_command", required=True)

    def shared(q: argparse.ArgumentParser) -> None:
        q.add_argument("--artifacts", metavar="DIR|s3://BUCKET",
                       help="artifact store of run folders and surrogate versions (run: default <campaign>/artifacts "
                            "for an RDB storage; worker: default the one the coordinator published)")
        q.add_argument("--storage-secret", metavar="FILE",
                       help="file whose first line is the database password (chmod 600); or GRIPFORGE_DB_PASSWORD, "
                            "PGPASSWORD, ~/.pgpass")
        q.add_argument("--retry-for", type=float, default=600.0, metavar="S",
                       help="retry storage calls with backoff for this long when the database is away (default 600)")

    r = sub.add_parser("run", help="start or resume a campaign (the coordinator of its workers)")
    r.add_argument("config", metavar="CONFIG", help="campaign config (TOML)")
    r.add_argument("--quiet", action="store_true", help="print only the report's location")
    r.add_argument("--poll", type=float, default=2.0, metavar="S", help="sleep while workers run trials (default 2)")
    r.add_argument("--stale-after", type=float, default=300.0, metavar="S",
                   help="fail and re-ask a worker's running trial after this long without a heartbeat (default 300)")
    shared(r)
    r.set_defaults(func=cmd_run)

    w = sub.add_parser("worker", help="evaluate the trials of a campaign whose coordinator runs elsewhere",
                       description="Ask trials of a campaign from its shared RDB storage, run TO, upload the run "
                                   "folders to the artifact store, tell; until the coordinator says done.")
    w.add_argument("name", metavar="NAME", help="the campaign's name (as in its config)")
    w.add_argument("--storage", metavar="URL", help="the coordinator's RDB storage, e.g. postgresql://user@host/db "
                                                    "(default $GRIPFORGE_STORAGE)")
    w.add_argument("--workdir", default="workers", metavar="DIR",
                   help="this worker's folder; run folders go to DIR/NAME/designs (default ./workers)")
    w.add_argument("--poll", type=float, default=5.0, metavar="S",
                   help="sleep when there is nothing to ask (default 5)")
    w.add_argument("--wait", type=float, default=600.0, metavar="S",
                   help="wait this long for the coordinator to publish the campaign (default 600)")
    w.add_argument("--summary", metavar="FILE", help="write trials and storage round trips as JSON at the end")
    w.add_argument("--quiet", action="store_true", help="print only the summary line")
    shared(w)
    w.set_defaults(func=cmd_worker)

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
