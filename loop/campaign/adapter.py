"""The cheap in-campaign update: a shrunk linear correction of a frozen model's predictions.

A pretrained surrogate predicts, for each tested design :math:`i`, a mean :math:`\\mu_i` and standard
deviation :math:`\\sigma_i` of its force at an objective's condition; the lab measured :math:`y_i`. The
campaign's rig, objects or vacuum differ from the pretraining data's, so after each lab round the
prediction is corrected by

.. math::

    \\hat y = a + b \\mu, \\qquad \\hat\\sigma = c \\, b \\, \\sigma,

fitted in closed form (microseconds) by ridge regression pulled towards the identity
(:math:`a = 0`, :math:`b = 1`) with the weight of :math:`n_0` pseudo-designs,

.. math::

    \\min_{a, b} \\sum_i (y_i - a - b \\mu_i)^2 + n_0 a^2 + n_0 \\overline{\\mu^2} (b - 1)^2,

with :math:`b` kept non-negative (a correction may flatten the model's ranking, never invert it), and
the interval scale :math:`c` from the standardised residuals, shrunk towards 1 the same way:
:math:`c^2 = (n_0 + \\sum_i r_i^2 / (b \\sigma_i)^2) / (n_0 + n)`, :math:`r_i = y_i - a - b \\mu_i`.
With no tested design the correction is the identity. The model's weights are never touched, so the
update costs no refit and cannot break the model; a full refit (``update = "refit"``) remains for when
the campaign's data outgrow the pretraining data.
"""

from __future__ import annotations

from collections.abc import Mapping, Sequence
from dataclasses import asdict, dataclass
from typing import Any

import numpy as np

__all__ = ["PSEUDO_DESIGNS", "Correction", "fit_correction", "leave_one_out"]

#: The weight :math:`n_0` of the identity, in designs.
PSEUDO_DESIGNS = 3.0


@dataclass(frozen=True)
class Correction:
    """``mean -> a + b mean``, ``std -> c b std`` (:func:`fit_correction`).

    Attributes
    ----------
    a : float
        The offset :math:`a` (N).
    b : float
        The slope :math:`b` (dimensionless, never negative).
    c : float
        The interval scale :math:`c` (dimensionless).
    n : int
        The tested designs it was fitted on (0: the identity).
    """

    a: float = 0.0
    b: float = 1.0
    c: float = 1.0
    n: int = 0

    def apply(self, mean: np.ndarray, std: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """The corrected mean and std."""
        mean, std = np.asarray(mean, float), np.asarray(std, float)
        return self.a + self.b * mean, self.c * max(self.b, 1e-6) * std

    def as_dict(self) -> dict[str, Any]:
        return {k: (round(v, 6) if isinstance(v, float) else v) for k, v in asdict(self).items()}

    @classmethod
    def from_dict(cls, data: Mapping[str, Any] | None) -> Correction:
        data = dict(data or {})
        return cls(float(data.get("a", 0.0)), float(data.get("b", 1.0)), float(data.get("c", 1.0)),
                   int(data.get("n", 0)))


def fit_correction(mean: Sequence[float], std: Sequence[float], measured: Sequence[float],
                   n0: float = PSEUDO_DESIGNS) -> Correction:
    """The correction of the module docstring fitted on tested designs (identity for none)."""
    mu, sd, y = (np.asarray(v, float) for v in (mean, std, measured))
    n = int(y.size)
    if n == 0:
        return Correction()
    m2 = float(np.mean(mu**2)) or 1.0
    # normal equations of the penalised least squares in (a, b)
    lhs = np.array([[n + n0, mu.sum()], [mu.sum(), (mu**2).sum() + n0 * m2]])
    rhs = np.array([y.sum(), (mu * y).sum() + n0 * m2])
    a, b = np.linalg.solve(lhs, rhs)
    if b < 0.0:  # never invert the ranking: the best non-negative slope is 0, the shrunk mean
        b = 0.0
        a = float(y.sum() / (n + n0))
    resid = y - a - b * mu
    scale = np.maximum(max(b, 1e-6) * np.maximum(sd, 1e-9), 1e-9)
    c = float(np.sqrt((n0 + np.sum((resid / scale) ** 2)) / (n0 + n)))
    return Correction(float(a), float(b), c, n)


def leave_one_out(mean: Sequence[float], std: Sequence[float], measured: Sequence[float],
                  n0: float = PSEUDO_DESIGNS) -> np.ndarray:
    """Each design's corrected mean from the correction fitted on the other designs (out of fold)."""
    mu, sd, y = (np.asarray(v, float) for v in (mean, std, measured))
    out = np.empty_like(mu)
    for i in range(mu.size):
        keep = np.arange(mu.size) != i
        corr = fit_correction(mu[keep], sd[keep], y[keep], n0)
        out[i] = corr.a + corr.b * mu[i]
    return out
