"""The analysis: fast path equals the naive path, solver backends agree, linear scaling, diagnostics."""

from __future__ import annotations

import copy

import numpy as np
import pytest

from fem.analysis import Model
from fem.errors import FemError
from fem.scene import scene_from_dict
from tests.fem.scenes import small_gripper


@pytest.fixture(scope="module")
def scene():
    return scene_from_dict(small_gripper(3, 3, shape=[5, 4, 8]))


@pytest.fixture(scope="module")
def design(scene):
    return np.random.default_rng(0).uniform(0.1, 1.0, size=(3, scene.grid.n_elements))


DOUBLE = ("direct", {"precision": "double"})


def test_naive_path_gives_the_same_analysis(scene, design) -> None:
    fast = Model(scene, elastic_solver=DOUBLE, pressure_solver=DOUBLE).evaluate(design)
    slow = Model(scene, naive=True, elastic_solver=DOUBLE, pressure_solver=DOUBLE).evaluate(design)
    assert fast.strain_energy_mJ == pytest.approx(slow.strain_energy_mJ, rel=1e-10)
    assert fast.output_displacement_mm == pytest.approx(slow.output_displacement_mm, rel=1e-10)
    for name, g in fast.gradients.items():
        np.testing.assert_allclose(g, slow.gradients[name], rtol=1e-8, atol=1e-12 * np.abs(g).max())


def test_amg_and_direct_agree(scene, design) -> None:
    direct = Model(scene).evaluate(design)
    amg = Model(scene, elastic_solver=("amg", {"tol": 1e-10})).evaluate(design)
    assert amg.converged, amg.reason
    assert amg.strain_energy_mJ == pytest.approx(direct.strain_energy_mJ, rel=1e-7)
    np.testing.assert_allclose(amg.gradients["output_displacement"], direct.gradients["output_displacement"],
                               rtol=1e-5, atol=1e-7 * np.abs(direct.gradients["output_displacement"]).max())
    assert any(s["method"] == "amg" and s["iterations"] > 0 for s in amg.solves)


def test_single_precision_factor_refined_to_double_accuracy(scene, design) -> None:
    double = Model(scene, elastic_solver=DOUBLE, pressure_solver=DOUBLE).evaluate(design)
    single = Model(scene, elastic_solver=("direct", {"precision": "single", "refine_tol": 1e-12}),
                   pressure_solver=("direct", {"precision": "single", "refine_tol": 1e-12})).evaluate(design)
    assert single.converged, single.reason
    assert any(s["method"].endswith(":single") and s["iterations"] >= 1 for s in single.solves)
    assert single.strain_energy_mJ == pytest.approx(double.strain_energy_mJ, rel=1e-9)
    g, h = single.gradients["output_displacement"], double.gradients["output_displacement"]
    np.testing.assert_allclose(g, h, rtol=1e-6, atol=1e-9 * np.abs(h).max())


def test_a_solve_that_misses_its_tolerance_is_reported(scene, design) -> None:
    ev = Model(scene, elastic_solver=("amg", {"tol": 1e-12, "maxiter": 2, "max_coarse": 10})).evaluate(design)
    assert not ev.converged
    assert "above tolerance" in ev.reason


def test_results_scale_exactly_with_the_pressure() -> None:
    values = {}
    for scale in (1.0, 1e3):
        d = copy.deepcopy(small_gripper(3, 1))
        d["pressure"][1]["value_MPa"] *= scale
        m = Model(scene_from_dict(d))
        values[scale] = m.evaluate(m.scene.uniform_design())
    a, b = values[1.0], values[1e3]
    assert b.output_displacement_mm == pytest.approx(1e3 * a.output_displacement_mm, rel=1e-9)
    assert b.strain_energy_mJ == pytest.approx(1e6 * a.strain_energy_mJ, rel=1e-9)
    assert b.energy_loss == pytest.approx(1e6 * a.energy_loss, rel=1e-9)


def test_vacuum_closes_the_gripper_and_loses_energy() -> None:
    m = Model(scene_from_dict(small_gripper(3, 3)))
    ev = m.evaluate(m.scene.uniform_design())
    assert ev.strain_energy_mJ > 0 and ev.energy_loss > 0
    assert np.all(ev.p <= 1e-18) and ev.p.min() == pytest.approx(-1.5e-4)


def test_bad_designs_fail_before_any_solve(scene) -> None:
    m = Model(scene)
    with pytest.raises(FemError, match="shape"):
        m.evaluate(np.full((2, scene.grid.n_elements), 0.5))
    with pytest.raises(FemError, match=r"\[0, 1\]"):
        m.evaluate(np.full((3, scene.grid.n_elements), 1.5))
    with pytest.raises(FemError, match="finite"):
        m.evaluate(np.full((3, scene.grid.n_elements), np.nan))
    with pytest.raises(FemError, match="unknown gradient"):
        m.evaluate(scene.uniform_design(), gradients=("compliance",))


def test_output_spring_resists_the_output_and_keeps_gradients_exact() -> None:
    d = copy.deepcopy(small_gripper(3, 2))
    free = Model(scene_from_dict(d))
    d["output"]["spring_N_per_mm"] = 1e-3
    sprung_scene = scene_from_dict(d)
    fast, slow = Model(sprung_scene), Model(sprung_scene, naive=True)
    x = np.random.default_rng(5).uniform(0.2, 0.9, size=(2, free.grid.n_elements))
    a, b, c = free.evaluate(x), fast.evaluate(x), slow.evaluate(x)
    assert abs(b.output_displacement_mm) < abs(a.output_displacement_mm)
    assert b.output_displacement_mm == pytest.approx(c.output_displacement_mm, rel=1e-9)
    np.testing.assert_allclose(b.gradients["output_displacement"], c.gradients["output_displacement"], rtol=1e-7,
                               atol=1e-10 * np.abs(c.gradients["output_displacement"]).max())
    # central difference of D through the sprung model
    k, e, h = 0, int(np.argmax(np.abs(b.gradients["output_displacement"][0]))), 1e-5
    xp, xm = x.copy(), x.copy()
    xp[k, e] += h
    xm[k, e] -= h
    fd = (fast.evaluate(xp, gradients=()).output_displacement_mm
          - fast.evaluate(xm, gradients=()).output_displacement_mm) / (2 * h)
    assert fd == pytest.approx(b.gradients["output_displacement"][k, e], rel=1e-5)


def test_auto_precision_keeps_serving_the_current_matrix_after_deciding_to_switch() -> None:
    import scipy.sparse as sp

    from fem.solve import make_solver

    n = 200
    A = sp.diags([-np.ones(n - 1), 2.0 * np.ones(n) + 1e-3, -np.ones(n - 1)], [-1, 0, 1], format="csr")
    solver = make_solver(("direct", {"precision": "auto", "max_refine": 1}))
    if not solver.name.endswith(":single"):
        pytest.skip("the auto policy applies to PARDISO only")
    solver.prepare(A)
    b = np.ones(n)
    x1, info1 = solver.solve(b)  # needs refinement: decides to turn to double
    x2, info2 = solver.solve(2 * b)  # the same matrix: still solvable
    assert info1.converged and info2.converged
    np.testing.assert_allclose(x2, 2 * x1, rtol=1e-6)
    solver.prepare(A)
    x3, info3 = solver.solve(b)
    assert solver.name == "direct:pardiso" and info3.iterations == 0 and info3.converged


@pytest.mark.parametrize("precision", ["double", "single"])
def test_a_slightly_inexact_factor_is_polished_to_the_tolerance_and_a_bad_one_still_fails(precision) -> None:
    import scipy.sparse as sp

    from fem.solve import make_solver

    n = 300
    A = sp.diags([-np.ones(n - 1), 2.0 * np.ones(n) + 1e-2, -np.ones(n - 1)], [-1, 0, 1], format="csr")
    b = np.random.default_rng(1).standard_normal(n)
    exact = np.linalg.solve(A.toarray(), b)
    results = {}
    for polish, rel in ((0, 1e-6), (3, 1e-6), (3, 0.9)):
        solver = make_solver(("direct", {"precision": precision, "polish": polish, "refine_tol": 1e-3}))
        solver.prepare((A + rel * sp.diags(A.diagonal())).tocsr())  # the factor of a perturbed matrix ...
        solver.A = A  # ... serving the true one, as a sound but inexact factor would
        results[polish, rel] = solver.solve(b)
    rough, info = results[0, 1e-6]
    assert not info.converged and "backward error" in info.reason
    x, info = results[3, 1e-6]
    assert info.converged and info.iterations >= 1
    error = np.abs(x - exact).max() / np.abs(exact).max()
    assert error < 1e-7 and error < 1e-3 * np.abs(rough - exact).max() / np.abs(exact).max()
    x, info = results[3, 0.9]  # a factor of a matrix twice as stiff on the diagonal: polishing cannot rescue it
    assert not info.converged and "backward error" in info.reason


def test_polish_must_be_a_non_negative_integer() -> None:
    from fem.solve import make_solver

    with pytest.raises(FemError, match="polish must be a non-negative integer"):
        make_solver(("direct", {"polish": -1}))


def test_block_pcg_stops_on_the_true_residual_not_the_drifted_recursive_one() -> None:
    """A float32 Cholesky as preconditioner on a badly conditioned SPD matrix (condition 1e6).

    At tol 1e-12 the recursive residual reaches the tolerance while the true residual stalls at
    about 1.5e-11 (the attainable accuracy): PCG must say so rather than report convergence.
    """
    import scipy.linalg as sl
    import scipy.sparse as sp

    from fem.solve.refine import block_pcg

    rng = np.random.default_rng(0)
    n = 200
    q, _ = np.linalg.qr(rng.standard_normal((n, n)))
    a = (q * np.logspace(-6, 0, n)) @ q.T
    a = (a + a.T) / 2
    chol = np.linalg.cholesky(a).astype(np.float32)

    def m(r):
        y = sl.solve_triangular(chol, r.astype(np.float32), lower=True)
        return sl.solve_triangular(chol.T, y, lower=False).astype(np.float64)

    b = rng.standard_normal((n, 2))
    for tol in (1e-12, 1e-9):
        x, _, ok = block_pcg(sp.csr_matrix(a), b, m, tol, 200)
        true = np.linalg.norm(b - a @ x, axis=0) / np.linalg.norm(b, axis=0)
        if ok:
            assert true.max() <= tol
        else:
            assert tol == 1e-12 and true.max() < 1e-10  # the floor, honestly reported as missed
    x, _, ok = block_pcg(sp.csr_matrix(a), b, m, 1e-9, 200)
    assert ok


def test_auto_precision_tries_the_float32_factor_again_after_retry_single_matrices() -> None:
    import scipy.sparse as sp

    from fem.solve import make_solver

    n = 200
    hard = sp.diags([-np.ones(n - 1), 2.0 * np.ones(n) + 1e-3, -np.ones(n - 1)], [-1, 0, 1], format="csr")
    easy = sp.diags([np.full(n, 2.0)], [0], format="csr")
    solver = make_solver(("direct", {"precision": "auto", "max_refine": 1, "retry_single": 2}))
    if not solver.name.endswith(":single"):
        pytest.skip("the auto policy applies to PARDISO only")
    names = []
    for A in (hard, easy, easy, easy, hard, easy):
        solver.prepare(A)
        x, info = solver.solve(np.ones(n))
        assert info.converged, info.reason
        np.testing.assert_allclose(A @ x, np.ones(n), rtol=1e-8)
        names.append(solver.name.endswith(":single"))
    # hard needs refinement (double next), two matrices in double, then single again; and so on
    assert names == [True, False, False, True, True, False]
    with pytest.raises(FemError, match="retry_single must be a non-negative integer"):
        make_solver(("direct", {"retry_single": -1}))


def test_the_output_spring_share_of_se_is_reported_apart() -> None:
    d = copy.deepcopy(small_gripper(3, 1))
    d["output"]["spring_N_per_mm"] = 0.01
    model = Model(scene_from_dict(d))
    ev = model.evaluate(model.scene.uniform_design(), gradients=())
    nodes = model.scene.output.where.nodes(model.grid)
    along = ev.u[3 * nodes]  # the output direction is x
    assert ev.spring_energy_mJ == pytest.approx(0.01 / nodes.size * float(np.sum(along ** 2)), rel=1e-12)
    assert 0 < ev.spring_energy_mJ < ev.strain_energy_mJ
    assert ev.structural_strain_energy_mJ == pytest.approx(ev.strain_energy_mJ - ev.spring_energy_mJ, rel=1e-14)
    summary = ev.summary()
    assert summary["spring_energy_mJ"] == ev.spring_energy_mJ
    assert summary["structural_strain_energy_mJ"] == ev.structural_strain_energy_mJ
    without = Model(scene_from_dict(small_gripper(3, 1))).evaluate(model.scene.uniform_design(), gradients=())
    assert without.spring_energy_mJ == 0.0 and without.structural_strain_energy_mJ == without.strain_energy_mJ


def test_energy_loss_in_watts_is_the_value_of_the_same_problem_in_pascal_and_metre() -> None:
    """The scene rewritten with pressures in Pa and lengths in m (the same numbers fed to the same model) gives
    ``p^T A p`` in W; it equals ``energy_loss_W`` of the scene in MPa and mm."""
    mm = small_gripper(3, 1)
    si = copy.deepcopy(mm)
    si["grid"]["element_size_mm"] = mm["grid"]["element_size_mm"] * 1e-3
    si["filter"]["radius_mm"] = mm["filter"]["radius_mm"] * 1e-3
    for cond in si["pressure"]:
        cond["value_MPa"] = cond["value_MPa"] * 1e6
    a, b = Model(scene_from_dict(mm)), Model(scene_from_dict(si))
    x = np.random.default_rng(4).uniform(0.1, 1.0, size=(1, a.grid.n_elements))
    watts = b.evaluate(x, gradients=()).energy_loss
    ev = a.evaluate(x, gradients=())
    assert ev.energy_loss_W == pytest.approx(watts, rel=1e-9)
    assert ev.energy_loss_W == pytest.approx(1e9 * ev.energy_loss, rel=1e-14)
    assert ev.summary()["energy_loss_W"] == ev.energy_loss_W
