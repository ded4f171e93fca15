"""Ranking candidates and picking a diverse lab batch.

Ranking (:func:`rank`): by Pareto rank of the values (all maximised; one
objective gives one rank per distinct value), then by the first value.

Batch (:func:`select_batch`): greedy max-min over the thresholded material
maps (``design.npz['material_map']``) with the Hamming distance
:func:`loop.design.diversity.hamming` (the fraction of elements whose material
differs): the best-ranked candidate first, then repeatedly the candidate whose
smallest distance to the batch so far is largest (ties: the better-ranked).
Designs on different grids are compared after nearest-neighbour resampling to
the first one's grid. Without diversity the batch is the top of the ranking.
"""

from __future__ import annotations

from collections.abc import Sequence
from pathlib import Path

import numpy as np

__all__ = ["pareto_ranks", "rank", "select_batch"]


def pareto_ranks(values: np.ndarray) -> np.ndarray:
    """Non-dominated sorting rank (0: the front) of rows of ``values`` (every column maximised)."""
    v = np.asarray(values, dtype=float).reshape(len(values), -1)
    n = v.shape[0]
    ranks = np.full(n, -1)
    left = np.arange(n)
    r = 0
    while left.size:
        sub = v[left]
        dominated = np.array([np.any(np.all(sub >= s, axis=1) & np.any(sub > s, axis=1)) for s in sub])
        ranks[left[~dominated]] = r
        left = left[dominated]
        r += 1
    return ranks


def rank(values: Sequence[Sequence[float]]) -> list[int]:
    """Indices of ``values`` from best to worst (Pareto rank, then the first value)."""
    if not len(values):
        return []
    v = np.asarray(values, dtype=float).reshape(len(values), -1)
    ranks = pareto_ranks(v)
    return sorted(range(len(v)), key=lambda i: (ranks[i], -v[i, 0], i))


def _material_map(run_dir: Path) -> np.ndarray:
    with np.load(Path(run_dir) / "design.npz") as data:
        return np.array(data["material_map"])


def _resample(a: np.ndarray, shape: tuple[int, ...]) -> np.ndarray:
    if a.shape == shape:
        return a
    idx = np.ix_(*[np.minimum((np.arange(n) + 0.5) * a.shape[i] / n, a.shape[i] - 1).astype(int)
                   for i, n in enumerate(shape)])
    return a[idx]


def select_batch(run_dirs: Sequence[Path], order: Sequence[int], k: int, diversity: bool = True) -> list[int]:
    """Indices of ``k`` candidates for the lab.

    Parameters
    ----------
    run_dirs : sequence of path
        The candidates' run folders.
    order : sequence of int
        Candidates from best to worst (:func:`rank`).
    k : int
        Batch size (fewer when there are fewer candidates).
    diversity : bool
        Greedy max-min Hamming distance (module docstring), or the top ``k``.
    """
    order = list(order)
    if not diversity or len(order) <= k:
        return order[:k]
    from loop.design.diversity import hamming

    maps = {i: _material_map(run_dirs[i]) for i in order}
    shape = maps[order[0]].shape
    maps = {i: _resample(m, shape) for i, m in maps.items()}
    chosen = [order[0]]
    nearest = {i: hamming(maps[i], maps[order[0]]) for i in order[1:]}
    while len(chosen) < k and nearest:
        pick = max(nearest, key=lambda i: (nearest[i], -order.index(i)))
        chosen.append(pick)
        del nearest[pick]
        for i in nearest:
            nearest[i] = min(nearest[i], hamming(maps[i], maps[pick]))
    return chosen
