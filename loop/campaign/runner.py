"""The closed loop: rounds of Optuna trials, promotion, a lab batch, import and the surrogate's update.

One round ``k``:

1. **Scorer.** The registry's current surrogate (round 1: the ``init`` model), or the
   prior of :mod:`loop.campaign.acquisition` while the rank gate withholds it or no
   surrogate exists (:mod:`loop.campaign.scoring`), is fixed for the round and
   recorded (``rounds.json``), so a resumed round scores as it began.
2. **Study.** Round ``k`` has its own study ``<name>/r<kk>`` whose objective
   is that scorer. From round 2 on it is seeded once with every finished trial
   of the earlier rounds, re-scored by the new scorer from their run folders
   (no TO is repeated; ``origin = 'seeded'``), so that the sampler learns from
   all the work so far on one consistent scale.
3. **Trials.** Until ``trials_per_round`` trials of the round are finished:
   ask, draw the genome (:func:`loop.campaign.space.suggest_design`), run TO at
   the screening level (open loop: the full level) into the design's run folder
   (:func:`loop.campaign.evaluate.run_design`, reused when finished), score,
   tell. Every trial keeps as user attributes its genome (JSON), fidelity,
   design id, run folder, TO result, scores, round, worker and, where it
   applies, ``fail_reason``, ``final`` and ``retry_of``. A TO the optimiser
   rejects, or a design whose TO failed, is a failed trial with ``final = True``
   (it counts as done and is not re-asked).
4. **Promotion.** The best ``promote`` trials (Pareto rank, then the first
   objective) are optimised again at the full level and scored (a model trained
   on screening/full pairs gives each its screening run's score); each becomes a
   trial of ``<name>/full`` (``origin = 'promoted'``).
5. **Batch.** ``designs_per_round`` promoted designs, not tested before, by
   greedy max-min distance (:mod:`loop.campaign.selection`).
6. **Lab, import, update** (:mod:`loop.campaign.labround`,
   :mod:`loop.campaign.retraining`: the correction of a frozen model, or a refit on
   the campaign's screening/full pairs, and the evidence the next round's gate reads).

:class:`Campaign` runs the rounds (this module: start, the record for workers,
lab and import); its parts do the steps, each behind the interface
:class:`loop.campaign.context.CampaignContext`: :class:`~loop.campaign.scoring.Scoring`
(step 1), :class:`~loop.campaign.trials.Trials` (steps 2-3 and recovery),
:class:`~loop.campaign.promotion.Promotion` (steps 4-5) and
:class:`~loop.campaign.retraining.Retraining` (step 6).

Resume: trials found RUNNING whose worker is gone (its process died, or an
earlier session of this process raised; for a worker on another machine: its
heartbeat stopped for ``stale_after_s``, :mod:`loop.campaign.heartbeat`) are
told FAIL with ``fail_reason`` and ``final = False``, and their parameters
are enqueued again (``retry_of``); the re-asked trial lands in the same run
folder and resumes its checkpoint (on the same machine). A ``KeyboardInterrupt`` does the same at once. Steps 4-6 run
under the campaign lock and record their results before the round's status
moves on (:mod:`loop.campaign.state`), so no finished step is repeated and a
lab round once imported is not imported again. Several workers on one
machine may run ``campaign run`` at once: trials are shared through the
storage; steps 4-6 are done by whichever worker holds the lock.

Several machines: with an RDB storage shared by workers
(:mod:`loop.campaign.worker`), ``campaign run`` is the coordinator: it
publishes the campaign and each round's status and scorer in the study
``<name>/campaign`` (:mod:`loop.campaign.record`), uploads every trial's run
folder and each surrogate version it scores with to the artifact store
(:mod:`loop.campaign.artifacts`), and fetches the workers' run folders
before promotion and seeding.
"""

from __future__ import annotations

import datetime as _dt
import os
import socket
import uuid
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path
from typing import TYPE_CHECKING, Any

from loop.campaign.config import CampaignConfig
from loop.campaign.promotion import Promotion
from loop.campaign.retraining import Retraining
from loop.campaign.scoring import Scoring
from loop.campaign.state import CampaignPaths, check_config
from loop.campaign.trials import Trials, finished_asked
from loop.errors import LoopError

if TYPE_CHECKING:
    from loop.campaign.record import ClusterOptions

__all__ = ["Campaign", "CampaignResult", "run_campaign"]

#: The environment variable that names this machine in trial records (default: the host name). Give each
#: container its own where containers share a host name but not a process table.
ENV_HOST = "GRIPFORGE_WORKER_HOST"


@dataclass
class CampaignResult:
    """What :func:`run_campaign` ended with."""

    config: CampaignConfig
    rounds_done: int
    waiting: bool
    message: str


def run_campaign(cfg: CampaignConfig, log: Callable[[str], None] | None = print, poll_s: float = 2.0,
                 options: ClusterOptions | None = None) -> CampaignResult:
    """Run or resume a campaign until its last round is done (or a rig round waits for logs)."""
    return Campaign(cfg, log, poll_s, options).run()


class Campaign:
    """One worker of a campaign.

    Parameters
    ----------
    cfg : CampaignConfig
    log : callable, optional
        Receives one line per event; None is silent.
    poll_s : float
        Sleep between checks while other workers finish the round's trials.
    options : ClusterOptions, optional
        Staleness timeout, artifact store, database secret and retries (:mod:`loop.campaign.record`).
    """

    def __init__(self, cfg: CampaignConfig, log: Callable[[str], None] | None = print, poll_s: float = 2.0,
                 options: ClusterOptions | None = None) -> None:
        import psutil

        from loop.campaign.heartbeat import StaleWatch
        from loop.campaign.record import ClusterOptions

        self.cfg = cfg
        self.paths = CampaignPaths(cfg.campaign_dir)
        self.say = log or (lambda _line: None)
        self.poll_s = poll_s
        self.options = options or ClusterOptions()
        self.session = uuid.uuid4().hex
        self.worker = {"host": os.environ.get(ENV_HOST) or socket.gethostname(), "pid": os.getpid(),
                       "started": psutil.Process().create_time(), "session": self.session}
        self._storage: Any = None
        self._artifacts: Any = None
        self._record: Any = None
        self.watch = StaleWatch(self.options.stale_after_s)
        self.trials = Trials(self)
        self.scoring = Scoring(self)
        self.promotion = Promotion(self)
        self.retraining = Retraining(self)

    @property
    def storage(self) -> Any:
        if self._storage is None:
            from loop.campaign.storage import open_storage

            self._storage = open_storage(self.cfg.storage_spec(), self.options.storage_secret, self.options.retry,
                                         self.say)
        return self._storage

    @property
    def artifacts_spec(self) -> str | None:
        """The artifact store: ``--artifacts``, else ``<campaign>/artifacts`` for an RDB storage, else none."""
        if self.options.artifacts:
            return self.options.artifacts
        return None if self.cfg.storage_spec().startswith("journal:") else str(self.paths.root / "artifacts")

    @property
    def artifact_store(self) -> Any:
        if self._artifacts is None and self.artifacts_spec is not None:
            from loop.campaign.artifacts import open_artifact_store

            self._artifacts = open_artifact_store(self.artifacts_spec)
        return self._artifacts

    @property
    def objectives(self) -> tuple:
        return self.cfg.acquisition.objectives

    # --- the campaign --------------------------------------------------------------------
    def start(self) -> None:
        """Create the campaign folder and record the config, or check that it matches the recorded one."""
        from fem.output.io import atomic_write_json
        from loop.baseline.run import provenance

        with self.paths.locked():
            self.paths.create()
            resolved = self.cfg.as_dict()
            if self.paths.exists():
                check_config(self.paths.read_config()["config"], resolved)
            else:
                now = _dt.datetime.now(_dt.UTC).isoformat(timespec="seconds")
                atomic_write_json(self.paths.config_file, {"config": resolved, "created": now, **provenance()})
        self.publish()

    # --- the record workers read (loop.campaign.record) -------------------------------------
    def publish(self, **attrs: Any) -> None:
        """Publish the campaign for workers (first call), then the given record attributes (``state``, ``round``)."""
        from loop.campaign.record import publish_campaign

        if self._record is None:
            spec = None if self.artifacts_spec is None else str(self.artifacts_spec)
            self._record = publish_campaign(self.storage, self.cfg, self.options, spec, self.worker)
        for key, value in attrs.items():
            self._record.set_user_attr(key, value)

    def publish_round(self, k: int, status: str) -> None:
        """Round ``k``'s status for workers, with its scorer (a surrogate version goes to the artifact store)."""
        if self._record is None:
            self.publish()
        info = dict(self.paths.round(k).get("scorer") or {})
        if info.get("kind") == "surrogate" and self.artifact_store is not None:
            from loop.campaign.acquisition import measured_values
            from loop.campaign.artifacts import upload_folder

            uploaded = self._record.user_attrs.get("registry") or {}
            if info["version"] not in uploaded:
                uploaded[info["version"]] = upload_folder(self.artifact_store, self.paths.registry / info["version"],
                                                          self._record)
                self._record.set_user_attr("registry", uploaded)
            measured = measured_values(self.paths.store, self.objectives, self.cfg.lab.durability_cycles)
            info["best"] = {o.name: max((v[o.name] for v in measured.values() if o.name in v), default=0.0)
                            for o in self.objectives}
            info["artifact"] = uploaded[info["version"]]
        self.publish(round={"k": k, "status": status, "scorer": info})

    def fetch_folders(self, trials: list) -> int:
        """Bring the run folders of trials evaluated on other machines in from the artifact store; how many."""
        from loop.campaign.artifacts import fetch_folder

        n = 0
        for t in trials:
            artifact, rel = t.user_attrs.get("artifact"), t.user_attrs.get("run_dir")
            if not artifact or not rel or (self.paths.root / rel / "result.json").is_file():
                continue
            if self.artifact_store is None:
                raise LoopError(f"trial {t.number}'s run folder is in an artifact store; give campaign run "
                                "--artifacts (the store the workers upload to)")
            n += fetch_folder(self.artifact_store, artifact, self.paths.root / rel)
        return n

    def run(self) -> CampaignResult:
        """Every round not done yet, in order."""
        self.start()
        cfg = self.cfg
        for k in range(1, cfg.rounds + 1):
            if self.paths.round(k)["status"] == "done":
                continue
            self.say(f"{cfg.name}: round {k}/{cfg.rounds}")
            if not self.run_round(k):
                msg = (f"{cfg.name}: round {k} waits for its lab logs; put them in the inbox and run "
                       f"gripforge campaign run {cfg.source} again")
                self.say(msg)
                self.publish(state="waiting")
                return CampaignResult(cfg, k - 1, True, msg)
        self.publish(state="done")
        msg = f"{cfg.name}: {cfg.rounds} round(s) done; campaign folder {self.paths.root}"
        self.say(msg)
        return CampaignResult(cfg, cfg.rounds, False, msg)

    def run_round(self, k: int) -> bool:
        """Round ``k``; False when it stopped to wait for lab logs."""
        scorer = self.scoring.round_scorer(k)
        study = self.trials.round_study(k)
        if k > 1:
            self.trials.seed_study(k, study, scorer)
        self.publish(state="running")
        self.publish_round(k, "trials")
        study = self.trials.round_study(k)  # the sampler's seed decided right before the first ask, as it sees others
        self.trials.run_trials(k, study, scorer)
        self.publish_round(k, "closed")
        self.fetch_folders(finished_asked(study))
        with self.paths.locked():
            rec = self.paths.round(k)
            if rec["status"] == "trials":
                rec = self.promotion.promote(k, study, scorer)
            if rec["status"] == "promoted":
                rec = self.promotion.select(k, rec)
            if rec["status"] == "selected":
                rec = self.lab(k, rec)
                if rec is None:
                    return False
            if rec["status"] == "tested":
                rec = self.import_round(k, rec)
            if rec["status"] == "imported":
                rec = self.retraining.retrain(k)
        return True

    # --- lab and import --------------------------------------------------------------------
    def lab(self, k: int, rec: dict) -> dict | None:
        """Write the plan and get the logs (virtual lab, or the rig's inbox); None while waiting."""
        from loop.campaign.labround import find_logs, write_round_plan

        if not rec["batch"]:
            self.say(f"  round {k}: no design to test (every promoted design failed or was tested before)")
            return self.paths.update_round(k, logs=[], status="tested")
        if not rec.get("plan"):
            plan = write_round_plan(self.cfg, self.paths, k, rec["batch"])
            rec = self.paths.update_round(k, plan=self.paths.relative(plan))
            if self.cfg.lab.backend == "rig":
                self.say(f"  round {k}: plan written to {plan}")
        logs = find_logs(self.cfg, self.paths, k, self.say)
        if not logs:
            return None
        return self.paths.update_round(k, logs=[self.paths.relative(p) for p in logs], status="tested")

    def import_round(self, k: int, rec: dict) -> dict:
        """Import the round's logs into the store (files already there are skipped) and record the measurements."""
        from loop.campaign.acquisition import measured_values
        from loop.campaign.labround import import_logs

        logs = [self.paths.root / p for p in rec.get("logs") or []]
        report = import_logs(self.paths, logs) if logs else {"added": 0, "quarantined": 0}
        if report.get("quarantined"):
            self.say(f"  round {k}: {report['quarantined']} log row(s) quarantined -> "
                     f"{self.paths.root / report['quarantine_file']}")
        measured = measured_values(self.paths.store, self.objectives, self.cfg.lab.durability_cycles,
                                   rec.get("batch") or [])
        first = self.objectives[0].name
        best = max((v.get(first, float("-inf")) for v in measured.values()), default=None)
        self.say(f"  round {k}: imported {report['added']} grasp(s); best measured {first} "
                 f"{'-' if best is None else f'{best:.4g} N'}")
        return self.paths.update_round(k, **{"import": report, "measured": measured, "status": "imported"})


def campaign_folder(path: str | Path) -> CampaignPaths:
    """The :class:`CampaignPaths` of an existing campaign folder."""
    paths = CampaignPaths(path)
    if not paths.exists():
        raise LoopError(f"{path}: not a campaign folder (no campaign.json); start it with gripforge campaign run")
    return paths
