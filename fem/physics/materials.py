"""Printable elastomer blends and the cascading multi-material SIMP law.

The library holds the paper's Table 2 blends (Stratasys Agilus30 / Vero
mixes, fitted linear moduli). The interpolation is the paper's eq. 1-3
and 10 for ``m`` materials with filtered variables ``r_1 .. r_m`` in [0, 1]:

.. math::

    E(r) = (1 - r_1^p) E_{min} + r_1^p M_2, \\qquad
    M_k = (1 - r_k^p) E_{k-1} + r_k^p M_{k+1}, \\qquad M_{m+1} = E_m

``r_1`` is topology (void or solid) and ``r_k`` (k >= 2) switches a solid
element from material ``k-1`` to material ``k``. Its derivatives follow from
the recursion: with ``a_k = 1 - r_k^p`` and ``b_k = r_k^p``,
``dE/dr_k = p r_k^{p-1} (M_{k+1} - E_{k-1}) * prod_{j<k} b_j`` (with
``E_0 = E_min``). One material reduces to ``E = E_min + r^p (E_1 - E_min)``
and takes a plain path with no cascade cost.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from fem.errors import FemError


@dataclass(frozen=True)
class Material:
    """An isotropic linear-elastic blend.

    Parameters
    ----------
    name : str
        Library name (e.g. ``"A-30"``).
    youngs_modulus_MPa : float
        Fitted linear modulus.
    tensile_strength_MPa : float or None
        Ultimate tensile strength.
    elongation_at_break_percent : float or None
        Elongation at break.
    """

    name: str
    youngs_modulus_MPa: float
    tensile_strength_MPa: float | None = None
    elongation_at_break_percent: float | None = None


#: The paper's Table 2 (moduli fitted to tensile tests) and the other blends (docs/method.md, section 2).
LIBRARY: dict[str, Material] = {
    m.name: m
    for m in (
        Material("A-30", 0.46, 1.42, 304.0),
        Material("A-40", 0.50),
        Material("A-50", 0.60),
        Material("A-60", 0.90),
        Material("A-70", 1.39),
        Material("A-85", 11.51, 4.78, 104.0),
        Material("A-95", 39.98, 9.76, 86.0),
    )
}


def material(name: str) -> Material:
    """Look up a blend of :data:`LIBRARY` by name."""
    try:
        return LIBRARY[name]
    except KeyError:
        raise FemError(f"unknown material {name!r}; the library has {sorted(LIBRARY)}") from None


@dataclass(frozen=True)
class SimpInterpolation:
    """Cascading SIMP modulus of ``m`` materials.

    Parameters
    ----------
    moduli : tuple of float
        ``E_1 .. E_m`` in MPa, in cascade order (the topology variable selects
        ``E_1``; each further variable switches to the next).
    emin : float
        Modulus of void (MPa), ``0 < emin``.
    penalty : float
        SIMP exponent ``p >= 1``.
    """

    moduli: tuple[float, ...]
    emin: float
    penalty: float = 3.0

    def __post_init__(self) -> None:
        if len(self.moduli) < 1:
            raise FemError("materials: at least one material is needed")
        if any(not np.isfinite(e) or e <= 0 for e in self.moduli):
            raise FemError(f"materials: moduli must be positive, got {list(self.moduli)}")
        if not (np.isfinite(self.emin) and self.emin > 0):
            raise FemError(f"elasticity.emin must be positive (it keeps K invertible), got {self.emin}")
        if self.emin >= min(self.moduli):
            raise FemError(
                f"elasticity.emin = {self.emin} MPa must be below the softest modulus {min(self.moduli)} MPa"
            )
        if not (np.isfinite(self.penalty) and self.penalty >= 1):
            raise FemError(f"elasticity.penalty must be >= 1, got {self.penalty}")

    @property
    def n_materials(self) -> int:
        return len(self.moduli)

    def modulus(self, r: np.ndarray) -> np.ndarray:
        """Element modulus ``E(r)``; ``r`` has shape ``(m, nel)``."""
        return self.modulus_and_gradient(r, gradient=False)[0]

    def modulus_and_gradient(self, r: np.ndarray, gradient: bool = True) -> tuple[np.ndarray, np.ndarray | None]:
        """Modulus and its derivative with respect to each variable.

        Parameters
        ----------
        r : array, shape (m, nel)
            Filtered variables in [0, 1].

        Returns
        -------
        E : array, shape (nel,)
        dE : array, shape (m, nel), or None when ``gradient`` is False
            ``dE[k] = dE / dr_k``.
        """
        r = np.asarray(r, dtype=float)
        m = self.n_materials
        if r.ndim != 2 or r.shape[0] != m:
            raise FemError(f"design needs {m} variable field(s), got an array of shape {r.shape}")
        p = self.penalty
        if m == 1:
            rp = r[0] ** p
            e = self.emin + rp * (self.moduli[0] - self.emin)
            de = p * r[0] ** (p - 1.0) * (self.moduli[0] - self.emin) if gradient else None
            return e, (de[None, :] if gradient else None)
        # Cascade from the inside out: M_{m+1} = E_m, M_k = E_{k-1} + b_k (M_{k+1} - E_{k-1}).
        lower = (self.emin,) + self.moduli[:-1]  # E_{k-1} for k = 1..m
        b = r**p
        inner = np.empty((m + 1, r.shape[1]))
        inner[m] = self.moduli[-1]
        for k in range(m - 1, -1, -1):
            inner[k] = lower[k] + b[k] * (inner[k + 1] - lower[k])
        if not gradient:
            return inner[0], None
        de = np.empty_like(r)
        prefix = np.ones(r.shape[1])
        for k in range(m):
            de[k] = prefix * p * r[k] ** (p - 1.0) * (inner[k + 1] - lower[k])
            prefix = prefix * b[k]
        return inner[0], de
