"""The R^2 ceilings of experiments/surrogate/ceilings.py on synthetic grasps with a known structure."""

from __future__ import annotations

import importlib.util
from pathlib import Path

import pytest

from surrogate.synthetic import synthetic_dataset

SCRIPT = Path(__file__).resolve().parents[2] / "experiments" / "surrogate" / "ceilings.py"


def _ceilings():
    spec = importlib.util.spec_from_file_location("ceilings", SCRIPT)
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    return module.ceilings


def test_noise_free_repeats_reach_one_and_coarser_groupings_explain_less():
    exact = _ceilings()(synthetic_dataset(n_designs=12, seed=3, law="easy", noise_N=0.0, repeats=2))
    c = exact["r2_ceiling"]
    assert c["repeat_noise"] == pytest.approx(1.0, abs=1e-12)
    assert c["design"] <= c["design_object"] + 1e-12 <= 1.0 + 1e-12
    noisy = _ceilings()(synthetic_dataset(n_designs=12, seed=3, law="easy", noise_N=0.5, repeats=2))
    assert noisy["r2_ceiling"]["repeat_noise"] < 0.999 and noisy["grasps"] == exact["grasps"]
