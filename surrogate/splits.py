"""Train/test splits that never let a design sit on both sides.

* :func:`group_kfold`: K folds of whole designs. Designs are shuffled with the
  seed, then, largest first, each goes to the fold with the fewest rows so
  far (ties: the lowest fold), so folds have nearly equal row counts and a
  design's grasps all land in one fold.
* :func:`round_splits`: forward chaining over campaign rounds: train on every
  round before round k, test on round k (rounds ordered by their first
  timestamp); by default test rows of designs already seen in training are
  dropped, so the split is also design-grouped.
* :func:`validation_split`: a grouped hold-out of training designs for early
  stopping.

Each split is a ``(train_rows, test_rows)`` pair of sorted int64 arrays.
"""

from __future__ import annotations

import numpy as np

from surrogate.errors import SurrogateError

__all__ = ["design_folds", "group_kfold", "round_splits", "validation_split"]

Split = tuple[np.ndarray, np.ndarray]


def group_kfold(groups: np.ndarray, n_splits: int = 5, seed: int = 0) -> list[Split]:
    """K folds of whole groups with balanced row counts.

    Parameters
    ----------
    groups : ndarray, shape (n,)
        Group label (design id) per row.
    n_splits : int
        Number of folds, at least 2 and at most the number of groups.
    seed : int
        Seed of the shuffle of groups.

    Returns
    -------
    list of (train, test)
        ``n_splits`` pairs; every row is in exactly one test set.
    """
    groups = np.asarray(groups)
    uniq, inverse, counts = np.unique(groups, return_inverse=True, return_counts=True)
    if not isinstance(n_splits, int | np.integer) or n_splits < 2:
        raise SurrogateError(f"n_splits = {n_splits!r}; grouped cross-validation needs at least 2 folds")
    if len(uniq) < n_splits:
        raise SurrogateError(f"{len(uniq)} design(s) cannot fill {n_splits} folds; lower the number of folds "
                             "or add designs")
    rng = np.random.default_rng(seed)
    perm = rng.permutation(len(uniq))
    order = perm[np.argsort(-counts[perm], kind="stable")]
    fold_of = np.empty(len(uniq), dtype=np.int64)
    load = np.zeros(n_splits, dtype=np.int64)
    for g in order:
        k = int(np.argmin(load))
        fold_of[g] = k
        load[k] += counts[g]
    row_fold = fold_of[inverse]
    rows = np.arange(len(groups), dtype=np.int64)
    return [(rows[row_fold != k], rows[row_fold == k]) for k in range(n_splits)]


def design_folds(dataset, n_splits: int = 5, seed: int = 0) -> list[Split]:
    """:func:`group_kfold` over a :class:`~surrogate.dataset.GraspDataset`'s designs."""
    return group_kfold(dataset.groups, n_splits, seed)


def round_splits(rounds: np.ndarray, groups: np.ndarray, timestamps: np.ndarray | None = None,
                 exclude_seen_designs: bool = True) -> list[tuple[np.ndarray, np.ndarray, str]]:
    """Forward-chaining splits over campaign rounds.

    Parameters
    ----------
    rounds, groups : ndarray, shape (n,)
        Round and design of every row.
    timestamps : ndarray of str, optional
        ISO times; rounds are ordered by their earliest one (then by name).
        Without them, by name.
    exclude_seen_designs : bool
        Drop test rows whose design appears in the training rounds.

    Returns
    -------
    list of (train, test, round)
        One entry per round after the first that keeps at least one test row.
    """
    rounds, groups = np.asarray(rounds), np.asarray(groups)
    names = sorted(set(rounds.tolist()))
    if timestamps is not None:
        ts = np.asarray(timestamps)
        first = {r: min(ts[rounds == r].tolist()) for r in names}
        names.sort(key=lambda r: (first[r], r))
    if len(names) < 2:
        raise SurrogateError(f"round splits need at least 2 campaign rounds, the data has {names}; "
                             "give plan_id prefixes or a 'round' column, or use design folds")
    rows = np.arange(len(rounds), dtype=np.int64)
    out = []
    for k in range(1, len(names)):
        train = rows[np.isin(rounds, names[:k])]
        test = rows[rounds == names[k]]
        if exclude_seen_designs:
            test = test[~np.isin(groups[test], groups[train])]
        if test.size:
            out.append((train, test, names[k]))
    if not out:
        raise SurrogateError("every later round only retests designs of earlier rounds; no design-grouped "
                             "round split exists (set exclude_seen_designs=False)")
    return out


def validation_split(groups: np.ndarray, fraction: float, rng: np.random.Generator,
                     min_groups: int = 1) -> Split:
    """Hold out about ``fraction`` of the groups (at least ``min_groups``, at most all but one)."""
    groups = np.asarray(groups)
    uniq = np.unique(groups)
    if len(uniq) < 2:
        raise SurrogateError(f"a grouped validation split needs at least 2 designs, got {len(uniq)}")
    if not 0.0 < fraction < 1.0:
        raise SurrogateError(f"validation fraction must lie in (0, 1), got {fraction}")
    n_val = int(np.clip(round(fraction * len(uniq)), min_groups, len(uniq) - 1))
    val_groups = rng.choice(uniq, size=n_val, replace=False)
    is_val = np.isin(groups, val_groups)
    rows = np.arange(len(groups), dtype=np.int64)
    return rows[~is_val], rows[is_val]
