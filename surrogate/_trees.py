"""Gradient-boosted trees as plain arrays: export from scikit-learn, predict with numpy.

A fitted :class:`sklearn.ensemble.GradientBoostingRegressor` predicts

.. math::

    F(x) = F_0 + \\nu \\sum_{t=1}^{T} f_t(x),

with the constant initial model :math:`F_0`, the learning rate :math:`\\nu`
and regression trees :math:`f_t`. Each tree is read from its public
``tree_`` arrays (``children_left``, ``children_right``, ``feature``,
``threshold``, ``value``) and all trees are stored end to end in one set of
arrays, so a forest is saved as an ``.npz`` of numbers (no pickle, no
dependence on scikit-learn's private formats) and predicted by walking every
sample down every tree at once. Like scikit-learn, inputs are compared in
float32 (``x_f <= threshold`` goes left).
"""

from __future__ import annotations

import numpy as np

__all__ = ["FOREST_KEYS", "export_forest", "predict_forest"]

FOREST_KEYS = ("feature", "threshold", "left", "right", "value", "roots", "learning_rate", "baseline", "depth")


def export_forest(gbr, X_check: np.ndarray) -> dict[str, np.ndarray]:
    """The trees of a fitted ``GradientBoostingRegressor`` as flat arrays.

    ``F_0`` is recovered as ``gbr.predict(x) - nu * sum_t f_t(x)`` on the first
    row of ``X_check``, and the whole export is checked against ``gbr.predict``
    on up to 256 rows of ``X_check``.
    """
    trees = [est[0].tree_ for est in gbr.estimators_]
    counts = np.array([t.node_count for t in trees], dtype=np.int64)
    offsets = np.concatenate([[0], np.cumsum(counts)])
    left, right = [], []
    for t, off in zip(trees, offsets[:-1], strict=True):
        cl, cr = t.children_left.astype(np.int64), t.children_right.astype(np.int64)
        left.append(np.where(cl < 0, -1, cl + off))
        right.append(np.where(cr < 0, -1, cr + off))
    forest = {
        "feature": np.concatenate([t.feature for t in trees]).astype(np.int64),
        "threshold": np.concatenate([t.threshold for t in trees]).astype(np.float64),
        "left": np.concatenate(left), "right": np.concatenate(right),
        "value": np.concatenate([t.value[:, 0, 0] for t in trees]).astype(np.float64),
        "roots": offsets[:-1].copy(),
        "learning_rate": np.array([gbr.learning_rate], dtype=np.float64),
        "baseline": np.array([0.0]),
        "depth": np.array([max(int(t.max_depth) for t in trees)], dtype=np.int64),
    }
    X_check = np.asarray(X_check, dtype=np.float64)[:256]
    forest["baseline"][0] = float(gbr.predict(X_check[:1])[0] - predict_forest(forest, X_check[:1])[0])
    ref = gbr.predict(X_check)
    got = predict_forest(forest, X_check)
    if not np.allclose(got, ref, rtol=1e-9, atol=1e-9 * (1.0 + np.abs(ref).max())):
        raise RuntimeError(f"tree export disagrees with scikit-learn by {np.abs(got - ref).max():.3e}; "
                           "scikit-learn's tree arrays may have changed meaning")
    return forest


def predict_forest(forest: dict[str, np.ndarray], X: np.ndarray, chunk: int = 4096) -> np.ndarray:
    """Evaluate an exported forest on ``X`` (``(n, p)``)."""
    X = np.asarray(X, dtype=np.float64).astype(np.float32).astype(np.float64)
    feature, threshold, value = forest["feature"], forest["threshold"], forest["value"]
    left, right, roots = forest["left"], forest["right"], forest["roots"]
    depth = int(forest["depth"][0])
    out = np.empty(X.shape[0])
    for s in range(0, X.shape[0], chunk):
        Xc = X[s:s + chunk]
        rows = np.arange(Xc.shape[0])[:, None]
        node = np.broadcast_to(roots, (Xc.shape[0], roots.size)).copy()
        for _ in range(depth + 1):
            leaf = left[node] < 0
            if leaf.all():
                break
            f = np.where(leaf, 0, feature[node])
            go_left = Xc[rows, f] <= threshold[node]
            node = np.where(leaf, node, np.where(go_left, left[node], right[node]))
        out[s:s + chunk] = value[node].sum(axis=1)
    return forest["baseline"][0] + forest["learning_rate"][0] * out
