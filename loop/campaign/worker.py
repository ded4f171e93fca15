"""``gripforge campaign worker``: the trials of a campaign, on any number of machines, through a shared storage.

One coordinator (``gripforge campaign run CONFIG``, the config's ``storage``
an RDB URL such as ``postgresql://gripforge@db.lab/gripforge``) owns the
rounds: it publishes the campaign and each round's scorer
(:mod:`loop.campaign.record`), evaluates trials itself, fails the trials of
workers that stopped beating (:mod:`loop.campaign.heartbeat`), and runs
promotion, the lab round and retraining. A worker
(:class:`Worker`, :func:`run_worker`):

1. waits for the record of campaign ``NAME`` and rebuilds from it what a
   trial needs (scenes written into its own folder ``<workdir>/<NAME>``);
2. per loop: reads the record; while round ``k`` asks trials and has fewer
   than ``trials_per_round`` finished or running, asks one trial of the
   study ``<NAME>/r<kk>`` and evaluates it on the same path the coordinator
   does (:meth:`loop.campaign.trials.Trials.evaluate_trial`: TO at the
   screening level into ``designs/<design id>``, score, heartbeat while it
   runs, the run folder uploaded to the artifact store, tell);
3. takes the round's scorer from the record at every trial: the prior, or
   the surrogate version the coordinator promoted, downloaded once from the
   artifact store into its own ``registry/`` (SHA-256 checked);
4. ends when the record says ``done``.

Every storage call is retried with backoff (:mod:`loop.campaign.retry`), so a
database restart costs a pause; a worker that is stopped with SIGTERM or
Ctrl-C fails its running trial at once and re-asks it, one that is killed is
found by the coordinator after the staleness timeout.
"""

from __future__ import annotations

import time
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from loop.campaign.config import CampaignConfig
from loop.campaign.record import ClusterOptions
from loop.campaign.runner import Campaign
from loop.campaign.trials import Trials
from loop.defaults import under_runs
from loop.errors import LoopError

__all__ = ["DEFAULT_WORKDIR", "Worker", "WorkerResult", "run_worker", "wait_for_record"]

#: A worker's folder of campaigns unless ``--workdir`` names one: ``runs/workers`` under the current folder.
DEFAULT_WORKDIR = under_runs("workers")


@dataclass(frozen=True)
class WorkerResult:
    """What a worker did: trials it evaluated, and its storage round trips.

    ``trial_storage_s`` is the time in storage calls while evaluating trials (ask, attributes, the artifact's
    record, tell; heartbeats run beside and are not counted), ``storage_s`` all of it (polling included).
    """

    name: str
    trials: int
    seconds: float
    trial_seconds: float
    trial_storage_calls: int
    trial_storage_s: float
    storage_calls: int
    storage_s: float
    storage_stats: dict

    def as_dict(self) -> dict:
        n = self.trials or None
        return {"campaign": self.name, "trials": self.trials, "seconds": self.seconds,
                "trial_seconds": self.trial_seconds,
                "trial_storage_calls": self.trial_storage_calls, "trial_storage_s": self.trial_storage_s,
                "storage_s_per_trial": None if n is None else self.trial_storage_s / n,
                "storage_calls_per_trial": None if n is None else self.trial_storage_calls / n,
                "storage_calls": self.storage_calls, "storage_s": self.storage_s,
                "storage_stats": {k: {"calls": c, "seconds": s} for k, (c, s) in sorted(self.storage_stats.items())}}


def wait_for_record(storage: Any, name: str, wait_s: float, poll_s: float,
                    say: Callable[[str], None] = lambda _line: None) -> dict:
    """The published record of campaign ``name``, waiting up to ``wait_s`` for a coordinator to publish it."""
    from loop.campaign.record import read_record

    t0 = time.monotonic()
    told = False
    while True:
        record = read_record(storage, name)
        if record is not None:
            return record
        if time.monotonic() - t0 >= wait_s:
            raise LoopError(f"campaign {name!r}: no coordinator has published it in this storage (waited "
                            f"{wait_s:g} s); start gripforge campaign run CONFIG with the same storage first")
        if not told:
            say(f"campaign {name}: waiting for the coordinator to publish it")
            told = True
        time.sleep(poll_s)


class WorkerTrials(Trials):
    """The trials as a worker runs them: its samplers seeded by its session too."""

    def round_study(self, k: int) -> Any:
        """Round ``k``'s study with a sampler seeded by (seed, round, trials so far, this worker's session).

        Workers open a round's study at the same moment when it is published; a seed of their own keeps
        their first (random start-up) draws apart, which the coordinator's rule (the pid only while others
        run) would not.
        """
        from loop.campaign.storage import make_sampler, sampler_seed

        study = super().round_study(k)
        n = len(study.get_trials(deepcopy=False))
        study.sampler = make_sampler(self.campaign.cfg.sampler.kind, self.campaign.cfg.sampler.options,
                                     sampler_seed(self.campaign.cfg.seed, k, n, self.campaign.session))
        return study


class Worker(Campaign):
    """A campaign process that only evaluates trials (module docstring).

    Parameters
    ----------
    cfg : CampaignConfig
        From :func:`loop.campaign.record.worker_config`.
    storage : optuna.storages.BaseStorage
        The shared storage, opened (retrying).
    artifacts : str or None
        The artifact store (``--artifacts``, else the one the coordinator published).
    log : callable, optional
    poll_s : float
        Sleep between checks while there is nothing to ask.
    options : ClusterOptions, optional
    """

    def __init__(self, cfg: CampaignConfig, storage: Any, artifacts: str | None,
                 log: Callable[[str], None] | None = print, poll_s: float = 5.0,
                 options: ClusterOptions | None = None) -> None:
        super().__init__(cfg, log, poll_s, options)
        self._storage = storage
        self._artifacts_spec = artifacts
        self.trials = WorkerTrials(self)
        self.evaluated = 0

    @property
    def artifacts_spec(self) -> str | None:
        return self._artifacts_spec

    def scorer_for(self, info: dict) -> Any:
        """The scorer the record names: the prior, or a surrogate version fetched from the artifact store."""
        from loop.campaign.acquisition import PriorScorer, SurrogateScorer

        if info.get("kind") != "surrogate":
            return PriorScorer(self.cfg.acquisition)
        if not info.get("artifact") or self.artifact_store is None:
            raise LoopError(f"campaign {self.cfg.name}: the round's surrogate {info.get('version')} is not in an "
                            "artifact store; start the coordinator with --artifacts and give workers the same store")
        from loop.campaign.artifacts import fetch_folder

        version = info["version"]
        if fetch_folder(self.artifact_store, info["artifact"], self.paths.registry / version, marker="model.json"):
            self.say(f"  surrogate {version}: fetched from the artifact store")
        return SurrogateScorer(self.paths.registry, version, self.cfg.acquisition, self.cfg.lab, info.get("best"),
                               info.get("correction"))

    def run(self) -> WorkerResult:  # type: ignore[override]
        """Evaluate trials until the coordinator publishes ``done``."""
        from loop.campaign.record import read_record

        t0 = time.monotonic()
        self.paths.create()
        stats = getattr(self.storage, "stats", {})

        def spent() -> tuple[int, float]:
            return int(sum(n for n, _ in stats.values())), float(sum(s for _, s in stats.values()))

        in_trials = [0, 0.0, 0.0]  # storage calls, storage seconds, wall seconds while evaluating trials
        current: tuple | None = None  # (k, scorer record, study, scorer)
        while True:
            record = read_record(self.storage, self.cfg.name)
            if record is None:
                raise LoopError(f"campaign {self.cfg.name}: its record left the storage; was the study deleted?")
            if record.get("state") == "done":
                self.say(f"{self.cfg.name}: the coordinator says done; {self.evaluated} trial(s) evaluated here")
                break
            r = record.get("round") or {}
            if r.get("status") != "trials":
                time.sleep(self.poll_s)
                continue
            k, info = int(r["k"]), r.get("scorer") or {}
            if current is None or current[0] != k or current[1] != info:
                study = self.trials.round_study(k)
                scorer = self.scorer_for(info)
                current = (k, info, study, scorer)
                self.say(f"{self.cfg.name}: round {k}, scorer {scorer.label}")
            _, _, study, scorer = current
            if self.trials.next_step(study, self.cfg.trials_per_round) == "ask":
                (c0, s0), w0 = spent(), time.monotonic()
                self.trials.evaluate_trial(k, study, scorer, self.cfg.trials_per_round)
                (c1, s1), w1 = spent(), time.monotonic()
                in_trials[0] += c1 - c0
                in_trials[1] += s1 - s0
                in_trials[2] += w1 - w0
                self.evaluated += 1
            else:
                time.sleep(self.poll_s)
        calls, seconds = spent()
        return WorkerResult(self.cfg.name, self.evaluated, time.monotonic() - t0, in_trials[2], int(in_trials[0]),
                            in_trials[1], calls, seconds, {k: tuple(v) for k, v in stats.items()})


def run_worker(name: str, storage_url: str, options: ClusterOptions | None = None,
               workdir: str | Path = DEFAULT_WORKDIR,
               log: Callable[[str], None] | None = print, poll_s: float = 5.0, wait_s: float = 600.0) -> WorkerResult:
    """Open the storage, wait for campaign ``name``'s record, and evaluate its trials until it is done.

    Parameters
    ----------
    name : str
        The campaign's name (its studies are ``<name>/r<kk>``).
    storage_url : str
        The shared RDB storage, without a password in any form (refused: give it by ``options.storage_secret``
        or the environment, :mod:`loop.campaign.secrets`).
    options : ClusterOptions, optional
        ``artifacts`` overrides the store the coordinator published (another mount point, say);
        ``storage_secret`` and ``retry`` as for the coordinator; the staleness timeout is the coordinator's.
    workdir : path
        This worker's folder of campaigns (run folders under ``<workdir>/<name>/designs``; default
        ``runs/workers``).
    log : callable, optional
    poll_s, wait_s : float
        Sleep while there is nothing to do; how long to wait for the coordinator to publish the campaign.
    """
    from dataclasses import replace

    from loop.campaign.record import worker_config
    from loop.campaign.secrets import check_url, redact
    from loop.campaign.storage import open_storage

    options = options or ClusterOptions()
    say = log or (lambda _line: None)
    if storage_url.startswith("journal:") or "://" not in storage_url:
        raise LoopError(f"--storage {redact(storage_url)!r}: a worker needs an RDB URL such as "
                        "postgresql://user@host/db (a journal file is for workers of one machine: campaign run)")
    check_url(storage_url, "--storage")
    storage = open_storage(storage_url, options.storage_secret, options.retry, say, what="--storage")
    record = wait_for_record(storage, name, wait_s, poll_s, say)
    published = record.get("options") or {}
    artifacts = options.artifacts or published.get("artifacts")
    options = replace(options, stale_after_s=float(published.get("stale_after_s", options.stale_after_s)))
    cfg = worker_config(record, Path(workdir), redact(storage_url))
    worker = Worker(cfg, storage, artifacts, log, poll_s, options)
    say(f"worker {worker.worker['host']}/{worker.worker['pid']}: campaign {name} on {redact(storage_url)}; "
        f"artifacts {artifacts}; folder {worker.paths.root}; heartbeat every {options.heartbeat_s:g} s")
    return worker.run()
