"""The interface every surrogate model shares, and the model kinds.

A model follows the scikit-learn estimator contract: ``__init__`` stores its
parameters unchanged (so :func:`sklearn.base.clone` and ``get_params`` work),
``fit(dataset)`` validates and learns, attributes learnt in ``fit`` end in
``_``, and ``predict(dataset)`` returns the predictive mean and standard
deviation of the retention force (N) of every row, ``std > 0`` (a model
implements ``_predict``; ``predict`` multiplies its std by the interval scale
that :meth:`SurrogateModel.calibrate_intervals` sets, :mod:`surrogate.calibration`). A fitted model
exports its state as plain arrays (:meth:`SurrogateModel.export_state`) that
the registry stores without pickle, and is rebuilt from them by
:meth:`SurrogateModel.from_state`.
"""

from __future__ import annotations

import importlib
import inspect
from collections.abc import Mapping
from typing import Any, ClassVar

import numpy as np
from sklearn.base import BaseEstimator

from surrogate.errors import SurrogateError
from surrogate.features import FeatureSpec
from surrogate.names import MODEL_KINDS

__all__ = ["MODEL_KINDS", "SurrogateModel", "make_model", "model_class", "param_names"]



def model_class(kind: str) -> type[SurrogateModel]:
    """The class of a model kind (imported lazily: torch only when needed)."""
    if kind not in MODEL_KINDS:
        raise SurrogateError(f"model kind {kind!r} is unknown; choose one of {sorted(MODEL_KINDS)}")
    module, name = MODEL_KINDS[kind].split(":")
    return getattr(importlib.import_module(module), name)


def param_names(cls: type) -> list[str]:
    """Names of the parameters of a model class's ``__init__``."""
    return [p for p in inspect.signature(cls.__init__).parameters if p != "self"]


def make_model(kind: str, params: Mapping[str, Any] | None = None) -> SurrogateModel:
    """A new, unfitted model of ``kind`` with ``params`` (names checked against its ``__init__``)."""
    cls = model_class(kind)
    params = dict(params or {})
    known = param_names(cls)
    unknown = sorted(set(params) - set(known))
    if unknown:
        raise SurrogateError(f"model {kind}: unknown parameter(s) {unknown}; it takes {known}")
    return cls(**params)


class SurrogateModel(BaseEstimator):
    """Base class: ``fit(dataset) -> self``, ``predict(dataset) -> (mean, std)``."""

    #: Registry name of the model kind.
    kind: ClassVar[str] = ""
    #: How the registry stores the state: ``'npz'`` (numpy) or ``'torch'`` (a state dict).
    state_format: ClassVar[str] = "npz"

    def fit(self, dataset) -> SurrogateModel:  # pragma: no cover - abstract
        raise NotImplementedError

    def predict(self, dataset) -> tuple[np.ndarray, np.ndarray]:
        """Mean and std (N) of every row: the model's own (:meth:`_predict`), the std times the interval
        scale set by :meth:`calibrate_intervals` (1 until then)."""
        mean, std = self._predict(dataset)
        return mean, std * getattr(self, "interval_scale_", 1.0)

    def _predict(self, dataset) -> tuple[np.ndarray, np.ndarray]:  # pragma: no cover - abstract
        raise NotImplementedError

    def calibrate_intervals(self, scale: float) -> SurrogateModel:
        """Multiply every predicted std by ``scale`` from now on (:mod:`surrogate.calibration`); a new fit
        forgets it."""
        self._check_fitted()
        if isinstance(scale, bool) or not isinstance(scale, int | float) or not (np.isfinite(scale) and scale > 0):
            raise SurrogateError(f"interval scale {scale!r}; give a finite number > 0")
        self.interval_scale_ = float(scale)
        return self

    def export_state(self) -> tuple[dict, dict]:  # pragma: no cover - abstract
        """``(extras, arrays)``: JSON-able fitted values and named arrays (numpy, or torch tensors)."""
        raise NotImplementedError

    @classmethod
    def from_state(cls, params: Mapping[str, Any], extras: Mapping[str, Any],
                   arrays: Mapping[str, Any]) -> SurrogateModel:  # pragma: no cover - abstract
        """Rebuild a fitted model from :meth:`export_state`'s output and its parameters."""
        raise NotImplementedError

    # --- shared checks ------------------------------------------------------------------
    def _check_fitted(self) -> None:
        if not hasattr(self, "spec_"):
            raise SurrogateError(f"{type(self).__name__} is not fitted; call fit(dataset) first "
                                 "(or load a model from the registry)")

    def _check_predict_data(self, dataset) -> None:
        self._check_fitted()
        if dataset.spec != self.spec_:
            raise SurrogateError(f"the dataset's features {dataset.spec.to_dict()} differ from the model's "
                                 f"{self.spec_.to_dict()}; build the dataset with the model's spec")

    def _check_train_data(self, dataset, min_rows: int = 2, min_designs: int = 2) -> None:
        self.__dict__.pop("interval_scale_", None)  # every fit starts here: a scale belongs to the old fit
        if not isinstance(getattr(dataset, "spec", None), FeatureSpec):
            raise SurrogateError(f"{type(self).__name__}.fit needs a surrogate.dataset.GraspDataset, "
                                 f"got {type(dataset).__name__}")
        if not dataset.has_target:
            raise SurrogateError("the training data has rows without a measured force (NaN); fit on logged grasps")
        if len(dataset) < min_rows or dataset.n_designs < min_designs:
            raise SurrogateError(f"{type(self).__name__} needs at least {min_rows} grasps of {min_designs} designs, "
                                 f"got {len(dataset)} of {dataset.n_designs}")
