"""Out-of-fold predictions on grouped splits.

Every model is scored the same way: for each ``(train, test)`` split a fresh
clone (:func:`sklearn.base.clone`, same parameters, unfitted) is fitted on the
training rows and predicts the test rows, so a prediction never comes from a
model that saw its design. Two models compared on the same splits see the
same training and test grasps.
"""

from __future__ import annotations

from collections.abc import Sequence

import numpy as np
from sklearn.base import clone

from surrogate.base import SurrogateModel
from surrogate.errors import SurrogateError

__all__ = ["cross_val_predict"]


def cross_val_predict(model: SurrogateModel, dataset, splits: Sequence[tuple], train_mask: np.ndarray | None = None
                      ) -> tuple[np.ndarray, np.ndarray]:
    """Out-of-fold mean and std of every row (NaN for rows in no test set).

    Parameters
    ----------
    model : SurrogateModel
        Template; it is cloned per split and itself left unfitted.
    dataset : GraspDataset
        All rows.
    splits : sequence of tuple
        ``(train, test, ...)`` row-index arrays (extra entries ignored).
    train_mask : ndarray of bool, optional
        Rows the model may train on (for instance only the logs an older
        model had); training rows outside it are dropped.
    """
    mean = np.full(len(dataset), np.nan)
    std = np.full(len(dataset), np.nan)
    for k, split in enumerate(splits):
        train, test = np.asarray(split[0]), np.asarray(split[1])
        if np.isin(dataset.design_index[test], dataset.design_index[train]).any():
            raise SurrogateError(f"split {k} has designs on both sides; use design-grouped splits")
        if train_mask is not None:
            train = train[train_mask[train]]
        if train.size == 0:
            raise SurrogateError(f"split {k} leaves no training rows")
        fitted = clone(model).fit(dataset.subset(train))
        m, s = fitted.predict(dataset.subset(test))
        mean[test], std[test] = m, s
    return mean, std
