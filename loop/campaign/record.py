"""The campaign as the coordinator publishes it in the storage, for workers on other machines.

The coordinator (``gripforge campaign run``) keeps a study ``<name>/campaign``
(no trials) whose user attributes are the record workers read:

=============  ==========================================================================================
``format``     :data:`FORMAT`
``config``     the resolved config (``CampaignConfig.as_dict``; its storage URL never holds a password)
``scenes``     the TOML text of the screening and full scenes (run-folder names hash these bytes)
``options``    ``stale_after_s``, ``heartbeat_s`` and ``artifacts`` (the artifact store, or None)
``coordinator`` host, pid, session of the coordinator that published last
``state``      ``running``, ``waiting`` (a rig round waits for logs) or ``done`` (workers exit)
``round``      ``{"k", "status", "scorer"}``: ``status`` ``trials`` while round ``k`` asks trials,
               ``closed`` after; ``scorer`` the round's (``{"kind": "prior", ...}`` or
               ``{"kind": "surrogate", "version", "best", "artifact"}`` with the registry version
               uploaded to the artifact store)
=============  ==========================================================================================

A worker rebuilds from it the part of the config a trial needs
(:func:`worker_config`): levels, space, sampler, acquisition, lab plan
settings, with the scenes written into its own folder.
"""

from __future__ import annotations

import json
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from loop.campaign.retry import RetryPolicy
from loop.errors import LoopError

__all__ = ["FORMAT", "ClusterOptions", "publish_campaign", "read_record", "record_study_name", "worker_config"]

FORMAT = "gripforge.campaign-record/1"


@dataclass(frozen=True)
class ClusterOptions:
    """How the processes of one campaign share it (command-line options, not part of the config).

    Parameters
    ----------
    stale_after_s : float
        A RUNNING trial of another machine whose heartbeat stopped this long is failed and re-asked.
    artifacts : str or None
        The artifact store (folder or ``s3://BUCKET``); None: the campaign folder's ``artifacts/`` for an RDB
        storage, none for a journal file.
    storage_secret : str or None
        A file with the database password (:mod:`loop.campaign.secrets`).
    retry : RetryPolicy
        Backoff of storage calls.
    """

    stale_after_s: float = 300.0
    artifacts: str | None = None
    storage_secret: str | None = None
    retry: RetryPolicy = field(default_factory=RetryPolicy)

    @property
    def heartbeat_s(self) -> float:
        from loop.campaign.heartbeat import heartbeat_interval

        return heartbeat_interval(self.stale_after_s)


def record_study_name(name: str) -> str:
    return f"{name}/campaign"


def publish_campaign(storage: Any, cfg: Any, options: ClusterOptions, artifacts: str | None,
                     coordinator: dict) -> Any:
    """Create or update the record study of ``cfg`` (config, scenes, options); returns the study."""
    from loop.campaign.storage import open_study

    study = open_study(storage, record_study_name(cfg.name), 1)
    scenes = {"screening": cfg.screening.scene_path.read_text(encoding="utf-8"),
              "full": cfg.full.scene_path.read_text(encoding="utf-8")}
    values = {"config": cfg.as_dict(), "scenes": scenes,
              "options": {"stale_after_s": options.stale_after_s, "heartbeat_s": options.heartbeat_s,
                          "artifacts": artifacts},
              "coordinator": coordinator, "format": FORMAT}  # the format last: a worker reads no half record
    old = study.user_attrs
    if "state" not in old:
        study.set_user_attr("state", "running")
    for key, value in values.items():
        if old.get(key) != json.loads(json.dumps(value)):
            study.set_user_attr(key, value)
    return study


def read_record(storage: Any, name: str) -> dict | None:
    """The record of campaign ``name`` (None while no coordinator has published it)."""
    from optuna.exceptions import OptunaError

    try:
        study_id = storage.get_study_id_from_name(record_study_name(name))
    except KeyError:
        return None
    except OptunaError:
        return None
    attrs = storage.get_study_user_attrs(study_id)
    if attrs.get("format") != FORMAT:
        return None
    return attrs


def _fidelity(name: str, data: dict, text: str, folder: Path) -> Any:
    from fem.errors import FemError
    from fem.optim.optimize import Settings
    from fem.output.io import atomic_write_text
    from loop.campaign.config import Fidelity

    folder.mkdir(parents=True, exist_ok=True)
    path = folder / f"{name}.toml"
    if not path.is_file() or path.read_text(encoding="utf-8") != text:
        atomic_write_text(path, text)
    try:
        settings = Settings.from_dict(dict(data["settings"]), f"fidelity.{name}")
    except (FemError, TypeError) as exc:
        raise LoopError(f"the published config's fidelity.{name}: {exc}; update this worker's gripforge") from None
    return Fidelity(name, path, settings, data.get("level"), data.get("pressure"))


def worker_config(record: dict, root: Path, storage_label: str) -> Any:
    """The :class:`~loop.campaign.config.CampaignConfig` a worker evaluates trials with.

    Parameters
    ----------
    record : dict
        :func:`read_record`'s.
    root : path
        The worker's folder of campaigns (its campaign folder is ``root/<name>``; the scenes go to
        ``root/<name>/scenes``).
    storage_label : str
        The storage URL as it may be shown (redacted).
    """
    from loop.campaign.config import (
        AcquisitionConfig,
        CampaignConfig,
        LabConfig,
        Objective,
        SamplerConfig,
        SurrogateConfig,
    )
    from loop.campaign.space import SearchSpace

    c = record["config"]
    root = Path(root).resolve()
    scenes = root / c["name"] / "scenes"
    screening = _fidelity("screening", c["screening"], record["scenes"]["screening"], scenes)
    full = _fidelity("full", c["full"], record["scenes"]["full"], scenes)
    space = SearchSpace.from_dict({k: v for k, v in c["space"].items() if v is not None})
    sampler = SamplerConfig(c["sampler"]["kind"], {k: v for k, v in c["sampler"].items() if k != "kind"})
    a = c["acquisition"]
    acquisition = AcquisitionConfig(a["kind"], a["kappa"], a["xi"], a["prior"],
                                    tuple(Objective.parse(o, "the published config") for o in a["objectives"]))
    s = c["surrogate"]
    # a worker scores with the round's published version and correction; the init model was used by the
    # coordinator (its identity stays in the published config)
    surrogate = SurrogateConfig(s["kind"], dict(s["params"]), s["folds"], s["metric"], s["min_gain"], s["enabled"],
                                bool(s.get("response")), None, s.get("update", "refit"), s.get("gate", "rank"),
                                float(s.get("belief_weight", 10.0)))
    lab = c["lab"]
    poses = lab["poses"] if isinstance(lab["poses"], str) else tuple(lab["poses"])
    lab_cfg = LabConfig(lab["backend"], tuple(lab["objects"]), lab["repeats"], poses, lab["vacuum_kPa"],
                        lab["durability_cycles"], None, lab["outbox"], lab["inbox"], lab["poll_s"], lab["wait_s"])
    return CampaignConfig(c["name"], Path(c["source"]), c["description"], c["mode"], c["seed"], c["rounds"],
                          c["trials_per_round"], c["promote"], c["designs_per_round"], root, storage_label,
                          screening, full, space, sampler, acquisition, surrogate, lab_cfg,
                          c["selection"]["diversity"])
