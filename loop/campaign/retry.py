"""Storage calls that survive a database restart: retries with exponential backoff.

:class:`RetryingStorage` wraps an Optuna storage; every call that fails with
a *transient* error (the connection was refused, dropped or reset: SQLAlchemy
``OperationalError``, ``InterfaceError``, ``DisconnectionError``, a pool
timeout, a DB-API error that invalidated its connection, also when Optuna
re-raised it as ``StorageInternalError``) is repeated after
:math:`d_i = \\min(d_0 f^i, d_{max})` seconds, until it succeeds or the
outage has lasted ``give_up_s`` (then the last error is raised). Any other
error is raised at once.

Calls are retried as a whole, so the idempotence of each matters:

* reads and ``set_*_attr``/``set_trial_param``: idempotent;
* ``set_trial_state_values`` (tell, or popping a WAITING trial): when a retry
  finds the trial already in the requested state with the requested values,
  the first attempt had committed before its connection dropped, and the
  retry returns success;
* ``create_new_study``: a retry that meets ``DuplicatedStudyError`` is
  Optuna's ``load_if_exists`` case;
* ``create_new_trial`` (ask, enqueue): a commit whose reply was lost leaves
  one extra trial; an asked one is never claimed by a worker and the
  coordinator fails it after the staleness timeout
  (:mod:`loop.campaign.heartbeat`) without re-asking it.

The wrapper also counts the calls and the seconds spent in them per method
(:attr:`RetryingStorage.stats`): the storage overhead of a worker.
"""

from __future__ import annotations

import time
from collections.abc import Callable, Iterator
from dataclasses import dataclass
from typing import Any

from optuna.storages import BaseStorage

from loop.campaign.secrets import redact

__all__ = ["PERMANENT", "RetryPolicy", "RetryingStorage", "call_with_retry", "is_permanent", "is_transient"]


@dataclass(frozen=True)
class RetryPolicy:
    """Exponential backoff: waits ``first_s, first_s * factor, ...`` capped at ``max_s``, for ``give_up_s`` in all."""

    first_s: float = 0.5
    factor: float = 2.0
    max_s: float = 30.0
    give_up_s: float = 600.0

    def delays(self) -> Iterator[float]:
        d = self.first_s
        while True:
            yield min(d, self.max_s)
            d *= self.factor


def _chain(exc: BaseException) -> Iterator[BaseException]:
    seen: set[int] = set()
    e: BaseException | None = exc
    while e is not None and id(e) not in seen:
        seen.add(id(e))
        yield e
        e = e.__cause__ or e.__context__


#: Connection errors that no retry mends (a wrong password, a missing role or database, a refused client).
PERMANENT = ("password authentication failed", "no password supplied", "does not exist", "no pg_hba.conf entry",
             "access denied for user", "unknown database", "authentication failed")


def is_permanent(exc: BaseException) -> bool:
    """Whether ``exc`` is a connection error a retry cannot mend (:data:`PERMANENT`)."""
    return any(p in str(e).lower() for e in _chain(exc) for p in PERMANENT)


def _cause(exc: BaseException) -> BaseException:
    """The database error behind ``exc`` (Optuna re-raises it as a ``StorageInternalError``)."""
    from sqlalchemy.exc import DBAPIError

    return next((e for e in _chain(exc) if isinstance(e, DBAPIError)), exc)


def is_transient(exc: BaseException) -> bool:
    """Whether ``exc`` (or an error it was raised from) is a lost or refused database connection."""
    from sqlalchemy import exc as sa

    if is_permanent(exc):
        return False

    transient: tuple[type, ...] = (sa.OperationalError, sa.InterfaceError, sa.DisconnectionError, sa.TimeoutError)
    try:
        import psycopg2

        transient += (psycopg2.OperationalError, psycopg2.InterfaceError)
    except ImportError:
        pass
    for e in _chain(exc):
        if isinstance(e, transient) or (isinstance(e, sa.DBAPIError) and e.connection_invalidated):
            return True
    return False


def call_with_retry(fn: Callable[..., Any], *args: Any, policy: RetryPolicy, what: str = "storage call",
                    say: Callable[[str], None] | None = None, transient: Callable[[BaseException], bool] = is_transient,
                    recovered: Callable[[BaseException], tuple[bool, Any]] | None = None, **kwargs: Any) -> Any:
    """``fn(*args, **kwargs)``, repeated after transient errors (:class:`RetryPolicy`).

    Parameters
    ----------
    recovered : callable, optional
        Called with a non-transient error raised by a *retry* (not the first
        attempt); returns ``(True, result)`` when that error shows the first
        attempt had succeeded.
    """
    say = say or (lambda _line: None)
    delays = policy.delays()
    start = time.monotonic()
    failed = False
    while True:
        try:
            out = fn(*args, **kwargs)
        except Exception as exc:
            if failed and recovered is not None and not transient(exc):
                ok, value = recovered(exc)
                if ok:
                    say(f"storage: {what} had gone through before the connection dropped")
                    return value
            if not transient(exc):
                raise
            waited = time.monotonic() - start
            if waited >= policy.give_up_s:
                say(f"storage: {what} still failing after {waited:.0f} s; giving up")
                raise
            delay = min(next(delays), max(policy.give_up_s - waited, 0.0))
            cause = _cause(exc)
            first = str(cause).strip().splitlines()[0] if str(cause).strip() else ""
            say(f"storage: {what} failed ({type(cause).__name__}: {redact(first)[:160]}); retrying in {delay:.1f} s")
            failed = True
            time.sleep(delay)
            continue
        if failed:
            say(f"storage: {what} succeeded after {time.monotonic() - start:.1f} s of retries")
        return out


# The storage interface: every public method of optuna.storages.BaseStorage (delegated, retried, timed).
_METHODS = sorted(n for n in dir(BaseStorage) if not n.startswith("_") and callable(getattr(BaseStorage, n)))


class RetryingStorage(BaseStorage):
    """An Optuna storage whose calls are retried on transient errors (module docstring).

    Parameters
    ----------
    inner : optuna.storages.BaseStorage
        The storage (an ``RDBStorage``, usually behind Optuna's trial cache).
    policy : RetryPolicy
    say : callable, optional
        Receives one line per retry.

    Attributes
    ----------
    stats : dict of str to [int, float]
        Calls and seconds per method, retries included.
    """

    def __init__(self, inner: BaseStorage, policy: RetryPolicy | None = None,
                 say: Callable[[str], None] | None = None) -> None:
        self.inner = inner
        self.policy = policy or RetryPolicy()
        self.say = say
        self.stats: dict[str, list] = {}

    def __getattr__(self, name: str) -> Any:  # anything beyond the interface (engine, url, ...): not retried
        if name == "inner":
            raise AttributeError(name)
        return getattr(self.inner, name)

    def _call(self, name: str, *args: Any, **kwargs: Any) -> Any:
        recovered = self._tell_recovered(*args, **kwargs) if name == "set_trial_state_values" else None
        t0 = time.perf_counter()
        try:
            return call_with_retry(getattr(self.inner, name), *args, policy=self.policy, what=name, say=self.say,
                                   recovered=recovered, **kwargs)
        finally:
            entry = self.stats.setdefault(name, [0, 0.0])
            entry[0] += 1
            entry[1] += time.perf_counter() - t0

    def _tell_recovered(self, trial_id: int, state: Any, values: Any = None) -> Callable:
        def check(exc: BaseException) -> tuple[bool, Any]:
            from optuna.exceptions import UpdateFinishedTrialError

            if not isinstance(exc, UpdateFinishedTrialError):
                return False, None
            t = self.inner.get_trial(trial_id)
            same = t.state == state and (values is None or list(t.values or []) == [float(v) for v in values])
            return same, True

        return check

    def storage_seconds(self) -> float:
        """Seconds spent in storage calls so far."""
        return float(sum(s for _, s in self.stats.values()))

    def storage_calls(self) -> int:
        return int(sum(n for n, _ in self.stats.values()))


def _delegate(name: str) -> Callable:
    def method(self: RetryingStorage, *args: Any, **kwargs: Any) -> Any:
        return self._call(name, *args, **kwargs)

    method.__name__ = name
    method.__doc__ = f"``{name}`` of the wrapped storage, retried on transient errors."
    return method


for _name in _METHODS:
    setattr(RetryingStorage, _name, _delegate(_name))
RetryingStorage.__abstractmethods__ = frozenset()
