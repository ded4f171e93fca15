"""The trials of a round: its study, asking, evaluating and telling, and recovering trials whose worker is gone.

A round's trials (step 3 of :mod:`loop.campaign.runner`) are asked and evaluated until ``trials_per_round``
are finished: ask, draw the genome, run TO at the screening level into the design's run folder, score, tell.
Trials found RUNNING whose worker is gone (its process died, or, on another machine, its heartbeat stopped)
are told FAIL with ``final = False`` and their parameters enqueued again (``retry_of``).
"""

from __future__ import annotations

import datetime as _dt
import os
import time
from typing import Any

from loop.campaign.context import CampaignContext, CampaignPart
from loop.errors import LoopError

#: Consecutive trial errors (exceptions, not failed TO) after which the campaign stops: a bug, not a design.
MAX_CONSECUTIVE_ERRORS = 3
#: A RUNNING trial without a worker attribute is stale only after this long (s).
UNCLAIMED_GRACE_S = 60.0


def trial_states() -> Any:
    """Optuna's ``TrialState`` (imported on first use)."""
    from optuna.trial import TrialState

    return TrialState


def frozen_trial(study: Any, number: int) -> Any:
    """Trial ``number`` of ``study``."""
    return next(t for t in study.get_trials(deepcopy=False) if t.number == number)


def finished_asked(study: Any) -> list:
    """The complete trials of ``study`` that were asked in it (not seeded from earlier rounds)."""
    TS = trial_states()
    return [t for t in study.get_trials(deepcopy=False, states=(TS.COMPLETE,))
            if t.user_attrs.get("origin") == "asked"]


class Trials(CampaignPart):
    """The trials of the campaign's rounds, for one process (a coordinator or a worker)."""

    def __init__(self, campaign: CampaignContext) -> None:
        super().__init__(campaign)
        self._errors = 0

    def round_study(self, k: int) -> Any:
        """The study of round ``k`` with a sampler seeded by (seed, round, trials so far[, pid])."""
        from loop.campaign.storage import make_sampler, open_study, round_study_name, sampler_seed

        cfg = self.campaign.cfg
        study = open_study(self.campaign.storage, round_study_name(cfg.name, k), len(self.campaign.objectives))
        trials = study.get_trials(deepcopy=False)
        others = any(t.state == trial_states().RUNNING and self.alive(study, t) for t in trials)
        key = (k, len(trials), os.getpid() if others else 0)
        study.sampler = make_sampler(cfg.sampler.kind, cfg.sampler.options, sampler_seed(cfg.seed, *key))
        return study

    def seed_study(self, k: int, study: Any, scorer: Any) -> None:
        """Add the earlier rounds' finished trials to round ``k``'s study, re-scored (once)."""
        import optuna

        from loop.campaign.storage import round_study_name

        TS = trial_states()
        with self.campaign.paths.locked():
            if self.campaign.paths.round(k).get("seeded") is not None:
                return
            have = {t.user_attrs.get("source") for t in study.get_trials(deepcopy=False)
                    if t.user_attrs.get("origin") == "seeded"}
            past = []
            for j in range(1, k):
                old = optuna.load_study(study_name=round_study_name(self.campaign.cfg.name, j),
                                        storage=self.campaign.storage)
                past += [(j, t) for t in old.get_trials(deepcopy=False, states=(TS.COMPLETE,))
                         if t.user_attrs.get("origin") == "asked"]
            past = [(j, t) for j, t in past if f"r{j:02d}#{t.number}" not in have]
            self.campaign.fetch_folders([t for _, t in past])
            scores = scorer.score([self.campaign.paths.root / t.user_attrs["run_dir"] for _, t in past])
            keep = ("genome", "fidelity", "design_id", "run_dir", "to", "round")
            for (j, t), sc in zip(past, scores, strict=True):
                attrs = {a: t.user_attrs[a] for a in keep if a in t.user_attrs}
                study.add_trial(optuna.trial.create_trial(
                    params=t.params, distributions=t.distributions, values=list(sc.values),
                    user_attrs={**attrs, "origin": "seeded", "source": f"r{j:02d}#{t.number}",
                                "scores": sc.as_dict(self.campaign.objectives)}))
            self.campaign.paths.update_round(k, seeded=len(past) + len(have - {None}))
            if past:
                self.campaign.say(f"  round {k}: seeded its study with {len(past)} earlier trial(s), re-scored by "
                         f"{scorer.label}")

    def trial_id(self, study: Any, number: int) -> int:
        """The storage's id of trial ``number`` of ``study`` (:func:`loop.campaign.storage.trial_id`)."""
        from loop.campaign.storage import trial_id

        return trial_id(self.campaign.storage, study, number)

    def alive(self, study: Any, t: Any) -> bool:
        """Whether the worker of a RUNNING trial ``t`` of ``study`` may still be at it."""
        import psutil

        w = t.user_attrs.get("worker")
        if not isinstance(w, dict):
            start = t.datetime_start or _dt.datetime.now()
            return (_dt.datetime.now() - start).total_seconds() < UNCLAIMED_GRACE_S
        if w.get("session") == self.campaign.session:
            return True
        if w.get("host") != self.campaign.worker["host"]:  # another machine's worker: its heartbeat
            return not self.campaign.watch.stale(self.trial_id(study, t.number), t.user_attrs.get("heartbeat"))
        if w.get("pid") == os.getpid():
            return False  # an earlier session of this very process
        try:
            return abs(psutil.Process(int(w["pid"])).create_time() - float(w["started"])) < 1.0
        except (psutil.Error, KeyError, TypeError, ValueError):
            return False

    def fail(self, study: Any, number: int, reason: str, final: bool, **attrs: Any) -> None:
        """Tell trial ``number`` FAIL with user attributes ``fail_reason``, ``final`` and ``attrs``.

        The attributes go through the storage's public ``set_trial_user_attr`` (by the trial's id), so the trial
        may belong to another process.

        Raises
        ------
        RuntimeError or ValueError
            When the trial was finished meanwhile (Optuna's ``UpdateFinishedTrialError``, or the tell's refusal).
        """
        storage, tid = self.campaign.storage, self.trial_id(study, number)
        for key, value in {"fail_reason": reason, "final": final, **attrs}.items():
            storage.set_trial_user_attr(tid, key, value)
        study.tell(number, state=trial_states().FAIL)

    def requeue(self, k: int, study: Any, frozen: Any) -> None:
        study.enqueue_trial(dict(frozen.params), user_attrs={"origin": "asked", "round": k,
                                                             "retry_of": frozen.number})

    def recover_stale(self, k: int, study: Any) -> int:
        """Fail and re-ask trials whose worker is gone; returns how many."""
        TS = trial_states()
        n = 0
        with self.campaign.paths.locked():
            for t in study.get_trials(deepcopy=False, states=(TS.RUNNING,)):
                if self.alive(study, t):
                    continue
                w = t.user_attrs.get("worker") or {}
                now = _dt.datetime.now(_dt.UTC).isoformat(timespec="seconds")
                asked = t.user_attrs.get("origin") == "asked" and not t.user_attrs.get("surplus")
                if isinstance(w, dict) and w and w.get("host") != self.campaign.worker["host"]:
                    reason = (f"stale: worker pid {w.get('pid')} on {w.get('host')} sent no heartbeat for "
                              f"{self.campaign.options.stale_after_s:g} s (last {t.user_attrs.get('heartbeat')}); "
                              f"found at {now}")
                else:
                    reason = (f"interrupted: worker pid {w.get('pid')} on {w.get('host')} stopped while the trial "
                              f"was running; found at {now}")
                reason += " and re-asked" if asked else "; never claimed, not re-asked"
                try:
                    self.fail(study, t.number, reason, final=not asked)
                except (RuntimeError, ValueError):  # finished meanwhile
                    continue
                self.campaign.watch.forget(self.trial_id(study, t.number))
                if asked:
                    self.requeue(k, study, t)
                n += 1
                word = "found stale" if reason.startswith("stale") else "was interrupted"
                again = " and re-asked" if asked else ""
                self.campaign.say(f"  round {k}: trial {t.number} {word}; marked failed{again}")
        return n

    def run_trials(self, k: int, study: Any, scorer: Any) -> None:
        """Ask and evaluate until round ``k`` has ``trials_per_round`` finished trials."""
        target = self.campaign.cfg.trials_per_round
        while True:
            self.recover_stale(k, study)
            step = self.next_step(study, target)
            if step == "done":
                return
            if step == "ask":
                self.evaluate_trial(k, study, scorer, target)
            else:
                time.sleep(self.campaign.poll_s)

    def next_step(self, study: Any, target: int) -> str:
        """``'done'`` (the round has its trials), ``'ask'`` (one more may be asked) or ``'wait'`` (others run)."""
        TS = trial_states()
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
        TS = trial_states()
        trial = study.ask()
        trial.set_user_attr("worker", self.campaign.worker)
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
                self.fail(study, trial.number, "surplus: the round had its trials", final=True, surplus=True)
                return
        from loop.campaign.heartbeat import Heartbeat

        tid = self.trial_id(study, trial.number)
        with Heartbeat(self.campaign.storage, tid, self.campaign.options.heartbeat_s, self.campaign.say):
            self._run_trial(k, study, scorer, trial)

    def _run_trial(self, k: int, study: Any, scorer: Any, trial: Any) -> None:
        """The TO, score and tell of an asked trial (see :meth:`evaluate_trial`)."""
        from optuna.exceptions import UpdateFinishedTrialError

        from loop.campaign.evaluate import design_id, run_design
        from loop.campaign.space import suggest_design

        cfg = self.campaign.cfg
        try:
            design = suggest_design(trial, cfg.space)
            twin = self.running_twin(study, trial)
            if twin is not None:
                self.fail(study, trial.number, f"surplus: the same genome as trial {twin}, which "
                           "another process is optimising; re-drawn", final=True, surplus=True)
                from loop.campaign.storage import make_sampler, sampler_seed

                study.sampler = make_sampler(cfg.sampler.kind, cfg.sampler.options,
                                             sampler_seed(cfg.seed, k, trial.number, self.campaign.session))
                self.campaign.say(f"  trial {trial.number}: drew the genome trial {twin} is running; drawing again")
                return
            fid = cfg.full if cfg.open_loop else cfg.screening
            did = design_id(fid, trial.params)
            run_dir = self.campaign.paths.run_dir(did)
            for key, value in {"genome": design.genome.to_json(), "fidelity": fid.name, "design_id": did,
                               "run_dir": self.campaign.paths.relative(run_dir),
                               "layers": design.genome.n_layers}.items():
                trial.set_user_attr(key, value)
            origin = {"campaign": cfg.name, "round": k, "study": study.study_name, "trial": trial.number}
            outcome = run_design(fid, design, run_dir, origin)
            trial.set_user_attr("to", {"status": outcome.status, "reason": outcome.reason, "reused": outcome.reused,
                                       **outcome.metrics})
            if not outcome.ok:
                self.fail(study, trial.number, f"TO failed: {outcome.reason}", final=True)
                self.campaign.say(f"  trial {trial.number}: {did} TO failed ({outcome.reason})")
                self._errors = 0
                return
            scores = scorer.score([run_dir])[0]
            trial.set_user_attr("scores", scores.as_dict(self.campaign.objectives))
            if self.campaign.artifact_store is not None:  # the run folder, for the coordinator and the archive
                from loop.campaign.artifacts import upload_folder

                trial.set_user_attr("artifact", upload_folder(self.campaign.artifact_store, run_dir, trial))
            study.tell(trial, list(scores.values))
            self._errors = 0
            word = "reused" if outcome.reused else f"{outcome.status} in {outcome.seconds:.1f} s"
            vals = ", ".join(f"{v:.4g}" for v in scores.values)
            self.campaign.say(f"  trial {trial.number}: {did} ({design.genome.n_layers} layer(s)) {word}; "
                     f"{scorer.label} = {vals}")
        except UpdateFinishedTrialError:  # failed meanwhile by the coordinator (no heartbeat in time) and re-asked
            self._errors = 0
            self.campaign.say(f"  trial {trial.number}: was marked failed by another process meanwhile; its result is "
                              "dropped")
        except KeyboardInterrupt:
            self.fail(study, trial.number, "interrupted (KeyboardInterrupt); re-asked", final=False)
            self.requeue(k, study, frozen_trial(study, trial.number))
            raise
        except Exception as exc:  # a design the optimiser or the scorer rejects is a failed trial, not a crash
            self._errors += 1
            message = f"{type(exc).__name__}: {exc}"
            self.fail(study, trial.number, message, final=True)
            self.campaign.say(f"  trial {trial.number}: failed ({message})")
            if self._errors >= MAX_CONSECUTIVE_ERRORS:
                raise LoopError(f"{cfg.name}: {self._errors} trials in a row raised an error, the last: {message}"
                                ) from exc

    @staticmethod
    def running_twin(study: Any, trial: Any) -> int | None:
        """The number of another running trial with ``trial``'s parameters, if any.

        Two processes that open a round at the same moment seed their samplers alike and may draw the same
        genome; both would then optimise one run folder. Each process sets its parameters before it looks, so
        of two such trials at least the one that looks second sees the other (both may, and both re-draw).
        A twin that has finished is no hazard: its folder is reused.
        """
        TS = trial_states()
        params = trial.params
        for t in study.get_trials(deepcopy=False, states=(TS.RUNNING,)):
            if t.number != trial.number and t.params == params and not t.user_attrs.get("surplus"):
                return t.number
        return None
