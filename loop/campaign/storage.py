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
  starting; several processes may create Optuna's tables at once).

Studies: one per round, ``<name>/r<kk>`` (its objective is the scorer of that
round, so values told in one study are comparable), and ``<name>/full`` for
the promoted full-fidelity runs. All directions maximise.
"""

from __future__ import annotations

import hashlib
import warnings
from collections.abc import Callable
from typing import Any

from loop.errors import LoopError

__all__ = ["full_study_name", "make_sampler", "open_storage", "open_study", "round_study_name", "sampler_seed"]


def _optuna() -> Any:
    import optuna

    optuna.logging.set_verbosity(optuna.logging.WARNING)
    return optuna


def open_storage(spec: str, secret_file: str | None = None, retry: Any = None,
                 say: Callable[[str], None] | None = None) -> Any:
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
    """
    optuna = _optuna()
    if spec.startswith("journal:"):
        from pathlib import Path

        path = Path(spec[len("journal:"):])
        path.parent.mkdir(parents=True, exist_ok=True)
        try:
            from optuna.storages.journal import JournalFileBackend, JournalStorage

            return JournalStorage(JournalFileBackend(str(path)))
        except ImportError:  # Optuna 3
            return optuna.storages.JournalStorage(optuna.storages.JournalFileStorage(str(path)))
    return _open_rdb(spec, secret_file, retry, say)


def _with_driver(url: str) -> str:
    """``postgresql://`` with the driver that is installed: SQLAlchemy 2.1 defaults to psycopg 3, the project
    depends on psycopg2 (``postgresql+psycopg2://``); a URL naming its driver is left as it is."""
    import importlib.util

    scheme, sep, rest = url.partition("://")
    if scheme not in ("postgresql", "postgres") or not sep:
        return url
    if importlib.util.find_spec("psycopg") is None and importlib.util.find_spec("psycopg2") is not None:
        return f"postgresql+psycopg2://{rest}"
    return url


def _open_rdb(spec: str, secret_file: str | None, retry: Any, say: Callable[[str], None] | None) -> Any:
    from sqlalchemy.exc import SQLAlchemyError

    from loop.campaign.retry import RetryingStorage, RetryPolicy, call_with_retry, is_permanent, is_transient
    from loop.campaign.secrets import redact, resolve_credentials

    optuna = _optuna()
    creds = resolve_credentials(_with_driver(spec), secret_file)
    policy = retry or RetryPolicy()
    races = [0]

    def opening(exc: BaseException) -> bool:  # down or starting; or other processes creating the tables meanwhile
        if is_transient(exc):
            return True
        races[0] += 1
        return isinstance(exc, SQLAlchemyError) and not is_permanent(exc) and races[0] <= 5

    try:
        rdb = call_with_retry(optuna.storages.RDBStorage, creds.url, engine_kwargs=creds.engine_kwargs(),
                              policy=policy, what="opening the storage", say=say, transient=opening)
    except Exception as exc:  # bad URL, missing driver, unreachable server: one line for the user
        text = redact(str(exc).strip().splitlines()[0] if str(exc).strip() else "", creds.password)
        raise LoopError(f"storage {creds.redacted!r}: cannot open it ({type(exc).__name__}: {text})") from None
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
