"""``gripforge surrogate``: retrain -> evaluate -> predict on the synthetic archive; user errors in one line."""

from __future__ import annotations

import json
import re
from statistics import NormalDist

import numpy as np
import pyarrow.parquet as pq
import pytest

import loop.cli
from surrogate.registry import Registry
from surrogate.workflow import retrain

TINY = json.dumps({"n_members": 2, "channels": 4, "hidden": 16, "max_epochs": 6, "patience": 3})


@pytest.fixture
def gf(monkeypatch):
    """``loop.cli.main`` with the surrogate commands registered."""
    monkeypatch.setattr(loop.cli, "COMMAND_MODULES", ("loop.commands.surrogate",))
    return loop.cli.main


@pytest.fixture(scope="module")
def linear_registry(tmp_path_factory, archive):
    reg = tmp_path_factory.mktemp("linear") / "reg"
    retrain([archive.logs_r1], archive.designs, reg, kind="paper_linear", n_folds=3)
    return reg


def test_retrain_evaluate_predict_end_to_end(tmp_path, archive, gf, capsys):
    reg = tmp_path / "reg"
    rc = gf(["surrogate", "retrain", "--logs", str(archive.logs_r1), "--designs", str(archive.designs),
             "--registry", str(reg), "--params", TINY, "--folds", "3"])
    out = capsys.readouterr().out
    assert rc == 0 and "v1 promoted to current: no current model" in out
    folder = reg / "reports" / "v1"
    report = json.loads((folder / "report.json").read_text())
    assert (folder / "parity.png").read_bytes()[:8] == b"\x89PNG\r\n\x1a\n" and (folder / "report.md").is_file()
    assert report["dataset"]["designs"] == 16 and report["split"]["n_folds"] == 3
    new = report["models"][0]["metrics"]
    assert set(new["coverage"]) == {"50", "80", "90", "95"} and set(new["per_object"]) == {"sphere", "cube", "coin"}
    assert report["models"][-1]["name"].startswith("paper linear fit")
    assert "| cov 50 % | cov 80 % | cov 90 % | cov 95 % |" in (folder / "report.md").read_text()
    lines = out.splitlines()  # the text: the data, then one line of scores per model
    assert lines[0].startswith("data: ") and "grasps of 16 designs, fingerprint " in lines[0]
    scores = lines[1:1 + len(report["models"])]
    assert all(ln.startswith("  ") and ": R^2 " in ln and " % interval covers " in ln for ln in scores)

    # round 2: only the new logs are given; the registry remembers round 1 and the archive
    rc = gf(["surrogate", "retrain", "--logs", str(archive.logs_r2), "--registry", str(reg), "--params", TINY,
             "--folds", "3", "--json"])
    out = json.loads(capsys.readouterr().out)
    assert rc == 0 and out["version"] == "v2" and out["current_before"] == "v1"
    assert out["dataset"]["designs"] == 24 and out["dataset"]["rounds"] == ["r01", "r02"]
    assert any(n.startswith("current v1") and "its own logs" in n for n in out["metrics"])
    registry = Registry(reg)
    assert registry.current() == ("v2" if out["promoted"] else "v1")
    assert registry.card("v2")["metrics"]["compared_with"] == "v1"
    assert len(registry.read_logs_state()["log_dirs"]) == 2

    rc = gf(["surrogate", "evaluate", "--registry", str(reg), "--json"])
    out = json.loads(capsys.readouterr().out)
    assert rc == 0 and out["version"] == registry.current() and out["dataset"]["rows"] == 24 * 15
    assert (tmp_path / "reg" / "reports").joinpath(out["report"].split("/reports/")[1], "report.json").is_file()

    runs = [str(archive.designs / archive.ids[0]), str(archive.designs / archive.ids[-1])]
    rc = gf(["surrogate", "predict", *runs, "--registry", str(reg)])
    lines = capsys.readouterr().out.strip().splitlines()
    assert rc == 0 and "centre pose" in lines[0] and len(lines) == 2 + 6
    for line, (did, obj) in zip(lines[2:], [(d, o) for d in (archive.ids[0], archive.ids[-1])
                                            for o in ("sphere", "cube", "coin")], strict=True):
        name, o, mean, std = line.split()
        assert (name, o) == (did, obj) and float(std) > 0 and abs(float(mean)) < 100


def test_retrain_promotes_only_when_better_or_told(tmp_path, archive, gf, capsys):
    reg = str(tmp_path / "reg")
    base = ["surrogate", "retrain", "--registry", reg, "--model", "paper_linear", "--folds", "3", "--json"]
    assert gf([*base, "--logs", str(archive.logs_r1), "--designs", str(archive.designs)]) == 0
    capsys.readouterr()
    assert gf([*base, "--logs", str(archive.logs_r2), "--min-gain", "1e6"]) == 0
    out = json.loads(capsys.readouterr().out)
    assert not out["promoted"] and "not better" in out["reason"] and Registry(reg).current() == "v1"
    assert gf([*base, "--min-gain", "1e6", "--promote"]) == 0
    out = json.loads(capsys.readouterr().out)
    assert out["promoted"] and out["reason"] == "promotion forced (--promote)"
    assert Registry(reg).current() == "v3" and Registry(reg).versions() == ["v1", "v2", "v3"]


def test_predict_json_at_a_given_cycle_and_vacuum(linear_registry, archive, gf, capsys):
    rc = gf(["surrogate", "predict", str(archive.designs / archive.ids[2]), "--registry", str(linear_registry),
             "--objects", "coin", "--cycle", "250", "--vacuum-kPa", "-40", "--json"])
    out = json.loads(capsys.readouterr().out)
    assert rc == 0 and out["cycle"] == 250 and out["vacuum_kPa"] == -40
    assert [(p["design_id"], p["object"]) for p in out["predictions"]] == [(archive.ids[2], "coin")]


@pytest.mark.parametrize("args, needle", [
    (["retrain", "--logs", "{tmp}/nowhere", "--designs", "{designs}"], "log store .*nowhere: no such folder"),
    (["retrain", "--logs", "{logs}", "--designs", "{tmp}/nowhere"], "design archive .*nowhere: no such folder"),
    (["retrain", "--logs", "{logs}", "--designs", "{designs}", "--params", "{{bad"], "--params is not valid JSON"),
    (["retrain", "--logs", "{logs}", "--designs", "{designs}", "--params", '{{"layers": 3}}'],
     r"unknown parameter\(s\) \['layers'\]"),
    (["retrain", "--logs", "{bad_logs}", "--designs", "{designs}"], "missing column.*force_N"),
    (["evaluate", "--registry", "{tmp}/none"], "registry .*none: no such folder"),
    (["evaluate", "--registry", "{reg}", "--version", "v9"], "no version v9"),
    (["predict", "{tmp}/nowhere", "--registry", "{reg}"], "nowhere.*no such run folder"),
    (["predict", "{designs}/d0000", "--registry", "{reg}", "--objects", "banana"], r"objects \['banana'\]"),
    (["predict", "{designs}/d0000", "--registry", "{reg}", "--workers", "0"], "--workers 0: give at least 1"),
])
def test_user_errors_print_one_line_and_exit_2(tmp_path, archive, linear_registry, gf, capsys, args, needle):
    bad = tmp_path / "bad_logs"
    bad.mkdir()
    table = pq.read_table(next(archive.logs_r2.glob("*.parquet"))).drop_columns(["force_N"])
    pq.write_table(table, bad / "x.parquet")
    fill = {"tmp": tmp_path, "designs": archive.designs, "logs": archive.logs_r1, "bad_logs": bad,
            "reg": linear_registry}
    argv = ["surrogate", *[a.format(**fill) for a in args]]
    argv += ["--registry", str(tmp_path / "r")] if args[0] == "retrain" else []
    rc = gf(argv)
    err = capsys.readouterr().err
    assert rc == 2 and err.count("\n") == 1 and "Traceback" not in err
    assert err.startswith(f"gripforge surrogate {args[0]}: error: ")
    assert re.search(needle, err), err


def test_retrain_on_forward_campaign_rounds(tmp_path, archive, gf, capsys):
    rc = gf(["surrogate", "retrain", "--logs", str(archive.logs_r1), str(archive.logs_r2), "--designs",
             str(archive.designs), "--registry", str(tmp_path / "reg"), "--model", "gradient_boosting",
             "--params", '{"n_estimators": 30}', "--split", "round", "--json"])
    out = json.loads(capsys.readouterr().out)
    report = json.loads((tmp_path / "reg" / "reports" / "v1" / "report.json").read_text())
    assert rc == 0 and report["split"] == {**report["split"], "kind": "round", "rounds": ["r02"]}
    assert report["models"][0]["metrics"]["n"] == 8 * 15  # round 2's designs only, trained on round 1's
    assert out["promoted"]


def test_retrain_stores_the_scale_of_its_out_of_fold_intervals(tmp_path, archive):
    from surrogate.baselines import PaperLinear
    from surrogate.calibration import conformal_scale
    from surrogate.dataset import build_dataset
    from surrogate.evaluation import cross_val_predict
    from surrogate.splits import design_folds

    reg = tmp_path / "reg"
    out = retrain([archive.logs_r1], archive.designs, reg, kind="paper_linear", n_folds=4, seed=3)
    card = Registry(reg).card(out["version"])
    # the scale of the stored model is the conformal scale of every out-of-fold row, recomputed here
    ds = build_dataset([archive.logs_r1], archive.designs)
    splits = design_folds(ds, 4, 3)
    mean, std = cross_val_predict(PaperLinear(), ds, splits)
    scale = conformal_scale(ds.y, mean, std)
    assert card["interval_scale"] == pytest.approx(scale) == card["metrics"]["interval_scale"]
    assert card["interval_scale"] != 1.0 and len(card["metrics"]["split_interval_scales"]) == 4
    model, _ = Registry(reg).load(out["version"])
    raw = PaperLinear().fit(ds)
    assert model.predict(ds)[1] == pytest.approx(raw.predict(ds)[1] * card["interval_scale"])
    # the reported held-out coverage is that of the split-by-split calibrated intervals
    report = json.loads((reg / "reports" / out["version"] / "report.json").read_text())
    assert any(n.startswith("intervals calibrated") for n in report["notes"])
    cov = report["models"][0]["metrics"]["coverage"]["90"]
    assert cov != float(np.mean(np.abs(ds.y - mean) <= NormalDist().inv_cdf(0.95) * std))
