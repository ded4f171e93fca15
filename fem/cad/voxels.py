"""From design variables to one occupancy grid per material.

With the multi-material cascade of docs/method.md, section 2 (variables
``r_1 .. r_m``; ``r_1`` solid/void, ``r_2 ..`` select the material), the
interpolated modulus is ``E_k`` where ``r_1 = .. = r_k = 1`` and
``r_{k+1} = 0``. Thresholding each variable, ``b_n = r_n > threshold``, gives::

    occupancy_k = b_1 & b_2 & ... & b_k & ~b_{k+1}     (b_{m+1} = False)

so every element holds at most one material and the union is ``b_1``.
"""

from __future__ import annotations

from collections.abc import Sequence

import numpy as np

from fem.errors import FemError

__all__ = ["material_occupancy"]


def material_occupancy(variables: Sequence[np.ndarray], threshold: float = 0.5) -> list[np.ndarray]:
    """Boolean occupancy of each material from cascaded variables.

    Parameters
    ----------
    variables : sequence of ndarray
        ``r_1 .. r_m``, all of the grid's shape, values in [0, 1].
    threshold : float
        ``b_n = r_n > threshold`` (the paper uses 0.5).

    Returns
    -------
    list of ndarray of bool
        ``occupancy_k`` for ``k = 1 .. m``, pairwise disjoint.
    """
    if len(variables) == 0:
        raise FemError("variables is empty; give one array per material variable")
    arrays = [np.asarray(v, dtype=float) for v in variables]
    if any(a.shape != arrays[0].shape for a in arrays):
        raise FemError(f"material variables differ in shape: {[a.shape for a in arrays]}")
    if not 0.0 <= threshold < 1.0:
        raise FemError(f"threshold must lie in [0, 1), got {threshold}")
    b = [a > threshold for a in arrays]
    out = []
    prefix = np.ones(arrays[0].shape, dtype=bool)
    for n in range(len(b)):
        prefix = prefix & b[n]
        nxt = b[n + 1] if n + 1 < len(b) else np.zeros_like(prefix)
        out.append(prefix & ~nxt)
    return out
