"""Heartbeats of running trials and the coordinator's staleness rule (ask-and-tell has no Optuna heartbeat).

A worker, while it evaluates a trial, sets the trial's user attribute
``heartbeat`` to ``{"n": count, "at": ISO time}`` once when it claims the
trial and then every ``interval_s`` seconds (:class:`Heartbeat`, a daemon
thread). The coordinator calls a RUNNING trial of another machine *stale*
when its ``heartbeat`` value has not changed for ``stale_after_s`` seconds
**of the coordinator's own clock** (:class:`StaleWatch`): no clocks are
compared across machines, so skew does not matter. A coordinator that starts
anew (or resumes) has seen no beat yet and so waits one full timeout before
it fails anything. A stale trial is told FAIL with ``fail_reason`` and,
when it was an asked trial of the round, its parameters are enqueued again
(:meth:`loop.campaign.trials.Trials.recover_stale`).

The interval is a fifth of the timeout (at least 0.5 s, at most 60 s), so a
worker misses four beats before its trial is failed; a worker whose beat
stops because its trial was failed meanwhile drops its result
(``UpdateFinishedTrialError``) instead of telling it.
"""

from __future__ import annotations

import datetime as _dt
import threading
import time
from collections.abc import Callable
from typing import Any

__all__ = ["Heartbeat", "StaleWatch", "heartbeat_interval"]


def heartbeat_interval(stale_after_s: float) -> float:
    """The beat interval that goes with a staleness timeout: a fifth of it, within [0.5, 60] s."""
    return float(min(max(stale_after_s / 5.0, 0.5), 60.0))


class Heartbeat:
    """Beat a trial's ``heartbeat`` user attribute while the ``with`` block runs.

    Parameters
    ----------
    storage : optuna.storages.BaseStorage
        Written through its ``inner`` storage when it has one (a beat is not retried: the next one comes soon).
    trial_id : int
    interval_s : float
    say : callable, optional
        Receives a line when a beat fails for the first time in a row, and when the trial was finished elsewhere.
    """

    def __init__(self, storage: Any, trial_id: int, interval_s: float,
                 say: Callable[[str], None] | None = None) -> None:
        self.storage = getattr(storage, "inner", storage)
        self.trial_id = trial_id
        self.interval_s = float(interval_s)
        self.say = say or (lambda _line: None)
        self.count = 0
        self.finished_elsewhere = False
        self._stop = threading.Event()
        self._thread: threading.Thread | None = None
        self._failing = False

    def beat(self) -> bool:
        """One beat; False once the trial is finished (by another process) or the beat failed."""
        from optuna.exceptions import UpdateFinishedTrialError

        self.count += 1
        value = {"n": self.count, "at": _dt.datetime.now(_dt.UTC).isoformat(timespec="milliseconds")}
        try:
            self.storage.set_trial_user_attr(self.trial_id, "heartbeat", value)
        except UpdateFinishedTrialError:
            if not self.finished_elsewhere:
                self.say(f"  heartbeat: trial id {self.trial_id} was finished by another process (found stale?)")
            self.finished_elsewhere = True
            return False
        except Exception as exc:  # the database is away: the coordinator tolerates missed beats up to its timeout
            if not self._failing:
                self.say(f"  heartbeat: missed ({type(exc).__name__}); trying again in {self.interval_s:.1f} s")
            self._failing = True
            return False
        self._failing = False
        return True

    def _run(self) -> None:
        while not self._stop.wait(self.interval_s):
            self.beat()
            if self.finished_elsewhere:
                return

    def __enter__(self) -> Heartbeat:
        self.beat()
        self._thread = threading.Thread(target=self._run, name=f"heartbeat-{self.trial_id}", daemon=True)
        self._thread.start()
        return self

    def __exit__(self, *exc: Any) -> None:
        self._stop.set()
        if self._thread is not None:
            self._thread.join(timeout=max(5.0, 2 * self.interval_s))


class StaleWatch:
    """The staleness rule: a trial is stale when its heartbeat value has not changed for ``stale_after_s``.

    Parameters
    ----------
    stale_after_s : float
    clock : callable
        Seconds, monotonic (the coordinator's clock).
    """

    def __init__(self, stale_after_s: float, clock: Callable[[], float] = time.monotonic) -> None:
        self.stale_after_s = float(stale_after_s)
        self.clock = clock
        self._seen: dict[int, tuple[str, float]] = {}

    def silent_for(self, trial_id: int, beat: Any) -> float:
        """Seconds since ``beat`` (the trial's current ``heartbeat`` value, None before the first) last changed."""
        now = self.clock()
        key = repr(beat)
        seen = self._seen.get(trial_id)
        if seen is None or seen[0] != key:
            self._seen[trial_id] = (key, now)
            return 0.0
        return now - seen[1]

    def stale(self, trial_id: int, beat: Any) -> bool:
        return self.silent_for(trial_id, beat) >= self.stale_after_s

    def forget(self, trial_id: int) -> None:
        self._seen.pop(trial_id, None)
