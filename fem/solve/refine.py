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
    flexible: bool = False,
) -> tuple[np.ndarray, int, bool]:
    """Independent PCG runs on the columns of ``b`` sharing each preconditioner call.

    With ``flexible`` the search directions use the Polak-Ribiere coefficient
    ``beta = r_{k+1}^T (z_{k+1} - z_k) / r_k^T z_k`` instead of Fletcher-Reeves'
    ``r_{k+1}^T z_{k+1} / r_k^T z_k``: the same method for a fixed SPD preconditioner in exact
    arithmetic, and one that keeps converging when the preconditioner is slightly non-symmetric
    or varies (a float32 V-cycle; flexible CG, Notay 2000), at the price of one more block.

    Parameters
    ----------
    A : sparse matrix, SPD
    b : array, shape (n, k)
    apply_m : callable
        ``apply_m(R)`` returns ``M R`` for a block ``R`` of shape ``(n, j)``.
    tol : float
        Stop a column when ``||b - A x|| <= tol ||b||``, checked on the true residual (the
        recursive one only says when to check).
    maxiter : int
    x0 : array, shape (n, k), optional
        Starting guess (warm start).
    flexible : bool
        Polak-Ribiere instead of Fletcher-Reeves (above).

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
    restart = np.zeros(b.shape[1], dtype=bool)
    for it in range(1, maxiter + 1):
        idx = np.nonzero(active)[0]
        ap = A @ p[:, idx]
        alpha = rz[idx] / np.einsum("ij,ij->j", p[:, idx], ap)
        x[:, idx] += alpha * p[:, idx]
        r[:, idx] -= alpha * ap
        done = idx[np.linalg.norm(r[:, idx], axis=0) <= target[idx]]
        if done.size:
            # the recursive residual drifts from b - A x (an inexact preconditioner, a badly
            # conditioned A): a column is done when its true residual is small; otherwise its
            # residual is replaced by the true one and its search direction restarted
            true = b[:, done] - A @ x[:, done]
            small = np.linalg.norm(true, axis=0) <= target[done]
            active[done[small]] = False
            r[:, done[~small]] = true[:, ~small]
            restart[done[~small]] = True
        if not active.any():
            return x, it, True
        idx = np.nonzero(active)[0]
        z_old = z[:, idx] if flexible else None
        z[:, idx] = apply_m(r[:, idx])
        rz_new = np.einsum("ij,ij->j", r[:, idx], z[:, idx])
        numerator = np.einsum("ij,ij->j", r[:, idx], z[:, idx] - z_old) if flexible else rz_new
        beta = np.where(restart[idx], 0.0, numerator / rz[idx])
        p[:, idx] = z[:, idx] + beta * p[:, idx]
        rz[idx] = rz_new
        restart[idx] = False
    return x, maxiter, False
