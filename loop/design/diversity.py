"""How different the designs of a set are: mean pairwise distances.

For designs ``a`` and ``b`` on the same grid of ``N`` elements, with material
maps ``m`` (0 void, ``k`` material ``k``, after the 0.5 threshold) and
filtered topology fields ``r1``:

* Hamming distance: the fraction of elements whose material differs,
  ``H = #{e : m_a(e) != m_b(e)} / N`` (void counts as a material);
* Jaccard distance of the solid materials: with ``A_k = {e : m_a(e) = k}``,
  ``J = 1 - sum_k |A_k & B_k| / sum_k |A_k | B_k|`` over ``k >= 1`` (void
  ignored, so a mostly void domain does not dilute it; 0 when neither design
  has any solid);
* RMS distance of the topology fields, ``R = sqrt(mean((r1_a - r1_b)^2))``,
  which also sees grey differences that the threshold hides.

The diversity of a set is the mean of each distance over all
``n (n - 1) / 2`` pairs; identical designs give 0 for all three, and a set of
fewer than two designs has no diversity (None).
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import asdict, dataclass
from itertools import combinations

import numpy as np

from loop.errors import LoopError

__all__ = ["Diversity", "hamming", "jaccard", "rms", "set_diversity"]


def _pair(a: np.ndarray, b: np.ndarray, what: str) -> tuple[np.ndarray, np.ndarray]:
    a, b = np.asarray(a), np.asarray(b)
    if a.shape != b.shape:
        raise LoopError(f"{what} of different shapes cannot be compared: {a.shape} vs {b.shape}")
    return a, b


def hamming(a: np.ndarray, b: np.ndarray) -> float:
    """Fraction of elements whose material index differs (void included)."""
    a, b = _pair(a, b, "material maps")
    return float(np.mean(a != b))


def jaccard(a: np.ndarray, b: np.ndarray) -> float:
    """Jaccard distance of the solid materials, ``1 - sum_k |A_k & B_k| / sum_k |A_k | B_k|``."""
    a, b = _pair(a, b, "material maps")
    solid = (a > 0) | (b > 0)
    union = int(np.count_nonzero(solid))
    if union == 0:
        return 0.0
    same = int(np.count_nonzero(solid & (a == b)))  # same solid material in both
    # sum_k |A_k | B_k| counts an element of the solid union twice where both sides are solid
    # but differ (it lies in two of the unions), once otherwise
    both_solid_differ = int(np.count_nonzero((a > 0) & (b > 0) & (a != b)))
    return 1.0 - same / (union + both_solid_differ)


def rms(a: np.ndarray, b: np.ndarray) -> float:
    """Root-mean-square difference of two fields."""
    a, b = _pair(a, b, "fields")
    return float(np.sqrt(np.mean((np.asarray(a, float) - np.asarray(b, float)) ** 2)))


@dataclass(frozen=True)
class Diversity:
    """Mean pairwise distances over a set (None for fewer than two designs).

    Attributes
    ----------
    n_designs : int
        Designs compared.
    hamming : float or None
        Mean Hamming distance of the material maps (fraction of elements).
    jaccard : float or None
        Mean Jaccard distance of the solid materials, in [0, 1].
    r1_rms : float or None
        Mean RMS distance of the filtered topology fields ``r1``.
    """

    n_designs: int
    hamming: float | None
    jaccard: float | None
    r1_rms: float | None

    def as_dict(self) -> dict:
        return asdict(self)


def set_diversity(material_maps: Sequence[np.ndarray], r1_fields: Sequence[np.ndarray] | None = None) -> Diversity:
    """Mean pairwise distances of a set of designs.

    Parameters
    ----------
    material_maps : sequence of ndarray of int
        One material map per design, all of one shape.
    r1_fields : sequence of ndarray, optional
        The designs' filtered topology fields, same order; ``r1_rms`` is None without them.
    """
    maps = [np.asarray(m) for m in material_maps]
    if r1_fields is not None and len(r1_fields) != len(maps):
        raise LoopError(f"{len(maps)} material maps but {len(r1_fields)} r1 fields; give one of each per design")
    pairs = list(combinations(range(len(maps)), 2))
    if not pairs:
        return Diversity(len(maps), None, None, None)
    h = float(np.mean([hamming(maps[i], maps[j]) for i, j in pairs]))
    jd = float(np.mean([jaccard(maps[i], maps[j]) for i, j in pairs]))
    r = None if r1_fields is None else float(np.mean([rms(r1_fields[i], r1_fields[j]) for i, j in pairs]))
    return Diversity(len(maps), h, jd, r)
