"""Scores of designs: the surrogate's acquisition, or a prior from the TO result before any surrogate.

With a surrogate (the registry's model of the round), objective ``o`` of a
design has the predictive mean :math:`\\mu` and standard deviation
:math:`\\sigma` of its retention force (N) at the objective's condition:

* ``OBJECT``: the centre pose, a fresh gripper (cycle 0);
* ``OBJECT@robust``: the mean of :math:`\\mu` and of :math:`\\sigma` over the plan's poses;
* ``OBJECT@durable``: the centre pose at the durability cycle;

all at the plan's vacuum set point, corrected by the campaign's in-campaign update when it has one
(:mod:`loop.campaign.adapter`: :math:`\\mu \\to a + b \\mu`, :math:`\\sigma \\to c b \\sigma`). A model
trained on screening/full pairs scores screening runs only (:mod:`surrogate.pairs`) and gives a promoted
design the score of its screening run (:func:`score_promoted`). The acquisition is

* ``ucb``: :math:`\\mu + \\kappa \\sigma`;
* ``ei``: the expected improvement over the best measured value :math:`f^*`
  of the objective (0 before any measurement),
  :math:`(\\mu - f^* - \\xi) \\Phi(z) + \\sigma \\varphi(z)`, :math:`z = (\\mu - f^* - \\xi) / \\sigma`;
* ``mean``: :math:`\\mu`.

Before any surrogate exists every objective is the prior: ``cost``, the
negative final TO cost (comparable between designs of one cost function), or
``closing``, the closing displacement of the output edge (mm). Every value is
maximised.

Measured values (the lab's truth) come from the log store: per design, the
mean force of the objective's object over its grasps at the centre pose
before the durability cycle (``OBJECT``), over every pose before it
(``@robust``), or at and after it (``@durable``).
"""

from __future__ import annotations

from collections.abc import Mapping, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from loop.campaign.config import AcquisitionConfig, LabConfig, Objective
from loop.errors import LoopError

__all__ = ["PriorScorer", "Scores", "SurrogateScorer", "measured_values", "prior_value", "score_promoted"]

CENTRE = (0.0, 0.0, 0.0, 0.0)


@dataclass(frozen=True)
class Scores:
    """The values of one design (one per objective) with the mean and std behind them (None for a prior)."""

    values: tuple[float, ...]
    mean: tuple[float, ...] | None = None
    std: tuple[float, ...] | None = None
    scorer: str = ""
    extra: dict = field(default_factory=dict)

    def as_dict(self, objectives: Sequence[Objective]) -> dict[str, Any]:
        names = [o.name for o in objectives]
        out: dict[str, Any] = {"scorer": self.scorer, "values": dict(zip(names, self.values, strict=True))}
        if self.mean is not None and self.std is not None:
            out["mean_N"] = dict(zip(names, self.mean, strict=True))
            out["std_N"] = dict(zip(names, self.std, strict=True))
        return out


def prior_value(result: dict, prior: str) -> float:
    """The prior score of a TO result (``cost``: ``-cost``; ``closing``: the closing displacement, mm)."""
    key = "cost" if prior == "cost" else "closing_displacement_mm"
    value = result.get(key)
    if not isinstance(value, (int, float)) or not np.isfinite(value):
        raise LoopError(f"result.json has no finite {key!r} for the prior {prior!r}; "
                        "use acquisition.prior = 'cost' for a scene without an output edge")
    return -float(value) if prior == "cost" else float(value)


class PriorScorer:
    """Scores before any surrogate: every objective is the prior of the TO result."""

    def __init__(self, acquisition: AcquisitionConfig) -> None:
        self.acquisition = acquisition
        self.label = f"prior:{acquisition.prior}"

    def score(self, run_dirs: Sequence[Path]) -> list[Scores]:
        from loop.campaign.evaluate import read_result

        n = len(self.acquisition.objectives)
        return [Scores((prior_value(read_result(p), self.acquisition.prior),) * n, scorer=self.label)
                for p in run_dirs]


class SurrogateScorer:
    """Scores from a stored surrogate model and the acquisition.

    Parameters
    ----------
    registry : path
        The surrogate registry.
    version : str
        The model version (fixed for the round).
    acquisition, lab : AcquisitionConfig, LabConfig
    best : dict of str to float
        Best measured value per objective name (for ``ei``).
    """

    def __init__(self, registry: Path, version: str, acquisition: AcquisitionConfig, lab: LabConfig,
                 best: dict[str, float] | None = None, correction: Mapping[str, Any] | None = None) -> None:
        from loop.campaign.adapter import Correction
        from surrogate.registry import Registry

        self.model, self.card = Registry(registry).load(version)
        self.version = version
        self.acquisition, self.lab = acquisition, lab
        self.best = dict(best or {})
        self.correction = {name: Correction.from_dict(c) for name, c in (correction or {}).items()}
        self.label = f"surrogate:{version}:{acquisition.kind}"

    @property
    def pairs(self) -> bool:
        """Whether the model was trained on screening/full pairs (then it scores screening runs only)."""
        return isinstance(self.card.get("fidelity_pair"), Mapping)

    def _poses(self, objective: Objective) -> list[tuple[float, float, float, float]]:
        if objective.kind != "robust":
            return [CENTRE]
        from loop.lab.plan import select_poses

        return [p.as_tuple() for p in select_poses(self.lab.poses)]

    def predict(self, run_dirs: Sequence[Path], objective: Objective) -> tuple[np.ndarray, np.ndarray]:
        """Mean and std (N) of ``objective`` for each run folder."""
        from surrogate.archive import read_design
        from surrogate.dataset import query_dataset
        from surrogate.errors import SurrogateError
        from surrogate.pairs import check_run_folder

        try:
            for p in run_dirs:
                check_run_folder(self.card, p)
        except SurrogateError as exc:
            raise LoopError(str(exc)) from None
        spec = self.model.spec_
        if spec.response:
            from loop.lab.response import ensure_responses

            ensure_responses(run_dirs, self.lab.virtual, self.lab.vacuum_kPa)
        records = [read_design(p, spec.resolution, spec.channels, spec.response) for p in run_dirs]
        cycle = self.lab.durability_cycles if objective.kind == "durable" else 0
        means, stds = [], []
        for pose in self._poses(objective):
            ds = query_dataset(records, spec, [objective.object], cycle=int(cycle or 0),
                               vacuum_kPa=self.lab.vacuum_kPa, pose=pose)
            mean, std = self.model.predict(ds)
            where = {d: i for i, d in enumerate(ds.groups.tolist())}
            order = [where[r.design_id] for r in records]
            means.append(np.asarray(mean)[order])
            stds.append(np.asarray(std)[order])
        mean, std = np.mean(means, axis=0), np.mean(stds, axis=0)
        if objective.name in self.correction:
            mean, std = self.correction[objective.name].apply(mean, std)
        return mean, std

    def acquire(self, mean: np.ndarray, std: np.ndarray, objective: Objective) -> np.ndarray:
        """The acquisition of the module docstring."""
        acq = self.acquisition
        if acq.kind == "mean":
            return mean
        if acq.kind == "ucb":
            return mean + acq.kappa * std
        from scipy.stats import norm

        gain = mean - self.best.get(objective.name, 0.0) - acq.xi
        sigma = np.maximum(std, 1e-12)
        z = gain / sigma
        return gain * norm.cdf(z) + sigma * norm.pdf(z)

    def score(self, run_dirs: Sequence[Path]) -> list[Scores]:
        if not run_dirs:
            return []
        cols = []
        for o in self.acquisition.objectives:
            mean, std = self.predict(run_dirs, o)
            cols.append((self.acquire(mean, std, o), mean, std))
        out = []
        for i in range(len(run_dirs)):
            out.append(Scores(tuple(float(c[0][i]) for c in cols), tuple(float(c[1][i]) for c in cols),
                              tuple(float(c[2][i]) for c in cols), self.label))
        return out


def score_promoted(scorer: PriorScorer | SurrogateScorer, screening_dir: Path, full_dir: Path) -> Scores:
    """The score of a promoted design: a pair model's score of its screening run (what it was trained to
    read), the prior of the full run itself, and any other surrogate's score of the full run."""
    if isinstance(scorer, SurrogateScorer) and scorer.pairs:
        return scorer.score([screening_dir])[0]
    return scorer.score([full_dir])[0]


def measured_values(store: Path, objectives: Sequence[Objective], durability_cycles: int | None,
                    design_ids: Sequence[str] | None = None) -> dict[str, dict[str, float]]:
    """Measured value per design and objective name (module docstring); designs without grasps are left out."""
    from loop.lab.store import LogStore

    if not Path(store).is_dir():
        return {}
    rows = LogStore(store).read().to_pylist()
    wanted = None if design_ids is None else set(design_ids)
    out: dict[str, dict[str, float]] = {}
    for o in objectives:
        groups: dict[str, list[float]] = {}
        for r in rows:
            if r["object"] != o.object or (wanted is not None and r["design_id"] not in wanted):
                continue
            late = durability_cycles is not None and r["cycle"] >= durability_cycles
            centre = (r["dx_mm"], r["dy_mm"], r["tx_deg"], r["ty_deg"]) == CENTRE
            keep = {"force": centre and not late, "robust": not late, "durable": centre and late}[o.kind]
            if keep:
                groups.setdefault(r["design_id"], []).append(float(r["force_N"]))
        for d, forces in groups.items():
            out.setdefault(d, {})[o.name] = float(np.mean(forces))
    return out
