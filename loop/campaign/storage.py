"""Optuna storages, studies and samplers of a campaign (Optuna is imported only here and lazily).

Storage specs (``CampaignConfig.storage_spec``):

* ``journal:PATH``: Optuna's journal file storage (``JournalStorage`` on a
  ``JournalFileBackend``, ``JournalFileStorage`` on Optuna 3): no server, an
  append-only log guarded by a file lock, safe for several worker processes
  on one machine. The default, in the campaign folder.
* an RDB URL (``sqlite:///campaign.db``, ``postgresql://user@host/db``, ...):
  ``optuna.storages.RDBStorage``.

Studies: one per round, ``<name>/r<kk>`` (its objective is the scorer of that
round, so values told in one study are comparable), and ``<name>/full`` for
the promoted full-fidelity runs. All directions maximise.
"""

from __future__ import annotations

import hashlib
import warnings
from typing import Any

from loop.errors import LoopError

__all__ = ["full_study_name", "make_sampler", "open_storage", "open_study", "round_study_name", "sampler_seed"]


def _optuna() -> Any:
    import optuna

    optuna.logging.set_verbosity(optuna.logging.WARNING)
    return optuna


def open_storage(spec: str) -> Any:
    """The Optuna storage of a spec (``journal:PATH`` or an RDB URL)."""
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
    try:
        return optuna.storages.RDBStorage(spec)
    except Exception as exc:  # bad URL, missing driver, unreachable server: one line for the user
        raise LoopError(f"storage {spec!r}: cannot open it ({type(exc).__name__}: {exc})") from None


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
