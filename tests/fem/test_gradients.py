"""Adjoint gradients against central finite differences (docs/method.md, section 8)."""

from __future__ import annotations

import numpy as np
import pytest

from fem.analysis import Model
from fem.scene import scene_from_dict
from tests.fem.scenes import small_gripper

FUNCS = {
    "strain_energy": lambda ev: ev.strain_energy_mJ,
    "output_displacement": lambda ev: ev.output_displacement_mm,
    "energy_loss": lambda ev: ev.energy_loss,
    "volume": lambda ev: ev.volume_fractions.sum(),
}


def _check(model: Model, x: np.ndarray, rng: np.random.Generator, n_probe: int = 6, h: float = 1e-5,
           solve_tol: float = 0.0) -> None:
    """Adjoint against central differences, relative to the largest gradient entry of each material.

    A difference quotient carries ``noise = max(solve_tol, eps) * |f| / h`` of its own: rounding, and for an
    iterative solver of relative tolerance ``solve_tol`` the two perturbed solutions' differing errors. The
    check is ``|FD - adjoint| <= 1e-5 * max|grad| + 10 * noise``, so a gradient that is exactly zero (EL's with
    respect to a selector variable) is compared with that noise and not with 0.
    """
    ev = model.evaluate(x)
    assert ev.converged, ev.reason
    for name, value in FUNCS.items():
        grad = ev.gradients[name]
        noise = max(solve_tol, np.finfo(float).eps) * abs(value(ev)) / h
        # probe the largest-magnitude entries and a few random ones, per material
        for k in range(model.m):
            idx = np.concatenate([np.argsort(-np.abs(grad[k]))[:n_probe // 2],
                                  rng.choice(x.shape[1], n_probe // 2, replace=False)])
            for e in idx:
                xp, xm = x.copy(), x.copy()
                xp[k, e] += h
                xm[k, e] -= h
                fd = (value(model.evaluate(xp, gradients=())) - value(model.evaluate(xm, gradients=()))) / (2 * h)
                scale = np.abs(grad[k]).max()
                err = abs(fd - grad[k, e])
                assert err <= 1e-5 * scale + 10 * noise, \
                    f"{name} d/dx[{k},{e}]: adjoint {grad[k, e]:.6e} vs FD {fd:.6e} (abs {err:.1e}, scale {scale:.1e})"


@pytest.mark.parametrize("dim", [2, 3])
@pytest.mark.parametrize("n_materials", [1, 3])
def test_gradients_darcy(dim: int, n_materials: int) -> None:
    rng = np.random.default_rng(10 * dim + n_materials)
    model = Model(scene_from_dict(small_gripper(dim, n_materials)))
    x = rng.uniform(0.2, 0.9, size=(n_materials, model.grid.n_elements))
    _check(model, x, rng)


def test_gradients_without_darcy_point_load() -> None:
    rng = np.random.default_rng(3)
    model = Model(scene_from_dict(small_gripper(3, 2, darcy=False)))
    x = rng.uniform(0.2, 0.9, size=(2, model.grid.n_elements))
    _check(model, x, rng)


def test_dropping_the_load_term_gives_wrong_gradients() -> None:
    """The design-dependent load term matters: without it the SE gradient is visibly wrong."""
    rng = np.random.default_rng(4)
    model = Model(scene_from_dict(small_gripper(3, 1)))
    x = rng.uniform(0.2, 0.9, size=(1, model.grid.n_elements))
    ev = model.evaluate(x)
    g = model.grid
    ue = ev.u[g.element_dofs]
    _, de = model.interp.modulus_and_gradient(ev.r)
    elastic_only = model.filter.apply_transpose(
        -de * np.einsum("ij,ij->i", ue @ model.elements.stiffness, ue)[None, :])
    full = ev.gradients["strain_energy"]
    assert np.abs(full - elastic_only).max() > 1e-2 * np.abs(full).max()
