r"""The multigrid V-cycle and its conjugate gradients in torch, on the CPU or a CUDA device.

The hierarchy (Galerkin products, smoother intervals, the coarsest factor) is built by
:class:`fem.solve.multigrid.Hierarchy` with SciPy; this module copies its levels to a torch device
and runs there what every CG iteration repeats: the products with the level matrices (torch sparse
CSR), the Chebyshev smoothing, the transfers and CG itself, all right-hand sides of a solve as one
block (a sparse matrix times an ``(n, k)`` dense block reads the matrix once for every column).

The coarsest level is solved

* on the CPU by the hierarchy's own factor (PARDISO or SuperLU), through NumPy;
* on a CUDA device by a dense Cholesky factor of the coarsest matrix on the device, in float64
  (a 15,288-dof coarsest level of the paper mesh is a 1.9 GB dense matrix; torch has no sparse
  Cholesky).

CG is the same as :func:`fem.solve.refine.block_pcg`: independent runs per column sharing each
preconditioner call, each stopped when its true residual ``||b - A x|| <= tol ||b||`` (the recursive
residual only says when to check; a column whose true residual is still above the target has its
residual replaced by the true one and its direction restarted). CG is float64 whatever the cycle's
precision. torch is imported when this engine is first used.
"""

from __future__ import annotations

import warnings
from typing import Any

import numpy as np
import scipy.sparse as sp

from fem.errors import FemError
from fem.solve.smoothers import chebyshev


def _torch():
    try:
        import torch
    except ImportError:  # pragma: no cover - torch is a dependency of the project
        raise FemError("mg engine 'torch' needs PyTorch: pip install torch") from None
    return torch


def resolve_device(device: str) -> str:
    """``'auto'``: CUDA when a device is present, else the CPU; ``'cuda'`` without a device is an error."""
    torch = _torch()
    if device == "auto":
        return "cuda" if torch.cuda.is_available() else "cpu"
    if device == "cuda" and not torch.cuda.is_available():
        raise FemError("mg option device 'cuda': no CUDA device is available here; use device 'auto' or 'cpu'")
    if device not in ("cpu", "cuda"):
        raise FemError(f"mg option device must be 'auto', 'cpu' or 'cuda', got {device!r}")
    return device


def _csr(A: sp.csr_matrix, dtype: Any, device: str):
    torch = _torch()
    with warnings.catch_warnings():  # "sparse CSR tensor support is in beta state": the API used here is stable
        warnings.simplefilter("ignore", UserWarning)
        return torch.sparse_csr_tensor(torch.from_numpy(A.indptr.astype(np.int32, copy=False)),
                                       torch.from_numpy(A.indices.astype(np.int32, copy=False)),
                                       torch.from_numpy(np.ascontiguousarray(A.data)).to(dtype),
                                       size=A.shape, device=device)


class TorchCycle:
    """A hierarchy's V-cycle and block PCG on one torch device.

    Parameters
    ----------
    device : {'cpu', 'cuda'}
    single : bool
        Run the V-cycle in float32 (CG is always float64).
    """

    def __init__(self, device: str, single: bool = True) -> None:
        torch = _torch()
        self.device = device
        self.dtype = torch.float32 if single else torch.float64
        self.levels: list[dict] = []
        self.fine = None
        self._transfers: dict[int, tuple] = {}  # id(P) -> (P, P and R on the device): they depend on the grid only
        self._coarse_numpy = None
        self._chol = None

    def release(self) -> None:
        """Drop the device copies (before the hierarchy is rebuilt, so that two never coexist)."""
        self.levels, self.fine, self._chol, self._coarse_numpy = [], None, None, None

    def load(self, hierarchy) -> None:
        """Copy the levels of ``hierarchy`` (after a build or a new finest matrix) to the device."""
        torch = _torch()
        self.release()
        for lv in hierarchy.levels[:-1]:
            sm = lv.smoother
            if id(lv.P) not in self._transfers:
                self._transfers[id(lv.P)] = (lv.P, _csr(lv.P, self.dtype, self.device), _csr(lv.R, self.dtype,
                                                                                             self.device))
            _, P, R = self._transfers[id(lv.P)]  # the SciPy P is held too, so that its id stays its own
            self.levels.append({
                "A": _csr(lv.A, self.dtype, self.device), "P": P, "R": R,
                "dinv": _csr(sm.dinv, self.dtype, self.device) if sp.issparse(sm.dinv) else
                torch.from_numpy(np.asarray(sm.dinv, dtype=np.float64)).to(self.dtype).to(self.device)[:, None],
                "hi": sm.hi, "lo": sm.lo, "degree": sm.degree,
            })
        self.fine = _csr(hierarchy.levels[0].A, torch.float64, self.device)
        coarsest = hierarchy.levels[-1].A
        if self.device == "cpu":
            self._coarse_numpy = hierarchy.coarse.solve
            self._chol = None
        else:
            dense = _csr(coarsest, torch.float64, self.device).to_dense()
            self._chol, info = torch.linalg.cholesky_ex(dense)
            del dense
            if int(info) != 0:
                raise FemError("mg engine 'torch': the dense Cholesky factor of the coarsest level failed (the matrix "
                               "is not positive definite)")

    def _coarse(self, b):
        torch = _torch()
        if self._chol is not None:
            return torch.cholesky_solve(b.to(torch.float64), self._chol).to(self.dtype)
        x = self._coarse_numpy(b.cpu().numpy().astype(np.float64))
        return torch.from_numpy(np.asarray(x).reshape(b.shape)).to(self.dtype).to(self.device)

    def _smooth(self, lv: dict, b, x=None):
        return chebyshev(lv["A"], lv["dinv"], b, x, lv["lo"], lv["hi"], lv["degree"])

    def vcycle(self, b, depth: int = 0):
        """One V-cycle on a block ``b`` of shape ``(n, k)`` (the cycle's dtype)."""
        if depth == len(self.levels):
            return self._coarse(b)
        lv = self.levels[depth]
        x = self._smooth(lv, b)
        r = b - lv["A"] @ x
        x += lv["P"] @ self.vcycle(lv["R"] @ r, depth + 1)
        return self._smooth(lv, b, x)

    def precondition(self, r):
        return self.vcycle(r.to(self.dtype)).to(r.dtype)

    def pcg(self, b: np.ndarray, x0: np.ndarray | None, tol: float, maxiter: int,
            flexible: bool = False) -> tuple[np.ndarray, int, bool]:
        """Block PCG on ``A x = b`` (``b`` of shape ``(n, k)``); returns ``x``, the iterations of the slowest column,
        and whether every column converged. ``flexible``: the Polak-Ribiere coefficient
        (:func:`fem.solve.refine.block_pcg`)."""
        torch = _torch()
        A = self.fine
        B = torch.from_numpy(np.ascontiguousarray(b, dtype=np.float64)).to(self.device)
        X = torch.zeros_like(B) if x0 is None else torch.from_numpy(np.array(x0, dtype=np.float64)).to(self.device)
        R = B - A @ X if x0 is not None else B.clone()
        target = tol * torch.where(B.norm(dim=0) > 0, B.norm(dim=0), torch.ones(B.shape[1], dtype=B.dtype,
                                                                              device=self.device))
        active = R.norm(dim=0) > target
        if not bool(active.any()):
            return X.cpu().numpy(), 0, True
        Z = self.precondition(R)
        P = Z.clone()
        rz = (R * Z).sum(dim=0)
        restart = torch.zeros_like(active)
        for it in range(1, maxiter + 1):
            AP = A @ P
            alpha = torch.where(active, rz / (P * AP).sum(dim=0), torch.zeros_like(rz))
            X += alpha * P
            R -= alpha * AP
            done = active & (R.norm(dim=0) <= target)
            if bool(done.any()):
                true = B - A @ X
                small = true.norm(dim=0) <= target
                active &= ~(done & small)
                redo = done & ~small
                R[:, redo] = true[:, redo]
                restart |= redo
            if not bool(active.any()):
                return X.cpu().numpy(), it, True
            Z_old = Z
            Z = self.precondition(R)
            rz_new = (R * Z).sum(dim=0)
            numerator = (R * (Z - Z_old)).sum(dim=0) if flexible else rz_new
            beta = torch.where(active & ~restart, numerator / rz, torch.zeros_like(rz))
            P = Z + beta * P
            rz = torch.where(active, rz_new, rz)
            restart = torch.zeros_like(active)
        return X.cpu().numpy(), maxiter, False
