"""A campaign's lab round: a test plan out, grasp logs in, imported once.

The plan of round ``k`` has the id ``r<kk>-<campaign>`` (its prefix names the
round for :func:`surrogate.schema.campaign_round`) and tests the batch with
the config's objects, poses, repeats, vacuum and durability retest
(:func:`loop.lab.plan.build_plan`).

* ``virtual``: the plan goes to ``lab/r<kk>-plan.csv``, the virtual lab
  answers it (:func:`loop.lab.virtual.emulate`, seeded by the campaign seed)
  into ``lab/r<kk>.log.parquet``; an existing log is reused.
* ``rig``: the plan goes to the outbox folder (``rig/outbox/<plan_id>.csv``);
  the operator's logs are read from the inbox, every file whose name starts
  with the plan id and ends in ``.csv``, ``.parquet`` or ``.jsonl``. Without
  them the round waits (``lab.wait_s``, polling every ``lab.poll_s``) and
  then stops; ``campaign run`` again picks it up.

The import (:meth:`loop.lab.store.LogStore.import_files`) checks the design
ids against the design archive and skips files it already holds, so a round
is never imported twice.
"""

from __future__ import annotations

import time
from collections.abc import Callable, Sequence
from pathlib import Path

from loop.campaign.config import CampaignConfig
from loop.campaign.state import CampaignPaths
from loop.errors import LoopError

__all__ = ["LOG_SUFFIXES", "find_logs", "import_logs", "plan_id", "write_round_plan"]

LOG_SUFFIXES = (".csv", ".parquet", ".jsonl")


def plan_id(cfg: CampaignConfig, k: int) -> str:
    return f"r{k:02d}-{cfg.name}"


def _folder(paths: CampaignPaths, name: str) -> Path:
    p = Path(name)
    return p if p.is_absolute() else paths.root / p


def write_round_plan(cfg: CampaignConfig, paths: CampaignPaths, k: int, batch: Sequence[str]) -> Path:
    """Write round ``k``'s plan (virtual: into ``lab/``; rig: into the outbox) and return its path."""
    from loop.lab.plan import build_plan, write_plan

    lab = cfg.lab
    rows = build_plan(list(batch), lab.objects, lab.repeats, lab.poses if isinstance(lab.poses, str)
                      else list(lab.poses), lab.vacuum_kPa, lab.durability_cycles, 0, plan_id(cfg, k))
    folder = paths.lab if lab.backend == "virtual" else _folder(paths, lab.outbox)
    folder.mkdir(parents=True, exist_ok=True)
    name = f"r{k:02d}-plan.csv" if lab.backend == "virtual" else f"{plan_id(cfg, k)}.csv"
    return write_plan(folder / name, rows)


def find_logs(cfg: CampaignConfig, paths: CampaignPaths, k: int, log: Callable[[str], None] = print
              ) -> list[Path]:
    """The logs of round ``k``: made by the virtual lab, or found in the rig's inbox (waiting up to ``wait_s``)."""
    lab = cfg.lab
    if lab.backend == "virtual":
        out = paths.lab / f"r{k:02d}.log.parquet"
        if not out.is_file():
            from loop.lab.archive import DesignArchive
            from loop.lab.plan import read_plan
            from loop.lab.schema import write_log
            from loop.lab.virtual import emulate

            plan = read_plan(paths.lab / f"r{k:02d}-plan.csv")
            table, _ = emulate(plan, DesignArchive(paths.designs), lab.virtual, seed=cfg.seed)
            write_log(out, table)
        return [out]
    inbox = _folder(paths, lab.inbox)
    inbox.mkdir(parents=True, exist_ok=True)
    prefix = plan_id(cfg, k)
    deadline = time.monotonic() + lab.wait_s
    told = False
    while True:
        found = sorted(p for p in inbox.iterdir() if p.is_file() and p.name.startswith(prefix)
                       and p.suffix.lower() in LOG_SUFFIXES and not p.name.startswith("."))
        if found or time.monotonic() >= deadline:
            return found
        if not told:
            log(f"round {k}: waiting up to {lab.wait_s:g} s for logs {prefix}*.csv|parquet|jsonl in {inbox}")
            told = True
        time.sleep(min(lab.poll_s, max(0.0, deadline - time.monotonic())))


def import_logs(paths: CampaignPaths, logs: Sequence[Path]) -> dict:
    """Import logs into the campaign's store; returns the counts (a quarantine is reported, not fatal)."""
    from loop.lab.archive import DesignArchive
    from loop.lab.store import LogStore

    if not logs:
        raise LoopError("no log files to import")
    report = LogStore(paths.store).import_files(list(logs), DesignArchive(paths.designs).ids())
    quarantine = None if report.quarantine_file is None else paths.relative(report.quarantine_file)
    # paths relative to the campaign folder, as the round's other records keep them: a campaign folder that is
    # moved or committed names no folder of the machine it ran on
    return {"files": [paths.relative(f.path) for f in report.files], "added": report.added,
            "quarantined": report.quarantined, "quarantine_file": quarantine,
            "statuses": [f.status for f in report.files]}
