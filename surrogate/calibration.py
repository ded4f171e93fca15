"""Interval calibration: scale a model's predicted std so its central intervals cover what they claim.

A deep ensemble's mixture variance (:mod:`surrogate.models`) adds the spread
of its members' means to their own variances; on designs like the lab's the
members err in different directions, so their mean is far better than any
one of them and the mixture's intervals are too wide (the 90 % interval
covered 97 % of held-out grasps, the 50 % one 88 %), while each member alone
covers too little. No split inside one fit holds designs out of every member,
so the calibration uses the out-of-fold predictions that ``retrain`` makes
anyway (design-grouped folds or forward rounds). With normalised residuals
:math:`r_i = |y_i - \\mu_i| / \\sigma_i` of :math:`n` out-of-fold rows, the
split-conformal scale of level :math:`q` (Lei et al. 2018, normalised
residuals; Vovk et al. 2005) is

.. math::
    s = \\frac{r_{(k)}}{\\Phi^{-1}\\bigl(\\tfrac{1 + q}{2}\\bigr)}, \\qquad
    k = \\min\\bigl(n, \\lceil q (n + 1) \\rceil\\bigr),

the factor that makes the central :math:`q` Gaussian interval
:math:`\\mu \\pm \\Phi^{-1}(\\tfrac{1+q}{2})\\, s \\sigma` cover a share
:math:`q` of those rows. The stored model predicts :math:`s \\sigma` with
:math:`s` from every fold's rows. The held-out scores ``retrain`` reports
scale split :math:`j`'s predictions by :math:`s_{-j}`, computed from the
other splits' rows only (their models saw split :math:`j`'s designs, so
:math:`s_{-j}` is not quite independent of it: one number, learnt from other
designs' residuals). The scale leaves the means, and so R^2, RMSE and MAE,
unchanged; it changes coverage and NLL.
"""

from __future__ import annotations

from collections.abc import Sequence
from statistics import NormalDist

import numpy as np

from surrogate.errors import SurrogateError

__all__ = ["LEVEL", "MIN_ROWS", "calibrate_out_of_fold", "conformal_scale"]

#: Interval level :math:`q` the scale is fitted for.
LEVEL = 0.9
#: Fewer out-of-fold rows than this give no scale (1.0).
MIN_ROWS = 20


def conformal_scale(y: np.ndarray, mean: np.ndarray, std: np.ndarray, level: float = LEVEL) -> float:
    """The split-conformal scale :math:`s` of the module docstring (1.0 below :data:`MIN_ROWS` finite rows)."""
    if not 0.0 < level < 1.0:
        raise SurrogateError(f"calibration level must lie in (0, 1), got {level}")
    y, mean, std = (np.asarray(a, dtype=np.float64) for a in (y, mean, std))
    ok = np.isfinite(y) & np.isfinite(mean) & np.isfinite(std) & (std > 0)
    n = int(ok.sum())
    if n < MIN_ROWS:
        return 1.0
    residual = np.abs(y[ok] - mean[ok]) / std[ok]
    k = min(n, int(np.ceil(level * (n + 1))))
    scale = float(np.partition(residual, k - 1)[k - 1]) / NormalDist().inv_cdf(0.5 + level / 2)
    return scale if np.isfinite(scale) and scale > 0 else 1.0


def calibrate_out_of_fold(y: np.ndarray, mean: np.ndarray, std: np.ndarray, splits: Sequence[tuple],
                          level: float = LEVEL) -> tuple[np.ndarray, list[float], float]:
    """Out-of-fold std scaled split by split with :math:`s_{-j}`, those scales, and :math:`s` of every row.

    Parameters
    ----------
    y, mean, std : ndarray
        Forces and out-of-fold predictions (NaN where a row was in no test set).
    splits : sequence of tuple
        The ``(train, test, ...)`` row indices the predictions came from.
    level : float
        :math:`q`.
    """
    std = np.asarray(std, dtype=np.float64)
    out = std.copy()
    scales = []
    for split in splits:
        test = np.asarray(split[1])
        others = np.ones(std.size, dtype=bool)
        others[test] = False
        s = conformal_scale(np.asarray(y)[others], np.asarray(mean)[others], std[others], level)
        out[test] = std[test] * s
        scales.append(s)
    return out, scales, conformal_scale(y, mean, std, level)
