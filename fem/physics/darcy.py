"""The Darcy method: a design-dependent pressure field and its loads.

The pressure ``p`` (nodal, multilinear) solves

.. math::

    -\\nabla\\cdot(K(r)\\nabla p) + D(r)\\, p = 0

with prescribed ``p`` on source and sink nodes and no flux elsewhere
(symmetry planes included). Flow and drainage coefficients of the topology
variable ``r`` go through a smoothed Heaviside ``H``:

.. math::

    H(r) = \\frac{\\tanh(\\beta\\eta) + \\tanh(\\beta(r-\\eta))}
                {\\tanh(\\beta\\eta) + \\tanh(\\beta(1-\\eta))},\\quad
    K = K_v(1 - (1-\\epsilon) H),\\quad
    D = D_s H,\\quad D_s = \\left(\\frac{\\ln r_d}{d_s}\\right)^2 \\epsilon K_v

so void conducts freely and a solid layer of thickness ``d_s`` drops the
pressure to ``r_d`` of its value. Element matrices are
``A_e = K k_p + D k_d``; the load on the structure is ``F = -T p``. The flow
power ``EL = p^T A p`` (the inflow times its pressure) is the energy loss.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import scipy.sparse as sp

from fem.errors import FemError

#: ``EL`` in watts per unit of the model's ``EL``. The model computes ``p^T A p`` with pressures in MPa and
#: lengths in mm and the conductivity ``K_v`` as a number; the paper prints the same quantity in W, which is
#: ``p^T A p`` with pressures in Pa, lengths in m and ``K_v`` read in m^2 / (Pa s) (a flow rate in m^3/s times a
#: pressure in Pa). ``EL = int K |grad p|^2 dV``: the gradient in MPa/mm is 1e-9 of the gradient in Pa/m, its
#: square 1e-18, and the volume in mm^3 is 1e9 of the volume in m^3, so the model's number is 1e-9 of the watts.
ENERGY_LOSS_W_PER_MODEL_UNIT = 1e9


@dataclass(frozen=True)
class DarcyParameters:
    """Coefficients of the Darcy model.

    Parameters
    ----------
    kv : float
        Flow coefficient of void.
    eps : float
        Ratio of solid to void flow coefficient.
    decay : float
        Pressure ratio ``r_d`` across a solid layer of thickness ``ds_mm``.
    ds_mm : float
        Thickness (mm) over which solid drains the pressure to ``decay``.
    eta, beta : float
        Threshold and steepness of the smoothed Heaviside.
    """

    kv: float = 1.0
    eps: float = 1e-7
    decay: float = 0.1
    ds_mm: float = 2.0
    eta: float = 0.2
    beta: float = 10.0

    def __post_init__(self) -> None:
        checks = {
            "darcy.kv": self.kv > 0,
            "darcy.eps": 0 < self.eps < 1,
            "darcy.decay": 0 < self.decay < 1,
            "darcy.ds_mm": self.ds_mm > 0,
            "darcy.eta": 0 < self.eta < 1,
            "darcy.beta": self.beta > 0,
        }
        for key, ok in checks.items():
            if not ok:
                value = getattr(self, key.split(".")[1])
                raise FemError(f"{key} = {value} is out of range (kv, ds_mm, beta > 0; eps, decay, eta in (0, 1))")

    @property
    def drainage_coefficient(self) -> float:
        """``D_s = (ln r_d / d_s)^2 eps K_v`` (per mm^2)."""
        return (np.log(self.decay) / self.ds_mm) ** 2 * self.eps * self.kv

    def heaviside(self, r: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Smoothed Heaviside ``H(r)`` and ``dH/dr``."""
        b, e = self.beta, self.eta
        den = np.tanh(b * e) + np.tanh(b * (1.0 - e))
        t = np.tanh(b * (r - e))
        return (np.tanh(b * e) + t) / den, b * (1.0 - t**2) / den

    def coefficients(self, r: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
        """Flow ``K``, drainage ``D`` and their derivatives with respect to ``r``."""
        h, dh = self.heaviside(r)
        k = self.kv * (1.0 - (1.0 - self.eps) * h)
        d = self.drainage_coefficient * h
        return k, d, -self.kv * (1.0 - self.eps) * dh, self.drainage_coefficient * dh


def coupling_matrix(element_dofs: np.ndarray, element_nodes: np.ndarray, n_dofs: int, n_nodes: int,
                    te: np.ndarray) -> sp.csr_matrix:
    """Global pressure-to-load coupling ``T = sum_e t_e`` (design independent)."""
    nd, nn = te.shape
    rows = np.repeat(element_dofs, nn, axis=1).ravel()
    cols = np.tile(element_nodes, (1, nd)).ravel()
    vals = np.tile(te.ravel(), element_dofs.shape[0])
    return sp.csr_matrix((vals, (rows, cols)), shape=(n_dofs, n_nodes))


def element_quadratic(values: np.ndarray, left: np.ndarray, right: np.ndarray, ke: np.ndarray) -> np.ndarray:
    """Per-element bilinear forms ``left_e^T (c_e k) right_e`` for nodal fields gathered per element.

    ``left`` and ``right`` have shape ``(nel, nd)``; ``values`` (nel,) scales each.
    """
    return values * np.einsum("ij,ij->i", left @ ke, right)
