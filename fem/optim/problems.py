r"""Problems with known structure for the optimisers, shared by their tests and benchmarks.

:func:`compliance_like` has the scaling of density-based topology
optimisation without an analysis: a separable compliance-like objective

.. math::

    f_0(x) = \frac1n \sum_j \frac{w_j}{10^{-3} + x_j^3}, \qquad 0 \le x \le 1,

under three linear "volume" constraints :math:`f_i(x) = a_i^\top x - V_i \le 0`
(weighted means of :math:`x` against 0.4, 0.45 and 0.42): functions O(1),
sensitivities O(1/n), and the first constraint active at the optimum.
"""

from __future__ import annotations

import numpy as np

__all__ = ["compliance_like"]


def compliance_like(n: int, seed: int = 0) -> tuple[np.ndarray, tuple[float, np.ndarray, np.ndarray, np.ndarray]]:
    """A point of the compliance-like problem with ``n`` variables and its values there.

    Parameters
    ----------
    n : int
        Number of variables.
    seed : int, optional
        Seed of the weights :math:`w_j \\sim U(0.1, 2)`, the third constraint's weights and the point
        :math:`x_j \\sim U(0.3, 0.5)`.

    Returns
    -------
    x : ndarray, shape (n,)
        The point.
    values : tuple
        ``(f0, df0dx, fval, dfdx)`` at ``x``, as :meth:`fem.optim.mma.MMA.step` takes them
        (``dfdx`` of shape ``(3, n)``).
    """
    rng = np.random.default_rng(seed)
    w = rng.uniform(0.1, 2.0, n)
    x = rng.uniform(0.3, 0.5, n)
    e = 1e-3 + x**3
    weights = np.vstack([np.ones(n), (np.arange(n) < n // 2) * 2.0, rng.uniform(0.0, 2.0, n)]) / n
    fval = weights @ x - np.array([0.4, 0.45, 0.42])
    return x, (float(np.mean(w / e)), -3.0 * w * x**2 / e**2 / n, fval, weights)
