"""Accuracy and calibration of probabilistic force predictions.

For measured forces :math:`y_i`, predicted means :math:`\\mu_i` and standard
deviations :math:`\\sigma_i`:

.. math::

    R^2 = 1 - \\frac{\\sum (y_i - \\mu_i)^2}{\\sum (y_i - \\bar y)^2}, \\quad
    \\mathrm{RMSE} = \\sqrt{\\tfrac1n \\sum (y_i - \\mu_i)^2}, \\quad
    \\mathrm{NLL} = \\tfrac1n \\sum \\Bigl[\\tfrac12 \\log(2\\pi\\sigma_i^2)
        + \\frac{(y_i - \\mu_i)^2}{2\\sigma_i^2}\\Bigr],

and the coverage of the central :math:`q` interval
:math:`\\mu_i \\pm z_q \\sigma_i`, :math:`z_q = \\Phi^{-1}(\\tfrac12 + \\tfrac q2)`:
the share of :math:`y_i` inside it; a calibrated model covers :math:`q`.
"""

from __future__ import annotations

from collections.abc import Sequence
from statistics import NormalDist

import numpy as np

from surrogate.errors import SurrogateError

__all__ = ["LEVELS", "coverage", "finite_or_none", "gaussian_nll", "mae", "r2", "rmse", "summarize"]

#: Central-interval levels reported.
LEVELS: tuple[float, ...] = (0.5, 0.8, 0.9, 0.95)


def _check(y: np.ndarray, mean: np.ndarray, std: np.ndarray | None = None) -> None:
    if y.shape != mean.shape or (std is not None and std.shape != y.shape) or y.ndim != 1 or y.size == 0:
        raise SurrogateError(f"metrics need 1-D arrays of one length, got {y.shape}, {mean.shape}")


def r2(y: np.ndarray, mean: np.ndarray) -> float:
    """Coefficient of determination (NaN when ``y`` is constant)."""
    y, mean = np.asarray(y, float), np.asarray(mean, float)
    _check(y, mean)
    ss = float(np.sum((y - y.mean()) ** 2))
    return float(1.0 - np.sum((y - mean) ** 2) / ss) if ss > 0 else float("nan")


def rmse(y: np.ndarray, mean: np.ndarray) -> float:
    y, mean = np.asarray(y, float), np.asarray(mean, float)
    _check(y, mean)
    return float(np.sqrt(np.mean((y - mean) ** 2)))


def mae(y: np.ndarray, mean: np.ndarray) -> float:
    y, mean = np.asarray(y, float), np.asarray(mean, float)
    _check(y, mean)
    return float(np.mean(np.abs(y - mean)))


def gaussian_nll(y: np.ndarray, mean: np.ndarray, std: np.ndarray) -> float:
    """Mean Gaussian negative log-likelihood (nats per grasp)."""
    y, mean, std = (np.asarray(a, float) for a in (y, mean, std))
    _check(y, mean, std)
    var = np.maximum(std, 1e-12) ** 2
    return float(np.mean(0.5 * np.log(2 * np.pi * var) + (y - mean) ** 2 / (2 * var)))


def coverage(y: np.ndarray, mean: np.ndarray, std: np.ndarray, level: float) -> float:
    """Share of ``y`` inside the central ``level`` interval :math:`\\mu \\pm z \\sigma`."""
    if not 0.0 < level < 1.0:
        raise SurrogateError(f"interval level must lie in (0, 1), got {level}")
    y, mean, std = (np.asarray(a, float) for a in (y, mean, std))
    _check(y, mean, std)
    z = NormalDist().inv_cdf(0.5 + level / 2)
    return float(np.mean(np.abs(y - mean) <= z * std))


def _block(y: np.ndarray, mean: np.ndarray, std: np.ndarray, levels: Sequence[float]) -> dict:
    return {"n": int(y.size), "r2": r2(y, mean), "rmse_N": rmse(y, mean), "mae_N": mae(y, mean),
            "nll": gaussian_nll(y, mean, std), "mean_force_N": float(np.mean(y)),
            "mean_std_N": float(np.mean(std)),
            "coverage": {f"{round(100 * q)}": coverage(y, mean, std, q) for q in levels}}


def summarize(y: np.ndarray, mean: np.ndarray, std: np.ndarray, objects: np.ndarray | None = None,
              levels: Sequence[float] = LEVELS) -> dict:
    """All metrics, overall and per object (``per_object``), as a JSON-able dict.

    Rows with a NaN prediction (not in any test fold) are left out; ``n`` says how many count.
    """
    y, mean, std = (np.asarray(a, float) for a in (y, mean, std))
    ok = np.isfinite(mean) & np.isfinite(std) & np.isfinite(y)
    if not ok.any():
        raise SurrogateError("no row has both a measured force and a prediction; nothing to score")
    out = _block(y[ok], mean[ok], std[ok], levels)
    if objects is not None:
        obj = np.asarray(objects)[ok]
        out["per_object"] = {str(o): _block(y[ok][obj == o], mean[ok][obj == o], std[ok][obj == o], levels)
                             for o in sorted(set(obj.tolist()))}
    return out


def finite_or_none(obj):
    """``obj`` with every non-finite float replaced by None (JSON has no NaN), recursively."""
    if isinstance(obj, dict):
        return {k: finite_or_none(v) for k, v in obj.items()}
    if isinstance(obj, list | tuple):
        return [finite_or_none(v) for v in obj]
    if isinstance(obj, float | np.floating):
        return float(obj) if np.isfinite(obj) else None
    return obj
