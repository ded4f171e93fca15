"""The fitted values every surrogate model kind shares, and their entries in its exported state.

Every model (:mod:`surrogate.baselines`, :mod:`surrogate.models`) learns

* ``std_floor_``: a positive floor of its predicted standard deviations,
  :math:`10^{-6} \\max(\\mathrm{sd}(y), 10^{-3})` of its training forces :math:`y`;
* ``spec_``: the :class:`~surrogate.features.FeatureSpec` of its training data,
  whose presence marks a fitted model (``SurrogateModel._check_fitted``), so
  :func:`fitted` sets it last;

and stores them in :meth:`SurrogateModel.export_state`'s extras as ``std_floor``
and ``spec`` (:func:`shared_extras`), from which :func:`restored` rebuilds them.
"""

from __future__ import annotations

from collections.abc import Mapping
from typing import Any, TypeVar

import numpy as np

from surrogate.base import SurrogateModel
from surrogate.features import FeatureSpec

M = TypeVar("M", bound=SurrogateModel)


def std_floor(y: np.ndarray) -> float:
    """A positive floor for predicted standard deviations: :math:`10^{-6} \\max(\\mathrm{sd}(y), 10^{-3})`."""
    return 1e-6 * max(float(np.std(y)), 1e-3)


def fitted(model: M, dataset: Any, y: np.ndarray) -> M:
    """``model`` with its shared fitted values set: the std floor of forces ``y``, the spec of ``dataset``.

    Parameters
    ----------
    model : SurrogateModel
        A model at the end of its ``fit``, every other fitted attribute set.
    dataset : GraspDataset
        Its training data.
    y : ndarray
        The forces (N) the model was fitted on (a subset of ``dataset.y`` where the model fits one).

    Returns
    -------
    SurrogateModel
        ``model`` itself, for ``return fitted(self, dataset, y)``.
    """
    model.std_floor_ = std_floor(y)
    model.spec_ = dataset.spec
    return model


def shared_extras(model: SurrogateModel) -> dict[str, Any]:
    """The extras of :meth:`SurrogateModel.export_state` that every kind writes: ``std_floor``, ``spec``."""
    return {"std_floor": model.std_floor_, "spec": model.spec_.to_dict()}


def restored(cls: type[M], params: Mapping[str, Any], extras: Mapping[str, Any]) -> M:
    """A model ``cls(**params)`` with the shared fitted values of ``extras`` (:func:`shared_extras`)."""
    model = cls(**params)
    model.std_floor_ = float(extras["std_floor"])
    model.spec_ = FeatureSpec.from_dict(extras["spec"])
    return model
