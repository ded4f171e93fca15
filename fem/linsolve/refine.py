"""Conjugate gradients preconditioned by an approximate inverse, for several right-hand sides.

Used to turn a float32 Cholesky factor into float64 solutions: with
``M ~ A^{-1}`` (the single-precision substitution), CG on ``A x = b``
converges in a handful of iterations when ``M A`` is close to the identity,
and each iteration costs one application of ``M`` to all the active columns
at once (one multi-right-hand-side substitution) and one product with ``A``.
"""

from __future__ import annotations

from collections.abc import Callable

import numpy as np
import scipy.sparse as sp


def block_pcg(
    A: sp.spmatrix,
    b: np.ndarray,
    apply_m: Callable[[np.ndarray], np.ndarray],
    tol: float,
    maxiter: int,
    x0: np.ndarray | None = None,
) -> tuple[np.ndarray, int, bool]:
    """Independent PCG runs on the columns of ``b`` sharing each preconditioner call.

    Parameters
    ----------
    A : sparse matrix, SPD
    b : array, shape (n, k)
    apply_m : callable
        ``apply_m(R)`` returns ``M R`` for a block ``R`` of shape ``(n, j)``.
    tol : float
        Stop a column when ``||b - A x|| <= tol ||b||``.
    maxiter : int
    x0 : array, shape (n, k), optional
        Starting guess (warm start).

    Returns
    -------
    x : array, shape (n, k)
    iterations : int
        Iterations of the slowest column.
    converged : bool
    """
    x = np.zeros_like(b) if x0 is None else np.array(x0, dtype=float)
    r = b - A @ x if x0 is not None else b.copy()
    nb = np.linalg.norm(b, axis=0)
    target = tol * np.where(nb > 0, nb, 1.0)
    active = np.linalg.norm(r, axis=0) > target
    if not active.any():
        return x, 0, True
    z = np.zeros_like(b)
    z[:, active] = apply_m(r[:, active])
    p = z.copy()
    rz = np.einsum("ij,ij->j", r, z)
    for it in range(1, maxiter + 1):
        idx = np.nonzero(active)[0]
        ap = A @ p[:, idx]
        alpha = rz[idx] / np.einsum("ij,ij->j", p[:, idx], ap)
        x[:, idx] += alpha * p[:, idx]
        r[:, idx] -= alpha * ap
        done = np.linalg.norm(r[:, idx], axis=0) <= target[idx]
        active[idx[done]] = False
        if not active.any():
            return x, it, True
        idx = np.nonzero(active)[0]
        z[:, idx] = apply_m(r[:, idx])
        rz_new = np.einsum("ij,ij->j", r[:, idx], z[:, idx])
        p[:, idx] = z[:, idx] + (rz_new / rz[idx]) * p[:, idx]
        rz[idx] = rz_new
    return x, maxiter, False
