"""The closed loop: rounds of Optuna trials, promotion, a lab batch, import and retraining.

One round ``k``:

1. **Scorer.** The registry's current surrogate (or, before one exists, the
   prior of :mod:`loop.campaign.acquisition`) is fixed for the round and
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
   objective) are optimised again at the full level and scored; each becomes a
   trial of ``<name>/full`` (``origin = 'promoted'``).
5. **Batch.** ``designs_per_round`` promoted designs, not tested before, by
   greedy max-min distance (:mod:`loop.campaign.selection`).
6. **Lab, import, retrain** (:mod:`loop.campaign.labround`,
   :func:`surrogate.workflow.retrain` on the campaign's store and archive).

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
import time
import uuid
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path
from typing import TYPE_CHECKING, Any

from loop.campaign.config import CampaignConfig
from loop.campaign.state import CampaignPaths, check_config
from loop.errors import LoopError

if TYPE_CHECKING:
    from loop.campaign.record import ClusterOptions

__all__ = ["Campaign", "CampaignResult", "run_campaign"]

#: Consecutive trial errors (exceptions, not failed TO) after which the campaign stops: a bug, not a design.
MAX_CONSECUTIVE_ERRORS = 3
#: A RUNNING trial without a worker attribute is stale only after this long (s).
UNCLAIMED_GRACE_S = 60.0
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


def _trial_states() -> Any:
    from optuna.trial import TrialState

    return TrialState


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
        self._errors = 0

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
        scorer = self.round_scorer(k)
        study = self.round_study(k)
        if k > 1:
            self.seed_study(k, study, scorer)
        self.publish(state="running")
        self.publish_round(k, "trials")
        study = self.round_study(k)  # the sampler's seed decided right before the first ask, as it sees others
        self.run_trials(k, study, scorer)
        self.publish_round(k, "closed")
        self.fetch_folders(self._finished_asked(study))
        with self.paths.locked():
            rec = self.paths.round(k)
            if rec["status"] == "trials":
                rec = self.promote(k, study, scorer)
            if rec["status"] == "promoted":
                rec = self.select(k, rec)
            if rec["status"] == "selected":
                rec = self.lab(k, rec)
                if rec is None:
                    return False
            if rec["status"] == "tested":
                rec = self.import_round(k, rec)
            if rec["status"] == "imported":
                rec = self.retrain(k)
        return True

    # --- scorer and study ------------------------------------------------------------------
    def round_scorer(self, k: int) -> Any:
        """The scorer of round ``k`` (decided once and recorded)."""
        from loop.campaign.acquisition import PriorScorer, SurrogateScorer, measured_values

        cfg = self.cfg
        with self.paths.locked():
            info = self.paths.round(k).get("scorer")
            if info is None:
                version = None
                if cfg.surrogate.enabled and (self.paths.registry / "current.json").is_file():
                    from surrogate.registry import Registry

                    version = Registry(self.paths.registry).current()
                info = {"kind": "surrogate", "version": version} if version else \
                    {"kind": "prior", "prior": cfg.acquisition.prior}
                withheld = self._withheld(version) if version else None
                if withheld is not None:
                    info = {"kind": "prior", "prior": cfg.acquisition.prior, "withheld": withheld}
                    self.say(f"  round {k}: scored by the prior: surrogate {version} has a cross-validated R^2 of "
                             f"{withheld['cv_r2']}, not above min_cv_r2 = {withheld['min_cv_r2']}")
                self.paths.update_round(k, scorer=info)
        if info["kind"] == "prior":
            return PriorScorer(cfg.acquisition)
        measured = measured_values(self.paths.store, self.objectives, cfg.lab.durability_cycles)
        best = {o.name: max((v[o.name] for v in measured.values() if o.name in v), default=0.0)
                for o in self.objectives}
        return SurrogateScorer(self.paths.registry, info["version"], cfg.acquisition, cfg.lab, best)

    def _withheld(self, version: str) -> dict | None:
        """Why surrogate ``version`` may not score a round (its cross-validated R^2 is too low), or None.

        A surrogate whose out-of-fold predictions explain less of the measured force than their mean does
        (R^2 <= 0, the default ``min_cv_r2``) ranks designs no better than chance, and on a few tested
        designs often gives most of them one value, which leaves the sampler and the promotion nothing to go
        on; the prior (the screening TO's own score) ranks them by physics until the surrogate has earned it.

        The R^2 is the freshest one of ``version``'s recipe: that of the latest retrain that compared a new
        model with it (refit on its own logs, scored on that retrain's folds, which hold every design tested
        so far), else that of its own card (scored on the designs it was trained with).
        """
        from surrogate.registry import Registry

        floor = self.cfg.surrogate.min_cv_r2
        if floor is None:
            return None
        registry = Registry(self.paths.registry)
        r2, source = ((registry.card(version).get("metrics") or {}).get("cv") or {}).get("r2"), version
        for later in reversed(registry.versions()):
            metrics = registry.card(later).get("metrics") or {}
            if later == version:
                break
            if metrics.get("compared_with") == version and (metrics.get("current_cv") or {}).get("r2") is not None:
                r2, source = metrics["current_cv"]["r2"], later
                break
        if r2 is not None and r2 > floor:
            return None
        return {"version": version, "cv_r2": None if r2 is None else round(float(r2), 4), "min_cv_r2": floor,
                "cv_r2_from": source}

    def round_study(self, k: int) -> Any:
        """The study of round ``k`` with a sampler seeded by (seed, round, trials so far[, pid])."""
        from loop.campaign.storage import make_sampler, open_study, round_study_name, sampler_seed

        cfg = self.cfg
        study = open_study(self.storage, round_study_name(cfg.name, k), len(self.objectives))
        trials = study.get_trials(deepcopy=False)
        others = any(t.state == _trial_states().RUNNING and self._alive(t) for t in trials)
        key = (k, len(trials), os.getpid() if others else 0)
        study.sampler = make_sampler(cfg.sampler.kind, cfg.sampler.options, sampler_seed(cfg.seed, *key))
        return study

    def seed_study(self, k: int, study: Any, scorer: Any) -> None:
        """Add the earlier rounds' finished trials to round ``k``'s study, re-scored (once)."""
        import optuna

        from loop.campaign.storage import round_study_name

        TS = _trial_states()
        with self.paths.locked():
            if self.paths.round(k).get("seeded") is not None:
                return
            have = {t.user_attrs.get("source") for t in study.get_trials(deepcopy=False)
                    if t.user_attrs.get("origin") == "seeded"}
            past = []
            for j in range(1, k):
                old = optuna.load_study(study_name=round_study_name(self.cfg.name, j), storage=self.storage)
                past += [(j, t) for t in old.get_trials(deepcopy=False, states=(TS.COMPLETE,))
                         if t.user_attrs.get("origin") == "asked"]
            past = [(j, t) for j, t in past if f"r{j:02d}#{t.number}" not in have]
            self.fetch_folders([t for _, t in past])
            scores = scorer.score([self.paths.root / t.user_attrs["run_dir"] for _, t in past])
            keep = ("genome", "fidelity", "design_id", "run_dir", "to", "round")
            for (j, t), sc in zip(past, scores, strict=True):
                attrs = {a: t.user_attrs[a] for a in keep if a in t.user_attrs}
                study.add_trial(optuna.trial.create_trial(
                    params=t.params, distributions=t.distributions, values=list(sc.values),
                    user_attrs={**attrs, "origin": "seeded", "source": f"r{j:02d}#{t.number}",
                                "scores": sc.as_dict(self.objectives)}))
            self.paths.update_round(k, seeded=len(past) + len(have - {None}))
            if past:
                self.say(f"  round {k}: seeded its study with {len(past)} earlier trial(s), re-scored by "
                         f"{scorer.label}")

    # --- trials -----------------------------------------------------------------------------
    def _alive(self, t: Any) -> bool:
        """Whether the worker of a RUNNING trial may still be at it."""
        import psutil

        w = t.user_attrs.get("worker")
        if not isinstance(w, dict):
            start = t.datetime_start or _dt.datetime.now()
            return (_dt.datetime.now() - start).total_seconds() < UNCLAIMED_GRACE_S
        if w.get("session") == self.session:
            return True
        if w.get("host") != self.worker["host"]:  # another machine's worker: its heartbeat (loop.campaign.heartbeat)
            return not self.watch.stale(t._trial_id, t.user_attrs.get("heartbeat"))
        if w.get("pid") == os.getpid():
            return False  # an earlier session of this very process
        try:
            return abs(psutil.Process(int(w["pid"])).create_time() - float(w["started"])) < 1.0
        except (psutil.Error, KeyError, TypeError, ValueError):
            return False

    def _fail(self, study: Any, trial_id: int, number: int, reason: str, final: bool, **attrs: Any) -> None:
        import optuna

        t = optuna.trial.Trial(study, trial_id)
        for key, value in {"fail_reason": reason, "final": final, **attrs}.items():
            t.set_user_attr(key, value)
        study.tell(number, state=_trial_states().FAIL)

    def _requeue(self, k: int, study: Any, frozen: Any) -> None:
        study.enqueue_trial(dict(frozen.params), user_attrs={"origin": "asked", "round": k,
                                                             "retry_of": frozen.number})

    def recover_stale(self, k: int, study: Any) -> int:
        """Fail and re-ask trials whose worker is gone; returns how many."""
        TS = _trial_states()
        n = 0
        with self.paths.locked():
            for t in study.get_trials(deepcopy=False, states=(TS.RUNNING,)):
                if self._alive(t):
                    continue
                w = t.user_attrs.get("worker") or {}
                now = _dt.datetime.now(_dt.UTC).isoformat(timespec="seconds")
                asked = t.user_attrs.get("origin") == "asked" and not t.user_attrs.get("surplus")
                if isinstance(w, dict) and w and w.get("host") != self.worker["host"]:
                    reason = (f"stale: worker pid {w.get('pid')} on {w.get('host')} sent no heartbeat for "
                              f"{self.options.stale_after_s:g} s (last {t.user_attrs.get('heartbeat')}); "
                              f"found at {now}")
                else:
                    reason = (f"interrupted: worker pid {w.get('pid')} on {w.get('host')} stopped while the trial "
                              f"was running; found at {now}")
                reason += " and re-asked" if asked else "; never claimed, not re-asked"
                try:
                    self._fail(study, t._trial_id, t.number, reason, final=not asked)
                except (RuntimeError, ValueError):  # finished meanwhile
                    continue
                self.watch.forget(t._trial_id)
                if asked:
                    self._requeue(k, study, t)
                n += 1
                word = "found stale" if reason.startswith("stale") else "was interrupted"
                self.say(f"  round {k}: trial {t.number} {word}; marked failed{' and re-asked' if asked else ''}")
        return n

    def run_trials(self, k: int, study: Any, scorer: Any) -> None:
        """Ask and evaluate until round ``k`` has ``trials_per_round`` finished trials."""
        target = self.cfg.trials_per_round
        while True:
            self.recover_stale(k, study)
            step = self.next_step(study, target)
            if step == "done":
                return
            if step == "ask":
                self.evaluate_trial(k, study, scorer, target)
            else:
                time.sleep(self.poll_s)

    def next_step(self, study: Any, target: int) -> str:
        """``'done'`` (the round has its trials), ``'ask'`` (one more may be asked) or ``'wait'`` (others run)."""
        TS = _trial_states()
        trials = study.get_trials(deepcopy=False)
        asked = [t for t in trials if t.user_attrs.get("origin") == "asked" and not t.user_attrs.get("surplus")]
        done = [t for t in asked if t.state == TS.COMPLETE or (t.state == TS.FAIL and t.user_attrs.get("final"))]
        if len(done) >= target:
            return "done"
        running = [t for t in asked if t.state == TS.RUNNING]
        waiting = [t for t in trials if t.state == TS.WAITING]
        return "ask" if waiting or len(done) + len(running) < target else "wait"

    def evaluate_trial(self, k: int, study: Any, scorer: Any, target: int) -> None:
        """Ask one trial, run its design at the screening level (open loop: full), score it, tell.

        While the trial runs, a :class:`~loop.campaign.heartbeat.Heartbeat` beats its ``heartbeat`` attribute;
        with an artifact store its run folder is uploaded before the tell (user attribute ``artifact``).
        """
        TS = _trial_states()
        trial = study.ask()
        trial.set_user_attr("worker", self.worker)
        attrs = trial.user_attrs
        if "origin" not in attrs:
            trial.set_user_attr("origin", "asked")
            trial.set_user_attr("round", k)
        if "retry_of" not in attrs:
            before = [t for t in study.get_trials(deepcopy=False)
                      if t.number < trial.number and t.user_attrs.get("origin") == "asked"
                      and not t.user_attrs.get("surplus")
                      and (t.state != TS.FAIL or t.user_attrs.get("final"))]
            if len(before) >= target:  # another worker asked the last one first
                self._fail(study, trial._trial_id, trial.number, "surplus: the round had its trials", final=True,
                           surplus=True)
                return
        from loop.campaign.heartbeat import Heartbeat

        with Heartbeat(self.storage, trial._trial_id, self.options.heartbeat_s, self.say):
            self._run_trial(k, study, scorer, trial)

    def _run_trial(self, k: int, study: Any, scorer: Any, trial: Any) -> None:
        """The TO, score and tell of an asked trial (see :meth:`evaluate_trial`)."""
        from optuna.exceptions import UpdateFinishedTrialError

        from loop.campaign.evaluate import design_id, run_design
        from loop.campaign.space import suggest_design

        cfg = self.cfg
        try:
            design = suggest_design(trial, cfg.space)
            twin = self._running_twin(study, trial)
            if twin is not None:
                self._fail(study, trial._trial_id, trial.number, f"surplus: the same genome as trial {twin}, which "
                           "another process is optimising; re-drawn", final=True, surplus=True)
                from loop.campaign.storage import make_sampler, sampler_seed

                study.sampler = make_sampler(cfg.sampler.kind, cfg.sampler.options,
                                             sampler_seed(cfg.seed, k, trial.number, self.session))
                self.say(f"  trial {trial.number}: drew the genome trial {twin} is running; drawing again")
                return
            fid = cfg.full if cfg.open_loop else cfg.screening
            did = design_id(fid, trial.params)
            run_dir = self.paths.run_dir(did)
            for key, value in {"genome": design.genome.to_json(), "fidelity": fid.name, "design_id": did,
                               "run_dir": self.paths.relative(run_dir), "layers": design.genome.n_layers}.items():
                trial.set_user_attr(key, value)
            origin = {"campaign": cfg.name, "round": k, "study": study.study_name, "trial": trial.number}
            outcome = run_design(fid, design, run_dir, origin)
            trial.set_user_attr("to", {"status": outcome.status, "reason": outcome.reason, "reused": outcome.reused,
                                       **outcome.metrics})
            if not outcome.ok:
                self._fail(study, trial._trial_id, trial.number, f"TO failed: {outcome.reason}", final=True)
                self.say(f"  trial {trial.number}: {did} TO failed ({outcome.reason})")
                self._errors = 0
                return
            scores = scorer.score([run_dir])[0]
            trial.set_user_attr("scores", scores.as_dict(self.objectives))
            if self.artifact_store is not None:  # the run folder, for the coordinator and the archive
                from loop.campaign.artifacts import upload_folder

                trial.set_user_attr("artifact", upload_folder(self.artifact_store, run_dir, trial))
            study.tell(trial, list(scores.values))
            self._errors = 0
            word = "reused" if outcome.reused else f"{outcome.status} in {outcome.seconds:.1f} s"
            vals = ", ".join(f"{v:.4g}" for v in scores.values)
            self.say(f"  trial {trial.number}: {did} ({design.genome.n_layers} layer(s)) {word}; "
                     f"{scorer.label} = {vals}")
        except UpdateFinishedTrialError:  # failed meanwhile by the coordinator (no heartbeat in time) and re-asked
            self._errors = 0
            self.say(f"  trial {trial.number}: was marked failed by another process meanwhile; its result is dropped")
        except KeyboardInterrupt:
            self._fail(study, trial._trial_id, trial.number, "interrupted (KeyboardInterrupt); re-asked", final=False)
            self._requeue(k, study, _frozen(study, trial.number))
            raise
        except Exception as exc:  # a design the optimiser or the scorer rejects is a failed trial, not a crash
            self._errors += 1
            message = f"{type(exc).__name__}: {exc}"
            self._fail(study, trial._trial_id, trial.number, message, final=True)
            self.say(f"  trial {trial.number}: failed ({message})")
            if self._errors >= MAX_CONSECUTIVE_ERRORS:
                raise LoopError(f"{cfg.name}: {self._errors} trials in a row raised an error, the last: {message}"
                                ) from exc

    @staticmethod
    def _running_twin(study: Any, trial: Any) -> int | None:
        """The number of another running trial with ``trial``'s parameters, if any.

        Two processes that open a round at the same moment seed their samplers alike and may draw the same
        genome; both would then optimise one run folder. Each process sets its parameters before it looks, so
        of two such trials at least the one that looks second sees the other (both may, and both re-draw).
        A twin that has finished is no hazard: its folder is reused.
        """
        TS = _trial_states()
        params = trial.params
        for t in study.get_trials(deepcopy=False, states=(TS.RUNNING,)):
            if t.number != trial.number and t.params == params and not t.user_attrs.get("surplus"):
                return t.number
        return None

    # --- promotion and batch -------------------------------------------------------------
    def _finished_asked(self, study: Any) -> list:
        TS = _trial_states()
        return [t for t in study.get_trials(deepcopy=False, states=(TS.COMPLETE,))
                if t.user_attrs.get("origin") == "asked"]

    def promote(self, k: int, study: Any, scorer: Any) -> dict:
        """Optimise the round's best trials at the full level (or reuse their folders on one level)."""
        import optuna

        from loop.campaign.evaluate import design_id, run_design
        from loop.campaign.selection import rank
        from loop.campaign.space import design_from_params
        from loop.campaign.storage import full_study_name, open_study

        cfg = self.cfg
        trials = self._finished_asked(study)
        top = [trials[i] for i in rank([t.values for t in trials])[:cfg.promote]]
        full_study = open_study(self.storage, full_study_name(cfg.name), len(self.objectives)) \
            if cfg.two_levels else None
        have = set() if full_study is None else {t.user_attrs.get("source")
                                                 for t in full_study.get_trials(deepcopy=False)}
        entries = []
        for t in top:
            source = f"r{k:02d}#{t.number}"
            entry = {"trial": t.number, "screening_values": list(t.values), "layers": t.user_attrs.get("layers")}
            if t.user_attrs.get("fidelity") == "full" or not cfg.two_levels:
                entry.update(design_id=t.user_attrs["design_id"], run_dir=t.user_attrs["run_dir"],
                             status=t.user_attrs["to"]["status"], values=list(t.values),
                             scores=t.user_attrs.get("scores"))
                entries.append(entry)
                continue
            did = design_id(cfg.full, t.params)
            run_dir = self.paths.run_dir(did)
            origin = {"campaign": cfg.name, "round": k, "study": full_study_name(cfg.name), "source": source}
            outcome = run_design(cfg.full, design_from_params(t.params), run_dir, origin)
            entry.update(design_id=did, run_dir=self.paths.relative(run_dir), status=outcome.status,
                         reason=outcome.reason)
            attrs = {"origin": "promoted", "round": k, "source": source, "fidelity": "full", "design_id": did,
                     "run_dir": self.paths.relative(run_dir), "genome": t.user_attrs.get("genome"),
                     "layers": t.user_attrs.get("layers"),
                     "to": {"status": outcome.status, "reason": outcome.reason, **outcome.metrics}}
            if outcome.ok:
                sc = scorer.score([run_dir])[0]
                entry.update(values=list(sc.values), scores=sc.as_dict(self.objectives))
                attrs["scores"] = entry["scores"]
                trial = optuna.trial.create_trial(params=t.params, distributions=t.distributions,
                                                  values=list(sc.values), user_attrs=attrs)
            else:
                trial = optuna.trial.create_trial(state=_trial_states().FAIL, params=t.params,
                                                  distributions=t.distributions,
                                                  user_attrs={**attrs, "fail_reason": f"TO failed: {outcome.reason}",
                                                              "final": True})
            if source not in have:
                full_study.add_trial(trial)
            word = "reused" if outcome.reused else f"{outcome.status} in {outcome.seconds:.1f} s"
            self.say(f"  promoted trial {t.number} -> {did} at the full level: {word}")
            entries.append(entry)
        return self.paths.update_round(k, promoted=entries, status="promoted")

    def _tested(self) -> set[str]:
        out: set[str] = set()
        for rec in self.paths.read_rounds():
            out.update(rec.get("batch") or [])
        return out

    def select(self, k: int, rec: dict) -> dict:
        """Choose the round's lab batch among its promoted designs."""
        from loop.campaign.selection import rank, select_batch

        tested = self._tested() - set(rec.get("batch") or [])
        cands = [e for e in rec["promoted"] if e["status"] != "failed" and e.get("values") is not None
                 and e["design_id"] not in tested]
        order = rank([e["values"] for e in cands])
        idx = select_batch([self.paths.root / e["run_dir"] for e in cands], order, self.cfg.designs_per_round,
                           self.cfg.diversity)
        batch = [cands[i]["design_id"] for i in idx]
        self.say(f"  round {k}: lab batch {batch}")
        return self.paths.update_round(k, batch=batch, status="selected")

    # --- lab, import, retrain ----------------------------------------------------------------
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
            self.say(f"  round {k}: {report['quarantined']} log row(s) quarantined -> {report['quarantine_file']}")
        measured = measured_values(self.paths.store, self.objectives, self.cfg.lab.durability_cycles,
                                   rec.get("batch") or [])
        first = self.objectives[0].name
        best = max((v.get(first, float("-inf")) for v in measured.values()), default=None)
        self.say(f"  round {k}: imported {report['added']} grasp(s); best measured {first} "
                 f"{'-' if best is None else f'{best:.4g} N'}")
        return self.paths.update_round(k, **{"import": report, "measured": measured, "status": "imported"})

    def retrain(self, k: int) -> dict:
        """Retrain the surrogate on every log so far (skipped in the open loop, or with under three designs)."""
        cfg = self.cfg
        info: dict[str, Any]
        if not cfg.surrogate.enabled:
            info = {"skipped": "open loop: no surrogate"}
        else:
            info = self._retrain(k)
        if "version" in info:
            self.say(f"  round {k}: surrogate {info['version']} ({'promoted' if info.get('promoted') else 'kept'});"
                     f" current {info.get('current')}")
        elif "error" in info:
            self.say(f"  round {k}: surrogate not retrained: {info['error']}")
        return self.paths.update_round(k, surrogate=info, status="done")

    def _retrain(self, k: int) -> dict:
        import hashlib

        from loop.lab.store import LogStore
        from surrogate.errors import SurrogateError
        from surrogate.registry import Registry
        from surrogate.workflow import retrain

        cfg = self.cfg
        store = LogStore(self.paths.store)
        parts = store.parts()
        designs = {r["design_id"] for r in store.read().select(["design_id"]).to_pylist()}
        if len(designs) < 3:  # design-grouped cross-validation trains on all designs but one fold's
            return {"skipped": f"{len(designs)} tested design(s); retraining needs three or more"}
        shas = {hashlib.sha256(p.read_bytes()).hexdigest() for p in parts}
        reg = Registry(self.paths.registry, create=True)
        versions = reg.versions()
        if versions:  # trained on exactly these logs already (a retrain that finished before a kill)
            card = reg.card(versions[-1])
            if {f["sha256"] for f in (card.get("data") or {}).get("log_files", [])} == shas:
                return {"version": versions[-1], "current": reg.current(), "reused": True,
                        "promoted": reg.current() == versions[-1]}
        sc = cfg.surrogate
        if sc.response:
            from loop.lab.response import ensure_responses

            ensure_responses([Path(self.paths.designs) / d for d in sorted(designs)], cfg.lab.virtual,
                             cfg.lab.vacuum_kPa)
        try:
            out = retrain([self.paths.store], self.paths.designs, self.paths.registry, kind=sc.kind,
                          params=sc.params, n_folds=min(sc.folds, len(designs)), seed=cfg.seed + k, split="design",
                          metric=sc.metric, min_gain=sc.min_gain, response=sc.response)
        except SurrogateError as exc:
            return {"error": str(exc)}
        return {"version": out["version"], "promoted": out["promoted"], "reason": out["reason"],
                "current": Registry(self.paths.registry).current(), "report": self.paths.relative(out["report"])}


def _frozen(study: Any, number: int) -> Any:
    return next(t for t in study.get_trials(deepcopy=False) if t.number == number)


def campaign_folder(path: str | Path) -> CampaignPaths:
    """The :class:`CampaignPaths` of an existing campaign folder."""
    paths = CampaignPaths(path)
    if not paths.exists():
        raise LoopError(f"{path}: not a campaign folder (no campaign.json); start it with gripforge campaign run")
    return paths
