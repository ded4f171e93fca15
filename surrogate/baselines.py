"""Baselines: the paper's linear fit and gradient-boosted quantile trees.

:class:`PaperLinear` is the estimate of Pinskier et al. (2024, Figure 4c):
retention force fitted linearly to the simulated strain energy SE and output
displacement D at the centre pose (it explained 19.2 % of the variance),

.. math::

    \\hat F = \\beta_0 + \\beta_1 \\, \\mathrm{SE} + \\beta_2 \\, D,

by ordinary least squares; its predictive standard deviation is the OLS one,
:math:`\\sigma(x) = s \\sqrt{1 + a^T (A^T A)^{-1} a}` with
:math:`a = (1, \\mathrm{SE}, D)` and :math:`s^2 = \\mathrm{RSS} / (n - 3)`.

:class:`GradientBoostingSurrogate` fits three gradient-boosted tree
ensembles on the design scalars and the scene: the mean (squared error) and
the :math:`q_-` and :math:`q_+` quantiles (pinball loss), default the
:math:`\\pm 1\\sigma` quantiles 0.1587 and 0.8413. The quantile spread
:math:`w = (\\hat q_+ - \\hat q_-) / (z_+ - z_-)` alone is overconfident on
new designs (the quantile trees fit their training designs closely, and the
spread can collapse to zero), so it is calibrated on held-out designs: the
three ensembles are first fitted without a grouped share of the designs, and
:math:`(a, b)` of

.. math::

    \\sigma^2 = a^2 w^2 + b^2

maximise the Gaussian likelihood of the held-out residuals; then the
ensembles are refitted on every design. The trees are kept as
plain arrays (:mod:`surrogate._trees`), so the registry stores them in an
``.npz`` and loading needs neither pickle nor the training data.
"""

from __future__ import annotations

from collections.abc import Mapping, Sequence
from typing import Any

import numpy as np
from scipy.optimize import minimize
from scipy.stats import norm
from sklearn.ensemble import GradientBoostingRegressor

from surrogate._fitted import fitted, restored, shared_extras
from surrogate._trees import FOREST_KEYS, export_forest, predict_forest
from surrogate.base import SurrogateModel
from surrogate.errors import SurrogateError
from surrogate.splits import validation_split

__all__ = ["GradientBoostingSurrogate", "PaperLinear"]


class PaperLinear(SurrogateModel):
    """Force linear in SE and D, fitted at the centre pose (the paper's estimate).

    Parameters
    ----------
    features : tuple of str
        Tabular columns of the fit (default SE and D).
    centre_only : bool
        Fit on the centre-pose grasps only, as the paper did; False fits every grasp.
    centre_tol : float
        Tolerance of the centre pose (mm and degrees).
    """

    kind = "paper_linear"

    def __init__(self, features: Sequence[str] = ("strain_energy_mJ", "output_displacement_mm"),
                 centre_only: bool = True, centre_tol: float = 1e-6) -> None:
        self.features = features
        self.centre_only = centre_only
        self.centre_tol = centre_tol

    def _design(self, dataset) -> np.ndarray:
        X = dataset.tabular()[:, self.feature_index_]
        return np.concatenate([np.ones((X.shape[0], 1)), X], axis=1)

    def fit(self, dataset) -> PaperLinear:
        """Least squares on the (centre-pose) grasps of ``dataset``."""
        features = list(self.features)
        p = len(features) + 1
        self._check_train_data(dataset, min_rows=p + 1)
        names = dataset.spec.tabular_names
        unknown = [f for f in features if f not in names]
        if unknown or not features:
            raise SurrogateError(f"PaperLinear features {unknown or features} are not tabular columns {list(names)}")
        mask = dataset.centre_mask(self.centre_tol) if self.centre_only else np.ones(len(dataset), bool)
        if mask.sum() < p + 1:
            raise SurrogateError(f"PaperLinear needs at least {p + 1} grasps at the centre pose "
                                 f"(dx = dy = tx = ty = 0), the data has {int(mask.sum())}; "
                                 "log centre grasps or set centre_only=False")
        index = np.array([names.index(f) for f in features], dtype=np.int64)
        X = dataset.tabular()[mask][:, index]
        A = np.concatenate([np.ones((X.shape[0], 1)), X], axis=1)
        y = dataset.y[mask]
        beta, _, rank, _ = np.linalg.lstsq(A, y, rcond=None)
        if rank < p:
            raise SurrogateError(f"PaperLinear: the columns {features} are constant or collinear at the centre pose; "
                                 "the fit needs designs that differ in them")
        resid = y - A @ beta
        self.feature_index_ = index
        self.intercept_ = float(beta[0])
        self.coef_ = beta[1:].copy()
        self.resid_std_ = float(np.sqrt(resid @ resid / (A.shape[0] - p)))
        self.cov_unscaled_ = np.linalg.inv(A.T @ A)
        self.n_train_ = int(A.shape[0])
        return fitted(self, dataset, y)

    def _predict(self, dataset) -> tuple[np.ndarray, np.ndarray]:
        """OLS mean and predictive standard deviation of every row (any pose)."""
        self._check_predict_data(dataset)
        A = self._design(dataset)
        mean = A @ np.concatenate([[self.intercept_], self.coef_])
        lever = np.einsum("ij,jk,ik->i", A, self.cov_unscaled_, A)
        std = np.maximum(self.resid_std_ * np.sqrt(1.0 + lever), self.std_floor_)
        return mean, std

    def export_state(self) -> tuple[dict, dict]:
        self._check_fitted()
        extras = {"intercept": self.intercept_, "resid_std": self.resid_std_, "n_train": self.n_train_,
                  **shared_extras(self)}
        return extras, {"feature_index": self.feature_index_, "coef": self.coef_, "cov_unscaled": self.cov_unscaled_}

    @classmethod
    def from_state(cls, params: Mapping[str, Any], extras: Mapping[str, Any], arrays: Mapping[str, Any]) -> PaperLinear:
        m = restored(cls, params, extras)
        m.feature_index_ = np.asarray(arrays["feature_index"], dtype=np.int64)
        m.intercept_ = float(extras["intercept"])
        m.coef_ = np.asarray(arrays["coef"], dtype=np.float64)
        m.resid_std_ = float(extras["resid_std"])
        m.cov_unscaled_ = np.asarray(arrays["cov_unscaled"], dtype=np.float64)
        m.n_train_ = int(extras["n_train"])
        return m


class GradientBoostingSurrogate(SurrogateModel):
    """Gradient-boosted trees on the design scalars and the scene: a mean and two quantiles.

    Parameters
    ----------
    n_estimators, learning_rate, max_depth, subsample, min_samples_leaf :
        Passed to each :class:`sklearn.ensemble.GradientBoostingRegressor`.
    quantiles : tuple of float
        :math:`(q_-, q_+)` with :math:`0 < q_- < 0.5 < q_+ < 1`.
    calibration_fraction : float
        Share of the designs held out to calibrate :math:`(a, b)`; 0 skips the
        calibration (:math:`a = 1, b = 0`), as do fewer than 5 designs.
    random_state : int
        Seed of the row subsampling (``subsample < 1``) and of the held-out designs.
    """

    kind = "gradient_boosting"

    def __init__(self, n_estimators: int = 300, learning_rate: float = 0.05, max_depth: int = 3,
                 subsample: float = 0.8, min_samples_leaf: int = 5,
                 quantiles: Sequence[float] = (0.1587, 0.8413), calibration_fraction: float = 0.2,
                 random_state: int = 0) -> None:
        self.n_estimators = n_estimators
        self.learning_rate = learning_rate
        self.max_depth = max_depth
        self.subsample = subsample
        self.min_samples_leaf = min_samples_leaf
        self.quantiles = quantiles
        self.calibration_fraction = calibration_fraction
        self.random_state = random_state

    def _regressor(self, **loss) -> GradientBoostingRegressor:
        return GradientBoostingRegressor(n_estimators=self.n_estimators, learning_rate=self.learning_rate,
                                         max_depth=self.max_depth, subsample=self.subsample,
                                         min_samples_leaf=self.min_samples_leaf, random_state=self.random_state,
                                         **loss)

    def _forests(self, X: np.ndarray, y: np.ndarray, q: tuple[float, float]) -> dict[str, dict]:
        try:
            return {
                "mean": export_forest(self._regressor(loss="squared_error").fit(X, y), X),
                "lo": export_forest(self._regressor(loss="quantile", alpha=q[0]).fit(X, y), X),
                "hi": export_forest(self._regressor(loss="quantile", alpha=q[1]).fit(X, y), X),
            }
        except (ValueError, TypeError) as exc:
            raise SurrogateError(f"GradientBoostingSurrogate: bad parameter ({exc})") from None

    def _raw(self, forests: dict, X: np.ndarray, z_width: float) -> tuple[np.ndarray, np.ndarray]:
        mean = predict_forest(forests["mean"], X)
        spread = np.abs(predict_forest(forests["hi"], X) - predict_forest(forests["lo"], X)) / z_width
        return mean, spread

    @staticmethod
    def _fit_scale(resid: np.ndarray, spread: np.ndarray) -> tuple[float, float]:
        """:math:`(a, b)` maximising the Gaussian likelihood of ``resid`` with :math:`\\sigma^2 = a^2 w^2 + b^2`."""
        tiny = 1e-12 + 1e-9 * float(np.mean(resid**2))

        def nll(theta: np.ndarray) -> float:
            var = np.exp(2 * theta[0]) * spread**2 + np.exp(2 * theta[1]) + tiny
            return float(np.mean(0.5 * np.log(var) + resid**2 / (2 * var)))

        b0 = max(0.1 * float(np.std(resid)), 1e-6)
        res = minimize(nll, np.array([0.0, np.log(b0)]), method="Nelder-Mead",
                       options={"xatol": 1e-6, "fatol": 1e-9, "maxiter": 2000})
        a, b = np.exp(res.x)
        return float(a), float(b)

    def fit(self, dataset) -> GradientBoostingSurrogate:
        """Calibrate on held-out designs, then fit the mean and the two quantile ensembles on every row."""
        self._check_train_data(dataset, min_rows=4)
        q = tuple(float(v) for v in self.quantiles)
        if len(q) != 2 or not 0.0 < q[0] < 0.5 < q[1] < 1.0:
            raise SurrogateError(f"quantiles = {self.quantiles}; give (q_lo, q_hi) with 0 < q_lo < 0.5 < q_hi < 1")
        if not 0.0 <= float(self.calibration_fraction) < 1.0:
            raise SurrogateError(f"calibration_fraction = {self.calibration_fraction}; give a share in [0, 1)")
        X, y = dataset.tabular(), dataset.y
        z_width = float(norm.ppf(q[1]) - norm.ppf(q[0]))
        scale = (1.0, 0.0)
        if self.calibration_fraction > 0 and dataset.n_designs >= 5:
            rng = np.random.default_rng(self.random_state)
            train, held = validation_split(dataset.groups, float(self.calibration_fraction), rng)
            mean, spread = self._raw(self._forests(X[train], y[train], q), X[held], z_width)
            scale = self._fit_scale(y[held] - mean, spread)
        self.forests_ = self._forests(X, y, q)
        self.z_width_ = z_width
        self.scale_ = np.asarray(scale, dtype=np.float64)
        self.n_features_in_ = int(X.shape[1])
        return fitted(self, dataset, y)

    def _predict(self, dataset) -> tuple[np.ndarray, np.ndarray]:
        """Mean from the squared-error trees, :math:`\\sigma = \\sqrt{a^2 w^2 + b^2}` from the quantile spread."""
        self._check_predict_data(dataset)
        mean, spread = self._raw(self.forests_, dataset.tabular(), self.z_width_)
        a, b = self.scale_
        return mean, np.maximum(np.sqrt((a * spread) ** 2 + b**2), self.std_floor_)

    def export_state(self) -> tuple[dict, dict]:
        self._check_fitted()
        arrays = {f"{name}.{k}": v for name, f in self.forests_.items() for k, v in f.items()}
        arrays["scale"] = self.scale_
        extras = {"z_width": self.z_width_, "n_features_in": self.n_features_in_, **shared_extras(self)}
        return extras, arrays

    @classmethod
    def from_state(cls, params: Mapping[str, Any], extras: Mapping[str, Any],
                   arrays: Mapping[str, Any]) -> GradientBoostingSurrogate:
        m = restored(cls, params, extras)
        m.forests_ = {name: {k: np.asarray(arrays[f"{name}.{k}"]) for k in FOREST_KEYS}
                      for name in ("mean", "lo", "hi")}
        m.z_width_ = float(extras["z_width"])
        m.scale_ = np.asarray(arrays["scale"], dtype=np.float64)
        m.n_features_in_ = int(extras["n_features_in"])
        return m
