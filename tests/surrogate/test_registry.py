"""Registry: weights-only loading, immutable versions, own files only, atomic current pointer, promotion rule."""

from __future__ import annotations

import hashlib
import json

import numpy as np
import pytest
import torch

from surrogate.baselines import PaperLinear
from surrogate.errors import SurrogateError
from surrogate.models import DeepEnsemble
from surrogate.registry import FORMAT, Registry, is_better
from surrogate.synthetic import synthetic_dataset

RES = (4, 4, 8)


@pytest.fixture(scope="module")
def data():
    return synthetic_dataset(12, law="easy", resolution=RES, seed=1)


@pytest.fixture(scope="module")
def linear(data):
    return PaperLinear().fit(data)


@pytest.fixture(scope="module")
def ensemble(data):
    return DeepEnsemble(n_members=2, channels=2, hidden=8, max_epochs=3, seed=4).fit(data)


def _files(folder):
    return {p.name: p.read_bytes() for p in sorted(folder.rglob("*")) if p.is_file()}


def _reseal(folder, name):
    """Make the card's SHA-256 match a replaced state file (so only the loader's own guard is left)."""
    card = json.loads((folder / "model.json").read_text())
    card["files"][name] = hashlib.sha256((folder / name).read_bytes()).hexdigest()
    (folder / "model.json").write_text(json.dumps(card))


def test_torch_weights_are_a_state_dict_loaded_weights_only(tmp_path, ensemble, data, monkeypatch):
    reg = Registry(tmp_path, create=True)
    v = reg.save(ensemble, data)
    state = torch.load(tmp_path / v / "weights.pt", weights_only=True)
    assert all(isinstance(t, torch.Tensor) for t in state.values())
    assert "members.1.encoder.0.weight" in state and state["members.0.head.0.weight"].dtype == torch.float32
    calls = []
    real = torch.load
    monkeypatch.setattr(torch, "load", lambda *a, **k: calls.append(k) or real(*a, **k))
    model, _ = reg.load(v)
    assert calls == [{"map_location": "cpu", "weights_only": True}]
    np.testing.assert_array_equal(model.predict(data)[0], ensemble.predict(data)[0])


class _Payload:
    ran = False

    def __reduce__(self):
        return (_Payload._run, ())

    @staticmethod
    def _run():
        _Payload.ran = True
        return "boom"


def test_a_pickled_object_in_the_weights_is_refused(tmp_path, ensemble, data):
    reg = Registry(tmp_path, create=True)
    v = reg.save(ensemble, data)
    torch.save({"members.0.x": _Payload()}, tmp_path / v / "weights.pt")
    _reseal(tmp_path / v, "weights.pt")
    with pytest.raises(SurrogateError, match="cannot rebuild"):
        reg.load(v)
    assert not _Payload.ran


def test_only_its_own_files_load(tmp_path, linear, data):
    reg = Registry(tmp_path, create=True)
    v = reg.save(linear, data)
    with open(tmp_path / v / "arrays.npz", "ab") as fh:
        fh.write(b"tampered")
    with pytest.raises(SurrogateError, match="SHA-256 differs"):
        reg.load(v)
    (tmp_path / "v7").mkdir()
    (tmp_path / "v7" / "model.json").write_text(json.dumps({"format": "somebody-else/1", "version": "v7"}))
    with pytest.raises(SurrogateError, match="not a model card written by this registry"):
        reg.load("v7")
    card = {"format": FORMAT, "version": "v8", "kind": "os.system", "files": {}}
    (tmp_path / "v8").mkdir()
    (tmp_path / "v8" / "model.json").write_text(json.dumps(card))
    with pytest.raises(SurrogateError, match="model kind 'os.system' is unknown"):
        reg.load("v8")
    with pytest.raises(SurrogateError, match="versions are named v1, v2"):
        reg.load("../v1")


def test_versions_are_never_overwritten(tmp_path, linear, ensemble, data):
    reg = Registry(tmp_path, create=True)
    assert reg.save(linear, data) == "v1"
    v1 = _files(tmp_path / "v1")
    (tmp_path / "v3").mkdir()  # a stray folder (say, from another process) is a taken name
    assert reg.save(ensemble, data) == "v4"
    assert reg.save(linear, data) == "v5"
    assert _files(tmp_path / "v1") == v1 and not any((tmp_path / "v3").iterdir())
    assert reg.versions() == ["v1", "v4", "v5"]
    with pytest.raises(SurrogateError, match="v1 exists; versions are never overwritten"):
        reg.save(linear, data, version="v1")
    assert _files(tmp_path / "v1") == v1
    assert not [p for p in tmp_path.iterdir() if p.name.startswith(".")]  # no temporary folders left


def test_card_records_data_features_code_and_seed(tmp_path, ensemble, data):
    reg = Registry(tmp_path, create=True)
    card = reg.card(reg.save(ensemble, data, metrics={"cv": {"rmse_N": 0.5, "r2": float("nan")}}))
    assert card["data"]["fingerprint"] == data.fingerprint and card["data"]["rows"] == len(data)
    assert card["feature_spec"] == data.spec.to_dict() and card["seed"] == 4
    assert card["code_version"]["gripforge"] == "0.1.0" and "git_commit" in card["code_version"]
    assert card["metrics"]["cv"] == {"rmse_N": 0.5, "r2": None}  # JSON has no NaN
    assert card["params"]["n_members"] == 2 and card["kind"] == "deep_ensemble"


def test_current_pointer_moves_atomically(tmp_path, linear, data):
    reg = Registry(tmp_path, create=True)
    assert reg.current() is None
    a, b = reg.save(linear, data), reg.save(linear, data)
    reg.promote(a, "first")
    assert reg.current() == a
    reg.promote(b, "better")
    pointer = json.loads((tmp_path / "current.json").read_text())
    assert pointer["version"] == b == reg.current()
    assert [h["version"] for h in pointer["history"]] == [a, b]
    with pytest.raises(SurrogateError, match="no version v9"):
        reg.promote("v9")
    assert reg.current() == b
    assert not [p for p in tmp_path.iterdir() if p.name.endswith(".tmp")]


def test_promotion_rule():
    old = {"rmse_N": 0.5, "nll": 1.0, "mae_N": 0.4, "r2": 0.6}
    assert is_better({**old, "rmse_N": 0.49}, old)[0]
    assert not is_better(old, old)[0]  # a tie keeps the current model
    assert not is_better({**old, "rmse_N": 0.49}, old, min_gain=0.05)[0]
    assert is_better({**old, "rmse_N": 0.47}, old, min_gain=0.05)[0]
    assert is_better({**old, "r2": 0.7}, old, "r2")[0] and not is_better({**old, "r2": 0.5}, old, "r2")[0]
    assert not is_better({**old, "nll": float("nan")}, old, "nll")[0]
    with pytest.raises(SurrogateError, match="promotion metric"):
        is_better(old, old, "accuracy")


def test_missing_registry_is_a_user_error(tmp_path):
    with pytest.raises(SurrogateError, match="no such folder"):
        Registry(tmp_path / "none")
    (tmp_path / "file").write_text("x")
    with pytest.raises(SurrogateError, match="is a file"):
        Registry(tmp_path / "file", create=True)
    with pytest.raises(SurrogateError, match="no current model"):
        Registry(tmp_path / "new", create=True).load()
