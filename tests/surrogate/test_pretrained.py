"""The pretrained surrogate shipped in the package: its card, its size, and `gripforge surrogate predict` without a
registry on a fresh folder."""

from __future__ import annotations

import json
import os
import shutil
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from surrogate.pretrained import SHIPPED, shipped_registry
from surrogate.registry import CARD

ROOT = Path(__file__).resolve().parents[2]
QUICKSTART = ROOT / "experiments" / "campaigns" / "quickstart.toml"
MAX_BYTES = 20 * 2**20


def _strings(value):
    if isinstance(value, dict):
        for v in value.values():
            yield from _strings(v)
    elif isinstance(value, list):
        for v in value:
            yield from _strings(v)
    elif isinstance(value, str):
        yield value


def test_the_shipped_model_loads_and_its_card_says_what_it_is():
    registry = shipped_registry()
    model, card = registry.load()
    assert card["version"] == registry.current() == "v1" and card["kind"] == "deep_ensemble"
    data = card["data"]
    assert len(data["fingerprint"]) == 64 and data["designs"] >= 50 and data["rows"] >= 12 * data["designs"] // 2
    cv = card["metrics"]["cv"]
    assert np.isfinite(cv["r2"]) and 0.0 < cv["coverage"]["90"] <= 1.0
    rank = card["metrics"]["rank"]
    assert -1 <= rank["surrogate_spearman"] <= 1 and set(rank["prior_spearman"]) == {"cost", "closing"}
    assert card["code_version"]["torch"] and card["pairs"]["built_by"] == "experiments/surrogate/make_pairs.py"
    for level in ("screening", "full"):
        key = card["fidelity_pair"][level]
        assert len(key["scene_content_sha256"]) == 64 and "max_iter" in key["settings"]
    # nothing of the machine it was trained on: no absolute path anywhere in the card
    assert not [s for s in _strings(card) if s.startswith("/") or ":\\" in s]


def test_the_shipped_files_are_small_and_weights_only():
    size = sum(p.stat().st_size for p in SHIPPED.rglob("*") if p.is_file() and "__pycache__" not in p.parts)
    assert size <= MAX_BYTES, f"{size / 2**20:.1f} MB shipped; the limit is 20 MB"
    import torch

    state = torch.load(SHIPPED / "v1" / "weights.pt", map_location="cpu", weights_only=True)
    assert state and all(isinstance(v, torch.Tensor) for v in state.values())


def test_the_quickstart_runs_the_levels_the_shipped_model_was_trained_for():
    from loop.campaign.config import load_config
    from loop.campaign.pretrained import fidelity_key

    cfg = load_config(QUICKSTART)
    card = json.loads((SHIPPED / "v1" / CARD).read_text())
    assert cfg.surrogate.init is not None and cfg.surrogate.init.version == "v1"
    assert card["fidelity_pair"] == {"screening": fidelity_key(cfg.screening), "full": fidelity_key(cfg.full)}


def test_the_mean_change_rule_on_is_refused_with_the_fix_that_runs_the_shipped_levels(tmp_path):
    """The shipped model's levels were made before ``mean_change_tol`` existed (the rule off); a quickstart copy that
    leaves it at its default (1e-4) is another level, and the error says how to run the model's."""
    from loop.campaign.config import load_config
    from loop.errors import LoopError

    text = QUICKSTART.read_text()
    assert "mean_change_tol = 0\n" in text
    copy = tmp_path / "quickstart.toml"
    scenes = QUICKSTART.parent.parent / "scenes"
    copy.write_text(text.replace("mean_change_tol = 0\n", "").replace('"../scenes/', f'"{scenes}/'))
    with pytest.raises(LoopError, match=r"mean_change_tol \(None in the model's card, 0\.0001 here\).*set \[optimize\] "
                                        r"mean_change_tol = 0"):
        load_config(copy)


@pytest.fixture(scope="module")
def screening_run(tmp_path_factory):
    """One screening run of the quickstart's level (4 mm, 20 MMA iterations) of a random genome."""
    from experiments.surrogate.make_pairs import genome_params
    from loop.campaign.config import load_config
    from loop.campaign.evaluate import run_design
    from loop.campaign.space import design_from_params

    cfg = load_config(QUICKSTART)
    run_dir = tmp_path_factory.mktemp("runs") / "scr-test"
    outcome = run_design(cfg.screening, design_from_params(genome_params(cfg.space, 7)), run_dir, {"test": True})
    assert outcome.ok
    return run_dir


def _gripforge(cwd: Path, *args: str) -> subprocess.CompletedProcess:
    env = {**os.environ, "PYTHONPATH": str(ROOT), "OMP_NUM_THREADS": "1", "MKL_NUM_THREADS": "1"}
    exe = Path(sys.executable).with_name("gripforge")
    return subprocess.run([str(exe), *args], cwd=cwd, env=env, capture_output=True, text=True, timeout=300)


def test_predict_works_on_a_fresh_folder_with_the_shipped_model(screening_run, tmp_path):
    proc = _gripforge(tmp_path, "surrogate", "predict", str(screening_run), "--objects", "sphere", "--json")
    assert proc.returncode == 0, proc.stderr[-2000:]
    out = json.loads(proc.stdout)
    assert out["version"] == "v1" and out["kind"] == "deep_ensemble"
    (row,) = out["predictions"]
    assert row["object"] == "sphere" and np.isfinite(row["mean_N"]) and row["std_N"] > 0
    assert not (tmp_path / "runs").exists()  # predicting writes no registry


def test_predict_refuses_a_run_of_other_screening_settings_in_one_line(screening_run, tmp_path):
    other = tmp_path / "scr-other"
    shutil.copytree(screening_run, other)
    config = json.loads((other / "config.json").read_text())
    config["settings"]["max_iter"] = 21
    (other / "config.json").write_text(json.dumps(config))
    proc = _gripforge(tmp_path, "surrogate", "predict", str(other))
    assert proc.returncode == 2 and "Traceback" not in proc.stderr
    assert len(proc.stderr.strip().splitlines()) == 1
    assert "screening.settings.max_iter (20 in the model's card, 21 here)" in proc.stderr
