"""Optuna storages, studies and samplers of a campaign (Optuna is imported only here and lazily).

Storage specs (``CampaignConfig.storage_spec``):

* ``journal:PATH``: Optuna's journal file storage (``JournalStorage`` on a
  ``JournalFileBackend``, ``JournalFileStorage`` on Optuna 3): no server, an
  append-only log guarded by a file lock, safe for several worker processes
  on one machine. The default, in the campaign folder.
* an RDB URL (``sqlite:///campaign.db``, ``postgresql://user@host/db``, ...):
  ``optuna.storages.RDBStorage`` behind Optuna's trial cache, wrapped in
  :class:`loop.campaign.retry.RetryingStorage` (a database restart is
  retried with backoff), with the password from the environment or a file
  (:mod:`loop.campaign.secrets`) passed to the driver apart from the URL and
  pre-ping on pooled connections. Opening is retried too (the server may be
  starting; several processes may create Optuna's tables at once), each
  connection attempt bounded by ``connect_timeout`` (:data:`CONNECT_TIMEOUT_S`
  unless the URL names one). A URL that carries a password is refused
  (:func:`loop.campaign.secrets.check_url`).

A journal file with a line that is not a journal record (a torn or garbage
line) is a :class:`~loop.errors.LoopError` naming the file and the line, not
a ``JSONDecodeError`` from deep inside Optuna.

Read-only commands (``campaign status``, ``report``) give up after a few
seconds: :func:`storage_defaults` sets the retry policy, the secret file and the
progress printer that :func:`open_storage` uses when its caller passes none.

Studies: one per round, ``<name>/r<kk>`` (its objective is the scorer of that
round, so values told in one study are comparable), and ``<name>/full`` for
the promoted full-fidelity runs. All directions maximise.
"""

from __future__ import annotations

import contextlib
import contextvars
import hashlib
import json
import math
import time
import warnings
import weakref
from collections.abc import Callable, Iterator
from pathlib import Path
from typing import Any

from loop.errors import LoopError

__all__ = ["CONNECT_TIMEOUT_S", "full_study_name", "make_sampler", "open_storage", "open_study", "round_study_name",
           "sampler_seed", "storage_defaults", "trial_id"]

#: The longest one connection attempt to a database server may take (s), unless the URL sets ``connect_timeout``.
CONNECT_TIMEOUT_S = 10
#: What :func:`open_storage` uses for the arguments its caller leaves out (:func:`storage_defaults`).
_DEFAULTS: contextvars.ContextVar[dict[str, Any] | None] = contextvars.ContextVar("gripforge_storage_defaults",
                                                                                   default=None)


@contextlib.contextmanager
def storage_defaults(secret_file: str | None = None, retry: Any = None,
                     say: Callable[[str], None] | None = None) -> Iterator[None]:
    """Within the block, :func:`open_storage` calls that leave ``secret_file``, ``retry`` or ``say`` out use these.

    The read-only commands wrap :func:`loop.campaign.report.campaign_status` in it, so that a database that is
    down costs ``--retry-for`` seconds (with a line per retry), not the 600 s of a worker's policy.
    """
    token = _DEFAULTS.set({"secret_file": secret_file, "retry": retry, "say": say})
    try:
        yield
    finally:
        _DEFAULTS.reset(token)


def _optuna() -> Any:
    import optuna

    optuna.logging.set_verbosity(optuna.logging.WARNING)
    return optuna


def open_storage(spec: str, secret_file: str | None = None, retry: Any = None,
                 say: Callable[[str], None] | None = None, what: str = "storage") -> Any:
    """The Optuna storage of a spec (``journal:PATH`` or an RDB URL).

    Parameters
    ----------
    spec : str
    secret_file : str, optional
        A file with the database password (``--storage-secret``; :mod:`loop.campaign.secrets`).
    retry : loop.campaign.retry.RetryPolicy, optional
        Backoff of the RDB storage's calls (default :class:`~loop.campaign.retry.RetryPolicy`).
    say : callable, optional
        Receives a line per retry (URLs redacted).
    what : str
        Where the spec came from (``storage``, ``--storage``), named when it is refused.

    Raises
    ------
    LoopError
        For a URL with a password, an unreadable journal file, or a database that could not be opened within
        the retry policy's time.
    """
    defaults = _DEFAULTS.get() or {}
    secret_file = secret_file if secret_file is not None else defaults.get("secret_file")
    retry = retry if retry is not None else defaults.get("retry")
    say = say if say is not None else defaults.get("say")
    if spec.startswith("journal:"):
        return _open_journal(Path(spec[len("journal:"):]))
    return _open_rdb(spec, secret_file, retry, say, what)


def _journal_fault(path: Path) -> str:
    """Which line of the journal ``path`` is not a record, and what it holds (for the message)."""
    try:
        with open(path, "rb") as fh:
            lines = fh.readlines()
    except OSError as exc:
        return f"unreadable ({exc.strerror})"
    for n, line in enumerate(lines, start=1):
        last = n == len(lines)
        if not line.endswith(b"\n"):
            if not last:
                continue
            return f"line {n} is cut short (no newline)"
        try:
            json.loads(line)
        except (json.JSONDecodeError, UnicodeDecodeError):
            shown = line[:40].decode("utf-8", "replace").rstrip()
            return f"line {n} is not a journal record ({shown!r})"
    return "a line is not a journal record"


def _journal_backend() -> type:
    """Optuna's journal file backend, with a garbage line reported as a :class:`LoopError`."""
    try:
        from optuna.storages.journal import JournalFileBackend as Backend
    except ImportError:  # Optuna 3
        from optuna.storages import JournalFileStorage as Backend

    class CheckedBackend(Backend):  # type: ignore[misc, valid-type]
        def __init__(self, file_path: str, *args: Any, **kwargs: Any) -> None:
            super().__init__(file_path, *args, **kwargs)
            self.journal_path = Path(file_path)  # for the message (Optuna keeps its own copy private)

        def read_logs(self, log_number_from: int) -> Iterator[dict[str, Any]]:
            try:
                yield from super().read_logs(log_number_from)
            except ValueError as exc:  # json.JSONDecodeError, or Optuna's 'Invalid log format.'
                path = self.journal_path
                raise LoopError(f"storage journal {path}: {_journal_fault(path)}; the file is damaged "
                                f"({type(exc).__name__}): keep a copy (cp {path} {path}.bak), then delete that "
                                "line, or restore the file from a backup") from None

    return CheckedBackend


def _open_journal(path: Path) -> Any:
    optuna = _optuna()
    try:
        path.parent.mkdir(parents=True, exist_ok=True)
        backend = _journal_backend()(str(path))
    except OSError as exc:
        raise LoopError(f"storage journal {path}: cannot open it ({exc.strerror or exc}); check the folder exists "
                        "and is writable") from None
    try:
        storage = optuna.storages.JournalStorage(backend)
        _check_last_line(path)
    except OSError as exc:
        raise LoopError(f"storage journal {path}: cannot read it ({exc.strerror or exc})") from None
    return storage


def _check_last_line(path: Path) -> None:
    """Refuse a journal whose last complete line is not a record.

    Optuna skips such a line while it is the last one, and fails on it as soon as a record follows: a
    campaign that appended to it would stop in the middle of a trial. A line without its newline is a
    record being written by another process, and is left alone.
    """
    size = path.stat().st_size
    with open(path, "rb") as fh:
        fh.seek(max(0, size - (1 << 16)))
        tail = fh.read()
    lines = tail.split(b"\n")[:-1]  # complete lines (the last may be cut at the front of the window)
    if not lines or (len(lines) == 1 and size > len(tail)):
        return
    try:
        json.loads(lines[-1])
    except (json.JSONDecodeError, UnicodeDecodeError):
        raise LoopError(f"storage journal {path}: {_journal_fault(path)}; the file is damaged: keep a copy "
                        f"(cp {path} {path}.bak), then delete that line, or restore the file from a backup"
                        ) from None


def with_driver(url: str) -> str:
    """``postgresql://`` with the driver that is installed: SQLAlchemy 2.1 defaults to psycopg 3, the project
    depends on psycopg2 (``postgresql+psycopg2://``); a URL naming its driver is left as it is."""
    import importlib.util

    scheme, sep, rest = url.partition("://")
    if scheme not in ("postgresql", "postgres") or not sep:
        return url
    if importlib.util.find_spec("psycopg") is None and importlib.util.find_spec("psycopg2") is not None:
        return f"postgresql+psycopg2://{rest}"
    return url


def _connect_timeout(url: str, policy: Any, kwargs: dict) -> dict:
    """``kwargs`` with ``connect_timeout`` for a PostgreSQL or MySQL driver (one attempt never outlasts the
    policy's time, nor :data:`CONNECT_TIMEOUT_S`); a URL that sets it keeps its own."""
    from loop.campaign.secrets import url_dialect

    if url_dialect(url) not in ("postgresql", "postgres", "mysql", "mariadb") or "connect_timeout=" in url:
        return kwargs
    seconds = int(max(2, min(CONNECT_TIMEOUT_S, math.ceil(policy.give_up_s))))  # libpq: at least 2 s
    return {**kwargs, "connect_args": {**kwargs.get("connect_args", {}), "connect_timeout": seconds}}


def _open_rdb(spec: str, secret_file: str | None, retry: Any, say: Callable[[str], None] | None,
              what: str = "storage") -> Any:
    from sqlalchemy.exc import SQLAlchemyError

    from loop.campaign.retry import RetryingStorage, RetryPolicy, call_with_retry, is_permanent, is_transient
    from loop.campaign.secrets import redact, resolve_credentials

    optuna = _optuna()
    creds = resolve_credentials(with_driver(spec), secret_file, what)
    policy = retry or RetryPolicy()
    races = [0]

    def opening(exc: BaseException) -> bool:  # down or starting; or other processes creating the tables meanwhile
        if is_transient(exc):
            return True
        races[0] += 1
        return isinstance(exc, SQLAlchemyError) and not is_permanent(exc) and races[0] <= 5

    label = redact(spec, creds.password)  # the URL as the user wrote it (not with the driver put in)
    t0 = time.monotonic()
    try:
        rdb = call_with_retry(optuna.storages.RDBStorage, creds.url,
                              engine_kwargs=_connect_timeout(creds.url, policy, creds.engine_kwargs()),
                              policy=policy, what=f"opening the storage {label}", say=say, transient=opening)
    except Exception as exc:  # bad URL, missing driver, unreachable server: one line for the user
        text = redact(str(exc).strip().splitlines()[0] if str(exc).strip() else "", creds.password)
        if is_transient(exc):
            raise LoopError(f"storage {label!r}: not reachable after {time.monotonic() - t0:.0f} s of retries "
                            f"({type(exc).__name__}: {text}); start the database or correct the URL, or wait "
                            f"longer with --retry-for S (now {policy.give_up_s:g})") from None
        raise LoopError(f"storage {label!r}: cannot open it ({type(exc).__name__}: {text})") from None
    try:
        from optuna.storages._cached_storage import _CachedStorage  # what optuna.create_study puts around an RDB

        inner: Any = _CachedStorage(rdb)
    except ImportError:
        inner = rdb
    return RetryingStorage(inner, policy, say)


def round_study_name(name: str, k: int) -> str:
    return f"{name}/r{k:02d}"


def full_study_name(name: str) -> str:
    return f"{name}/full"


def open_study(storage: Any, study_name: str, n_objectives: int, sampler: Any = None) -> Any:
    """Create or load a study whose every objective is maximised."""
    optuna = _optuna()
    directions = ["maximize"] * n_objectives
    study = optuna.create_study(storage=storage, study_name=study_name, directions=directions, sampler=sampler,
                                load_if_exists=True)
    if len(study.directions) != n_objectives:
        raise LoopError(f"study {study_name!r} has {len(study.directions)} objective(s), the config {n_objectives}; "
                        "the objectives cannot change within a campaign")
    return study


#: Per study object: its study id and the trial ids looked up so far (both fixed once they exist).
_TRIAL_IDS: weakref.WeakKeyDictionary[Any, tuple[int, dict[int, int]]] = weakref.WeakKeyDictionary()


def trial_id(storage: Any, study: Any, number: int) -> int:
    """The storage's id of trial ``number`` of ``study``, through Optuna's public storage interface.

    A trial's id is what the storage's own calls take (``set_trial_user_attr``, a
    :class:`~loop.campaign.heartbeat.Heartbeat`, the keys of a
    :class:`~loop.campaign.heartbeat.StaleWatch`); Optuna keeps it private on ``Trial`` and ``FrozenTrial``.
    The study's id (``get_study_id_from_name``) is looked up once per study object and each trial's id
    (``get_trial_id_from_study_id_trial_number``) once per trial: neither changes once it exists, so later
    calls make no storage round trip.

    Parameters
    ----------
    storage : optuna.storages.BaseStorage
        The storage ``study`` lives in.
    study : optuna.Study
    number : int
        The trial's number within the study (``trial.number``).

    Raises
    ------
    KeyError
        When the storage has no such study or trial (Optuna's own error).
    """
    entry = _TRIAL_IDS.get(study)
    if entry is None:
        entry = (storage.get_study_id_from_name(study.study_name), {})
        _TRIAL_IDS[study] = entry
    study_id, trials = entry
    tid = trials.get(number)
    if tid is None:
        tid = trials[number] = int(storage.get_trial_id_from_study_id_trial_number(study_id, number))
    return tid


def sampler_seed(seed: int, *key: Any) -> int:
    """A 32-bit seed fixed by the campaign seed and a key (round, trials so far, ...)."""
    digest = hashlib.sha256(repr((int(seed), *key)).encode()).digest()
    return int.from_bytes(digest[:4], "little")


def make_sampler(kind: str, options: dict[str, Any], seed: int) -> Any:
    """An Optuna sampler.

    Parameters
    ----------
    kind : {'tpe', 'cmaes', 'nsga2', 'random'}
        ``tpe``: ``TPESampler`` (default ``multivariate = True``, ``group = True``, which suits the
        conditional space of the genome, and ``constant_liar = True`` for parallel workers);
        ``cmaes``: ``CmaEsSampler`` (needs the ``cmaes`` package; parameters outside the space common
        to all trials go to its independent sampler); ``nsga2``: ``NSGAIISampler``;
        ``random``: ``RandomSampler`` (the open loop).
    options : dict
        Keyword arguments of the sampler.
    seed : int
    """
    optuna = _optuna()
    samplers = optuna.samplers
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", optuna.exceptions.ExperimentalWarning)
        warnings.simplefilter("ignore", FutureWarning)
        if kind == "tpe":
            opts = {"multivariate": True, "group": True, "constant_liar": True, **options}
            return samplers.TPESampler(seed=seed, **opts)
        if kind == "cmaes":
            try:
                import cmaes  # noqa: F401
            except ImportError:
                raise LoopError("sampler.kind = 'cmaes' needs the package cmaes (pip install cmaes); "
                                "or use sampler.kind = 'tpe'") from None
            return samplers.CmaEsSampler(seed=seed, warn_independent_sampling=False, **options)
        if kind == "nsga2":
            return samplers.NSGAIISampler(seed=seed, **options)
        if kind == "random":
            return samplers.RandomSampler(seed=seed)
    raise LoopError(f"sampler.kind {kind!r}; choose one of tpe, cmaes, nsga2, random")
