"""A resumed optimisation ends bit for bit where the uninterrupted one does, with the shipped solver settings.

The shipped scenes solve elasticity with ``solver = "direct"``, whose default precision 'auto' factors in
float32 and refines by PCG warm-started from the previous displacement: the checkpoint must carry that warm
start and the solver's precision state, or the resumed run drifts at round-off from the first solve on.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

from fem.optim.optimize import Settings, optimize
from fem.scene import scene_from_dict
from fem.solve import pardiso
from tests.fem.scenes import small_gripper

pytestmark = pytest.mark.skipif(not pardiso.available(), reason="precision 'auto' is PARDISO's (MKL, x86_64)")


def _settings(max_iter: int) -> Settings:
    return Settings(cost="lin", n=2.0, max_iter=max_iter, checkpoint_every=3, change_tol=1e-12, stall_window=1000,
                    cost_tol=1e-12)


def test_a_run_resumed_at_its_checkpoint_ends_with_the_uninterrupted_design(tmp_path: Path) -> None:
    data = small_gripper(3, 2, shape=[6, 4, 8])
    data["elasticity"]["solver"] = data["darcy"]["solver"] = "direct"  # as shipped: precision 'auto'
    scene = scene_from_dict(data)
    whole = optimize(scene, scene.uniform_design(), _settings(12), out_dir=tmp_path / "whole", progress=False)
    first = optimize(scene, scene.uniform_design(), _settings(6), out_dir=tmp_path / "split", progress=False)
    assert first.iterations == 6
    scene = scene_from_dict(data)  # a new process: new model, new solvers
    resumed = optimize(scene, scene.uniform_design(), _settings(12), out_dir=tmp_path / "split", progress=False)
    assert whole.iterations == resumed.iterations == 12
    assert any(s["method"].endswith(":single") and s["iterations"] > 0 for s in whole.evaluation.solves)
    np.testing.assert_array_equal(resumed.x, whole.x)
    assert [h["cost"] for h in resumed.history] == [h["cost"] for h in whole.history]


@pytest.mark.parametrize("engine", ["scipy", "torch"])
def test_a_multigrid_run_resumes_bit_for_bit(tmp_path: Path, engine: str) -> None:
    """The multigrid CG depends on its warm starts (displacement and output adjoint, both in the checkpoint) and
    on nothing else it keeps between matrices (reuse 'never', smoother intervals from a fixed seed)."""
    if engine == "torch":
        pytest.importorskip("torch")
    data = small_gripper(3, 2, shape=[6, 4, 8])
    data["elasticity"]["solver"] = ["mg", {"coarse_max": 60, "engine": engine, "device": "cpu"}]
    scene = scene_from_dict(data)
    whole = optimize(scene, scene.uniform_design(), _settings(9), out_dir=tmp_path / "whole", progress=False)
    first = optimize(scene, scene.uniform_design(), _settings(6), out_dir=tmp_path / "split", progress=False)
    assert first.iterations == 6
    scene = scene_from_dict(data)
    resumed = optimize(scene, scene.uniform_design(), _settings(9), out_dir=tmp_path / "split", progress=False)
    assert whole.iterations == resumed.iterations == 9
    assert any(s["method"].startswith("mg:") and s["iterations"] > 0 for s in whole.evaluation.solves)
    np.testing.assert_array_equal(resumed.x, whole.x)
    assert [h["cost"] for h in resumed.history] == [h["cost"] for h in whole.history]
