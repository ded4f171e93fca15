"""``gripforge campaign run|worker|status|report``: closed-loop (or open-loop) design campaigns.

::

    gripforge campaign run CONFIG [--quiet] [--poll S] [--stale-after S] [--artifacts DIR|s3://BUCKET]
                                  [--storage-secret FILE] [--retry-for S]
    gripforge campaign worker NAME --storage URL [--workdir DIR] [--artifacts DIR|s3://BUCKET]
                                  [--storage-secret FILE] [--retry-for S] [--poll S] [--wait S] [--summary FILE]
    gripforge campaign status NAME [--root DIR] [--json] [--storage-secret FILE] [--retry-for S]
    gripforge campaign report NAME [--root DIR] [--out DIR] [--storage-secret FILE] [--retry-for S]

``NAME`` is a campaign folder, the campaign's config file, or a campaign name
under ``--root`` (default ``runs/`` under the current folder,
:data:`loop.defaults.RUNS_ROOT`, where a config that names no ``out`` writes);
for ``worker`` it is the campaign's name in the storage. ``run`` starts a
campaign or resumes it where it stopped (it is the coordinator when the
config's storage is an RDB URL shared with workers); exit status 0 when every
round is done, 3 when a rig round waits for its logs. ``worker`` evaluates
the trials of a campaign whose coordinator runs elsewhere
(:mod:`loop.campaign.worker`); exit status 0 when the coordinator says done.
``status`` and ``report`` only read: they try the storage for ``--retry-for``
seconds (default :data:`READ_RETRY_S`), saying on stderr what they wait for.

A storage URL never holds a password (user info or a query parameter such as
``?password=``): ``--storage`` and ``GRIPFORGE_STORAGE`` with one are refused;
the password comes from ``--storage-secret FILE`` or the environment
(:mod:`loop.campaign.secrets`). ``--json`` prints valid JSON (a non-finite
number is ``null``).
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

from loop.defaults import RUNS_ROOT, under_runs
from loop.errors import LoopError

#: Where ``status`` and ``report`` look for a campaign given by name (``runs/``).
DEFAULT_ROOT = str(RUNS_ROOT)
#: How long the read-only commands try the storage by default (s).
READ_RETRY_S = 10.0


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
                    f"file, or --root DIR (default {DEFAULT_ROOT}/ under the current folder)")


def _options(args: argparse.Namespace, **extra: object) -> object:
    import os

    from loop.campaign.record import ClusterOptions
    from loop.campaign.retry import RetryPolicy
    from loop.campaign.secrets import ENV_PASSWORD_FILE

    if args.storage_secret:  # the status and report written at the end open the storage too
        os.environ[ENV_PASSWORD_FILE] = str(Path(args.storage_secret).expanduser().resolve())
    if args.retry_for < 0:
        raise LoopError(f"--retry-for {args.retry_for}: give seconds >= 0 (how long storage calls are retried)")
    if args.artifacts and "://" in args.artifacts:  # published to workers and printed: no keys in it
        from loop.campaign.secrets import check_url

        check_url(args.artifacts, "--artifacts")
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

    from loop.campaign.secrets import check_url
    from loop.campaign.worker import run_worker

    url = args.storage or os.environ.get("GRIPFORGE_STORAGE")
    if not url:
        raise LoopError("campaign worker needs --storage URL (or GRIPFORGE_STORAGE), the coordinator's RDB storage")
    check_url(url, "--storage" if args.storage else "GRIPFORGE_STORAGE")  # shows in ps, logs and the summary
    if args.poll <= 0 or args.wait < 0:
        raise LoopError("--poll takes seconds > 0, --wait seconds >= 0")

    def stop(signum: int, _frame: object) -> None:  # SIGTERM: fail the running trial and re-ask it, as Ctrl-C does
        raise KeyboardInterrupt

    signal.signal(signal.SIGTERM, stop)
    result = run_worker(args.name, url, _options(args), args.workdir, log=None if args.quiet else print,
                        poll_s=args.poll, wait_s=args.wait)
    if args.summary:
        from fem.output.io import atomic_write_json, json_safe

        atomic_write_json(Path(args.summary), json_safe(result.as_dict()))
    per = (f"{1000 * result.trial_storage_s / result.trials:.0f} ms and "
           f"{result.trial_storage_calls / result.trials:.0f} call(s) per trial") if result.trials else "no trial"
    print(f"worker: {result.trials} trial(s) in {result.seconds:.1f} s; storage round trips {per}; "
          f"{result.storage_calls} call(s), {result.storage_s:.2f} s in all (polling included)")
    return 0


def _read_only(args: argparse.Namespace, command: str) -> object:
    """The storage settings of ``status``/``report``: ``--retry-for`` seconds, progress on stderr."""
    from loop.campaign.retry import RetryPolicy
    from loop.campaign.storage import storage_defaults

    if args.retry_for < 0:
        raise LoopError(f"--retry-for {args.retry_for}: give seconds >= 0 (how long the storage is tried)")
    told = [False]

    def say(line: str) -> None:
        if not told[0]:
            told[0] = True
            print(f"gripforge campaign {command}: waiting for the campaign's storage (trying for up to "
                  f"{args.retry_for:g} s; --retry-for S to change)", file=sys.stderr, flush=True)
        print(f"  {line}", file=sys.stderr, flush=True)

    policy = RetryPolicy(max_s=max(1.0, min(30.0, args.retry_for / 4)), give_up_s=args.retry_for)
    secret = str(Path(args.storage_secret).expanduser()) if args.storage_secret else None
    return storage_defaults(secret_file=secret, retry=policy, say=say)


def json_text(value: object) -> str:
    """``value`` as valid JSON (indent 2): a non-finite number becomes ``null``."""
    from fem.output.io import json_safe

    return json.dumps(json_safe(value), indent=2, allow_nan=False)


def cmd_status(args: argparse.Namespace) -> int:
    from loop.campaign.report import campaign_status
    from loop.campaign.runner import campaign_folder
    from loop.campaign.secrets import redact

    paths = campaign_folder(resolve(args.name, args.root))
    with _read_only(args, "status"):
        status = campaign_status(paths)
    status["storage"] = redact(str(status.get("storage")))
    if args.json:
        print(json_text(status))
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

    paths = campaign_folder(resolve(args.name, args.root))
    folder = Path(args.out) if args.out else paths.report
    fresh = not folder.exists()
    try:
        with _read_only(args, "report"):
            status = write_report(paths, args.out)
    except BaseException:
        if fresh and folder.is_dir() and not any(folder.iterdir()):  # no empty report folder left behind
            folder.rmdir()
        raise
    files = status["files"]
    print(f"report of campaign {status['name']}: {len(status['tested'])} tested design(s) -> "
          f"{Path(files['json']).parent}")
    for key in ("report_md", "history", "gallery", "scorer", "pareto", "designs_md"):
        if key in files:
            print(f"  {key}: {files[key]}")
    return 0


def _fmt(v: float | None) -> str:
    import math

    return "-" if v is None or not math.isfinite(v) else f"{v:.4g}"


def register(subparsers: argparse._SubParsersAction) -> None:
    """Add ``campaign`` with its sub-commands ``run``, ``worker``, ``status`` and ``report``."""
    p = subparsers.add_parser("campaign", help="closed-loop design campaigns (Optuna, surrogate, lab rounds)",
                              description="Evolve CPPN genomes with Optuna, guided by the grip-force surrogate, "
                                          "with lab rounds; stop and resume at any point.")
    sub = p.add_subparsers(dest="campaign_command", required=True)

    def secret(q: argparse.ArgumentParser) -> None:
        q.add_argument("--storage-secret", metavar="FILE",
                       help="file whose first line is the database password (chmod 600); or GRIPFORGE_DB_PASSWORD, "
                            "PGPASSWORD, ~/.pgpass (a storage URL never holds the password)")

    def shared(q: argparse.ArgumentParser) -> None:
        q.add_argument("--artifacts", metavar="DIR|s3://BUCKET",
                       help="artifact store of run folders and surrogate versions (run: default <campaign>/artifacts "
                            "for an RDB storage; worker: default the one the coordinator published)")
        secret(q)
        q.add_argument("--retry-for", type=float, default=600.0, metavar="S",
                       help="retry storage calls with backoff for this long when the database is away (default 600)")

    r = sub.add_parser("run", help="start or resume a campaign (the coordinator of its workers)",
                       description="Start or resume a campaign. It is written to <out>/<name>: out as the config "
                                   f"gives it (relative to the config file), else {DEFAULT_ROOT}/ under the current "
                                   "folder, where campaign status and report find it by name.")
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
                                                    "(default $GRIPFORGE_STORAGE); never with a password in it: "
                                                    "give that by --storage-secret FILE")
    w.add_argument("--workdir", default=str(under_runs("workers")), metavar="DIR",
                   help=f"this worker's folder; run folders go to DIR/NAME/designs (default {under_runs('workers')} "
                        "under the current folder)")
    w.add_argument("--poll", type=float, default=5.0, metavar="S",
                   help="sleep when there is nothing to ask (default 5)")
    w.add_argument("--wait", type=float, default=600.0, metavar="S",
                   help="wait this long for the coordinator to publish the campaign (default 600)")
    w.add_argument("--summary", metavar="FILE", help="write trials and storage round trips as JSON at the end")
    w.add_argument("--quiet", action="store_true", help="print only the summary line")
    shared(w)
    w.set_defaults(func=cmd_worker)

    report_help = ("figures: scores and measured forces per round, the tested designs, score against measured "
                   "force (Spearman); a Pareto front only with two or more objectives; report.md and the designs table")
    for name, func, text in (("status", cmd_status, "rounds, trials, best measured designs, surrogate version"),
                             ("report", cmd_report, report_help)):
        s = sub.add_parser(name, help=text)
        s.add_argument("name", metavar="NAME", help="campaign folder, config file, or name under --root")
        s.add_argument("--root", default=DEFAULT_ROOT,
                       help=f"folder of campaigns (default {DEFAULT_ROOT}/ under the current folder, where campaign "
                            "run writes a config that names no out)")
        secret(s)
        s.add_argument("--retry-for", type=float, default=READ_RETRY_S, metavar="S",
                       help=f"try the storage this long when the database is away, then fail (default "
                            f"{READ_RETRY_S:g})")
        if name == "status":
            s.add_argument("--json", action="store_true", help="print one JSON object")
        else:
            s.add_argument("--out", help="report folder (default <campaign>/report)")
        s.set_defaults(func=func)
