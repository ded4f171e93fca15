"""A smoke test for every runnable script under ``experiments/``: tiny arguments, a subprocess, what it promises.

Each script runs as ``sys.executable SCRIPT ARGS`` from the repository root with its output under a
temporary folder, and must exit 0 and print or write what its docstring promises (JSON with its keys,
report files). The scenes are the tests' miniature gripper (240 hexes) or the campaign tests' coarse
grippers, so that a refactor that breaks a script fails here rather than at the next benchmark. A script
that no test below runs fails :func:`test_every_experiment_script_has_a_smoke_test`.

The scripts are single-threaded (one BLAS thread each), so the module starts the selected ones
``SMOKE_WORKERS`` at a time (the machine's cores, at most 4) as soon as the first test asks, and each test
checks its own script's outcome.

``bench/campaign_workers.py`` needs a PostgreSQL server, as ``tests/loop/test_campaign_postgres.py`` does:
``eval "$(.ci/postgres.sh up)"`` exports ``GRIPFORGE_TEST_POSTGRES_URL``; without it that test skips, except
under CI, where it fails.
"""

from __future__ import annotations

import json
import math
import os
import subprocess
import sys
from collections.abc import Callable
from concurrent.futures import Future, ThreadPoolExecutor
from pathlib import Path

import pytest

from tests.loop.campaign_helpers import write_campaign
from tests.loop.tiny import tiny_scene_toml, write_set_config

ROOT = Path(__file__).resolve().parents[2]
EXPERIMENTS = ROOT / "experiments"
PNG = b"\x89PNG\r\n\x1a\n"
SMOKE_WORKERS = max(1, min(os.cpu_count() or 1, 4))
POSTGRES_URL = os.environ.get("GRIPFORGE_TEST_POSTGRES_URL")


def run(script: str, *args: object, timeout: float = 300) -> subprocess.CompletedProcess:
    """``python experiments/SCRIPT ARGS`` from the repository root (one BLAS thread, no display)."""
    env = {**os.environ, "PYTHONPATH": str(ROOT), "MPLBACKEND": "Agg", "OMP_NUM_THREADS": "1",
           "MKL_NUM_THREADS": "1", "OPENBLAS_NUM_THREADS": "1"}
    return subprocess.run([sys.executable, str(EXPERIMENTS / script), *map(str, args)], cwd=ROOT, env=env,
                          capture_output=True, text=True, timeout=timeout, check=False)


def ok(proc: subprocess.CompletedProcess) -> subprocess.CompletedProcess:
    """``proc`` after checking that it exited 0 (else its output is the failure message)."""
    assert proc.returncode == 0, f"{proc.args[1]} exited {proc.returncode}:\n{proc.stdout[-2000:]}\n" \
                                 f"{proc.stderr[-4000:]}"
    return proc


def printed_json(proc: subprocess.CompletedProcess) -> dict:
    """The JSON object a script prints (the whole of its stdout)."""
    try:
        return json.loads(ok(proc).stdout)
    except json.JSONDecodeError as exc:  # pragma: no cover - the failure message
        raise AssertionError(f"stdout is not one JSON object ({exc}):\n{proc.stdout[-2000:]}") from None


def finite(*values: object) -> bool:
    return all(isinstance(v, (int, float)) and not isinstance(v, bool) and math.isfinite(v) for v in values)


# --- the runs: each prepares its inputs in its own folder and runs one script -----------------------------
def _tiny_scene(folder: Path) -> Path:
    """The tests' miniature gripper (6 x 4 x 10 hexes of 2 mm, three materials, Darcy) as a TOML file."""
    path = folder / "tiny.toml"
    path.write_text(tiny_scene_toml())
    return path


def _tiny_loop(folder: Path, name: str, open_loop: bool) -> Path:
    """A one-round campaign on the coarse grippers: one design tested in the virtual lab (sphere, centre)."""
    lab = "objects = ['sphere']\nposes = 'centre'\n[acquisition]\nobjectives = ['sphere']"
    path = write_campaign(folder, name=name, rounds=1, top="mode = 'open_loop'" if open_loop else "", lab=lab)
    text = path.read_text().replace("designs_per_round = 2", "designs_per_round = 1")
    text = text.replace("max_iter = 3\n", "max_iter = 1\n").replace("repeats = 2", "repeats = 1")
    if open_loop:
        text = text.replace("trials_per_round = 3\npromote = 2\n", "").replace("[sampler]\nn_startup_trials = 2\n", "")
    else:
        text = text.replace("trials_per_round = 3\npromote = 2\n", "trials_per_round = 1\npromote = 1\n")
    path.write_text(text)
    return path


def campaign_benchmark(tmp: Path) -> tuple:
    closed, opened = _tiny_loop(tmp, "closed", False), _tiny_loop(tmp, "open", True)
    return run("campaigns/benchmark.py", "--seeds", "0", "--workers", "2", "--out", tmp / "runs",
               "--report", tmp / "report", "--closed", closed, "--open", opened), tmp / "report"


def campaign_benchmark_surrogate(tmp: Path) -> tuple:
    """The four arms as tiny one-round loops; (c) and (d) cold-started (the shipped model is for other levels)."""
    arms = {"a": _tiny_loop(tmp / "a", "arm-a", True), "b": _tiny_loop(tmp / "b", "arm-b", False),
            "c": _tiny_loop(tmp / "c", "arm-c", False), "d": _tiny_loop(tmp / "d", "arm-d", False)}
    for arm, table in (("b", 'update = "none"'), ("c", 'update = "none"'), ("d", 'update = "refit"\ngate = "rank"')):
        text = arms[arm].read_text().replace('update = "refit"\n', "").replace('gate = "off"', "")
        arms[arm].write_text(text.replace('init = "none"', f'init = "none"\n{table}'))
    return run("campaigns/benchmark_surrogate.py", "--seeds", "0,1", "--workers", "2", "--out", tmp / "runs",
               "--report", tmp / "report", "--result", tmp / "result.json",
               *[x for arm, path in arms.items() for x in (f"--{arm}", path)]), tmp


def surrogate_make_dataset(tmp: Path) -> tuple:
    """From one finished baseline set of the miniature gripper (``--from-sets``), without the retraining step."""
    from loop.baseline.run import load_config, run_set

    run_set(load_config(write_set_config(tmp / "set", name="lin", designs=1, max_iter=1)), workers=1, log=None)
    set_dir = tmp / "set" / "runs" / "tiny" / "lin"
    return run("surrogate/make_dataset.py", "--out", tmp / "dataset", "--from-sets", set_dir,
               "--designs-per-set", "1", "--no-retrain"), set_dir, tmp / "dataset"


def fidelity_study(tmp: Path) -> tuple:
    """Two levels (2D section, 4 mm hexes) of the miniature gripper, one design, one iteration, no lab."""
    return run("fidelity/study.py", "--base", _tiny_scene(tmp), "--seeds", "1", "--levels", "2d,4mm",
               "--max-iter", "1", "--no-lab", "--runs", tmp / "runs", "--out", tmp / "report"), tmp


def surrogate_bench_response(tmp: Path) -> tuple:
    return run("surrogate/bench_response.py", "--out", tmp / "out.json", "--predict-designs", "6"), tmp / "out.json"


def bench_campaign_workers(tmp: Path) -> tuple:
    return run("bench/campaign_workers.py", "--workers", "1", "--trials", "1", "--max-iter", "1", "--repeats", "1",
               "--storage", POSTGRES_URL, "--out", tmp / "out.json"), tmp / "out.json"


def bench_analysis(tmp: Path) -> tuple:
    return (run("bench/analysis.py", "--scene", _tiny_scene(tmp), "--repeats", "1"),)


def surrogate_bench_train(tmp: Path) -> tuple:
    return run("surrogate/bench_train.py", "--out", tmp / "out.json", "--designs", "4", "--repeats", "1",
               "--predict-designs", "3"), tmp / "out.json"


def bench_mma_geometry(tmp: Path) -> tuple:
    """No options at all: one MMA step at n = 25,000 and 100,000 and the geometry of a 25 x 25 x 50 grid."""
    return (run("bench/mma_geometry.py"),)


def bench_lab(tmp: Path) -> tuple:
    return (run("bench/lab.py", "--scene", _tiny_scene(tmp), "--seed", "1"),)


def _tiny_late_design(tmp: Path) -> Path:
    """A crisp 0/1 design of the miniature gripper as the benchmarks' late design (``x`` and its grid ``shape``)."""
    import numpy as np

    path = tmp / "late.npz"
    x = (np.random.default_rng(0).random((3, 240)) > 0.6).astype(float)
    np.savez(path, x=x, shape=np.array([6, 4, 10]))
    return path


def bench_optimize(tmp: Path) -> tuple:
    return (run("bench/optimize.py", "--scene", _tiny_scene(tmp), "--late-design", _tiny_late_design(tmp),
                "--iterations", "2", "--crisp-iterations", "1", "--modes", "mg,direct,naive", "--json",
                tmp / "out.json"), tmp / "out.json")


def bench_warm_starts(tmp: Path) -> tuple:
    """Both arms on the miniature gripper's crisp design, two MMA iterations."""
    return (run("bench/warm_starts.py", "--scene", _tiny_scene(tmp), "--late-design", _tiny_late_design(tmp),
                "--iterations", "2", "--keep", "2", "--json", tmp / "out.json"), tmp / "out.json")


def test_bench_warm_starts(smoke) -> None:
    proc, path = smoke("bench/warm_starts.py")
    result = printed_json(proc)
    assert json.loads(path.read_text()) == result
    assert set(result["arms"]) == {"warm/standard", "projected/standard", "warm/flexible", "projected/flexible"}
    for arm in result["arms"].values():
        assert len(arm["solves"]) >= 2 and all(s["iterations"] >= 0 for s in arm["solves"])
        assert arm["solves"][1]["start_residuals"] is not None and math.isfinite(arm["final_cost"])
    assert set(result["saving"]) == {"standard", "flexible"}
    assert all(v is None or v <= 1.0 for v in result["saving"].values())
    assert result["machine"]["cpu"]


def bench_late_design(tmp: Path) -> tuple:
    return run("bench/late_design.py", "--scene", _tiny_scene(tmp), "--max-iter", "1", "--out", tmp / "run",
               "--design-file", tmp / "late.npz"), tmp / "late.npz"


def bench_level_1mm(tmp: Path) -> tuple:
    """The 4 mm level of the miniature gripper (3 x 2 x 5 hexes) from a crisp design, one iteration."""
    return run("bench/level_1mm.py", "--base", _tiny_scene(tmp), "--level", "4mm", "--start", _tiny_late_design(tmp),
               "--iterations", "1"), tmp


def bench_cantilever(tmp: Path) -> tuple:
    """No scene option: the real 60 x 20 x 4 top3d cantilever, one MMA iteration."""
    return (run("bench/cantilever.py", "--max-iter", "1"),)


def paper_stopping(tmp: Path) -> tuple:
    """The stopping-rule measurement on the tiny set: one design, four iterations with every rule off."""
    config = write_set_config(tmp / "set", name="lin", designs=1, max_iter=1)
    return run("paper/stopping/measure.py", "--config", config, "--level", "tiny", "--designs", "0",
               "--iterations", "4", "--out", tmp / "out"), tmp / "out"


def test_paper_stopping(smoke) -> None:
    proc, out = smoke("paper/stopping/measure.py")
    result = printed_json(proc)
    assert set(result["rules"]) >= {"max |dx| < 0.01 (former)", "mean |dx| < 1e-3", "cost settled"}
    assert all(len(rule["designs"]) == 1 for rule in result["rules"].values())
    history = json.loads((out / "histories" / "lin_tiny_d00.json").read_text())
    assert history["iterations"] == 4 and len(history["history"]) == 4  # no rule ended it early
    assert (out / "histories" / "lin_tiny_d00_materials.npz").is_file()
    assert (out / "stopping.png").read_bytes().startswith(PNG)
    assert result["machine"]["cpu"]


def paper_compare(tmp: Path) -> tuple:
    """The comparison with the paper on two committed designs of the linear sets."""
    return run("paper/compare.py", "--sets", "lin", "--designs", "0-1", "--out", tmp / "out"), tmp / "out"


def test_paper_compare(smoke) -> None:
    proc, out = smoke("paper/compare.py")
    result = printed_json(proc)
    assert len(result["paper"]["rows"]) == 14 and result["paper"]["summary"]["returned_initial"] == 6
    levels = {entry["about"]["level"] for entry in result["sets"]}
    assert "4mm" in levels
    four = next(e for e in result["sets"] if e["about"]["level"] == "4mm" and e["reading"] == "defaults")
    assert [r["design"] for r in four["rows"]] == [0, 1]
    assert all(r["source"] == "re-analysed design.npz" and r["spring_mJ"] > 0 for r in four["rows"])
    assert "| paper | 2mm (printed) | lin | 20 | 6 of 20 |" in (out / "comparison.md").read_text()
    assert (out / "pareto.png").read_bytes().startswith(PNG)


def paper_commit_results(tmp: Path) -> tuple:
    """A tiny set of two designs, one finished and one with its folder only, copied into a results folder."""
    from loop.baseline.run import load_config, run_set

    cfg = load_config(write_set_config(tmp / "set", name="lin", designs=2, max_iter=1))
    run_set(cfg, [0], workers=1, log=None)
    (cfg.design_dir(1)).mkdir(parents=True, exist_ok=True)
    return run("paper/commit_results.py", cfg.set_dir, tmp / "results" / "tiny" / "lin"), cfg, tmp / "results"


def test_paper_commit_results(smoke) -> None:
    import numpy as np

    proc, cfg, results = smoke("paper/commit_results.py")
    out = printed_json(proc)
    assert out["designs"] == ["design_00"] and out["unfinished"] == ["design_01"]
    dst = results / "tiny" / "lin"
    assert {"table.csv", "table.md", "summary.json", "set.json", "../pareto.png"} <= set(out["files"])
    with np.load(dst / "design_00" / "design.npz") as copied, np.load(cfg.design_dir(0) / "design.npz") as run_:
        assert copied.files == ["x"] and np.array_equal(copied["x"], run_["x"])
    assert json.loads((dst / "design_00" / "result.json").read_text())["cost"] == json.loads(
        (cfg.design_dir(0) / "result.json").read_text())["cost"]
    assert (results / "tiny" / "pareto.png").read_bytes().startswith(PNG)


def paper_restore_results(tmp: Path) -> tuple:
    """A tiny set's finished design committed, then restored into a fresh run folder."""
    from loop.baseline.run import load_config, run_set

    config = write_set_config(tmp / "set", name="lin", designs=2, max_iter=2)
    cfg = load_config(config)
    run_set(cfg, [0], workers=1, log=None)
    committed = run("paper/commit_results.py", cfg.set_dir, tmp / "results" / "tiny" / "lin")
    assert committed.returncode == 0, committed.stderr
    proc = run("paper/restore_results.py", tmp / "results" / "tiny" / "lin", config, "--out", tmp / "fresh")
    return proc, cfg, load_config(config, out=tmp / "fresh")


def test_paper_restore_results(smoke) -> None:
    import numpy as np

    from loop.baseline.run import run_set

    proc, cfg, fresh = smoke("paper/restore_results.py")
    assert printed_json(proc)["restored"] == ["design_00"]
    with np.load(fresh.design_dir(0) / "design.npz") as back, np.load(cfg.design_dir(0) / "design.npz") as run_:
        assert set(back.files) == set(run_.files)
        for key in ("x", "r", "material_map", "x_init", "materials"):
            assert np.array_equal(back[key], run_[key]), key
        np.testing.assert_allclose(back["pressure_MPa"], run_["pressure_MPa"], rtol=1e-8,
                                   atol=1e-10 * np.abs(run_["pressure_MPa"]).max())
    for name in ("result.json", "config.json", "genome.json"):
        back, original = (json.loads((c.design_dir(0) / name).read_text()) for c in (fresh, cfg))
        assert back == original, name
    report = run_set(fresh, [0], workers=1, log=None)
    assert report.skipped == [0] and report.ran == [] and [r["design"] for r in report.rows] == [0]
    assert (fresh.set_dir / "table.csv").is_file() and (fresh.set_dir / "sheet.png").read_bytes().startswith(PNG)


def surrogate_ceilings(tmp: Path) -> tuple:
    from surrogate.archive import read_designs
    from surrogate.synthetic import write_synthetic_archive, write_synthetic_logs

    ids = write_synthetic_archive(tmp / "designs", 8, seed=2)
    records = read_designs(tmp / "designs", ids)
    write_synthetic_logs(tmp / "logs", [records[i] for i in ids], seed=2, repeats=2)
    return run("surrogate/ceilings.py", "--logs", tmp / "logs", "--designs", tmp / "designs",
               "--out", tmp / "out.json"), tmp / "out.json"


def _pairs(tmp: Path, genomes: int = 3) -> tuple[subprocess.CompletedProcess, Path]:
    """Pretraining pairs on the campaign tests' coarse grippers (one MMA iteration a level)."""
    config = write_campaign(tmp, name="pairs", rounds=1)
    config.write_text(config.read_text().replace("max_iter = 3\n", "max_iter = 1\n"))
    proc = run("surrogate/make_pairs.py", "--config", config, "--out", tmp / "pairs", "--genomes", genomes,
               "--chunk", "3")
    return proc, config


def surrogate_make_pairs(tmp: Path) -> tuple:
    proc, _ = _pairs(tmp)
    return proc, tmp / "pairs"


def surrogate_pretrain(tmp: Path) -> tuple:
    """Six pairs as :func:`surrogate_make_pairs` makes them, trained (two small members, two folds), not shipped."""
    made, config = _pairs(tmp, 6)
    ok(made)
    params = json.dumps({"n_members": 2, "max_epochs": 3, "channels": 2, "hidden": 8})
    return run("surrogate/pretrain.py", "--pairs", tmp / "pairs", "--config", config, "--folds", "2",
               "--params", params, "--no-response", "--report", tmp / "report"), tmp


#: Every runnable script and its run, the longest first (they start in this order).
SCRIPTS: dict[str, Callable[[Path], tuple]] = {
    "campaigns/benchmark.py": campaign_benchmark,
    "campaigns/benchmark_surrogate.py": campaign_benchmark_surrogate,
    "surrogate/pretrain.py": surrogate_pretrain,
    "surrogate/make_pairs.py": surrogate_make_pairs,
    "surrogate/make_dataset.py": surrogate_make_dataset,
    "fidelity/study.py": fidelity_study,
    "surrogate/bench_response.py": surrogate_bench_response,
    "bench/campaign_workers.py": bench_campaign_workers,
    "bench/analysis.py": bench_analysis,
    "surrogate/bench_train.py": surrogate_bench_train,
    "bench/mma_geometry.py": bench_mma_geometry,
    "bench/lab.py": bench_lab,
    "bench/optimize.py": bench_optimize,
    "bench/late_design.py": bench_late_design,
    "bench/level_1mm.py": bench_level_1mm,
    "bench/cantilever.py": bench_cantilever,
    "surrogate/ceilings.py": surrogate_ceilings,
    "paper/stopping/measure.py": paper_stopping,
    "paper/compare.py": paper_compare,
    "bench/warm_starts.py": bench_warm_starts,
    "paper/commit_results.py": paper_commit_results,
    "paper/restore_results.py": paper_restore_results,
}


def _test_name(script: str) -> str:
    return "test_" + SCRIPTS[script].__name__


@pytest.fixture(scope="module")
def smoke(request, tmp_path_factory):
    """``smoke(script)``: the outcome of the script's run; the runs of the selected tests start together."""
    selected = {item.name for item in request.session.items if item.module is sys.modules[__name__]}
    wanted = [s for s in SCRIPTS if _test_name(s) in selected
              and (s != "bench/campaign_workers.py" or POSTGRES_URL)]
    pool = ThreadPoolExecutor(SMOKE_WORKERS, thread_name_prefix="smoke")
    futures: dict[str, Future] = {
        s: pool.submit(SCRIPTS[s], tmp_path_factory.mktemp(SCRIPTS[s].__name__)) for s in wanted}
    yield lambda script: futures[script].result()
    pool.shutdown(wait=True, cancel_futures=True)


def test_every_experiment_script_has_a_smoke_test():
    found = {p.relative_to(EXPERIMENTS).as_posix() for p in EXPERIMENTS.rglob("*.py")
             if 'if __name__ == "__main__"' in p.read_text()}
    assert found == set(SCRIPTS), f"scripts without a smoke test: {sorted(found - set(SCRIPTS))}; " \
                                  f"listed but gone: {sorted(set(SCRIPTS) - found)}"
    assert all(callable(globals().get(_test_name(s))) for s in SCRIPTS)


# --- experiments/bench ------------------------------------------------------------------------------------
def test_bench_analysis(smoke):
    (proc,) = smoke("bench/analysis.py")
    out = printed_json(proc)
    assert out["scene"] == "tiny.toml" and out["repeats"] == 1
    assert {(r["mode"], r["design"]) for r in out["runs"]} == {(m, d) for m in ("fast", "naive")
                                                              for d in ("uniform", "crisp")}
    for design in ("uniform", "crisp"):
        s = out["summary"][design]
        assert finite(s["fast_median_s"], s["naive_median_s"], s["speedup"], s["fast_peak_rss_MB"])
        assert s["same_result_rel"] < 1e-8  # the fast path and the naive one analyse the same design alike
    assert out["machine"]["cpu"] and out["machine"]["commit"]


def test_bench_optimize(smoke):
    proc, path = smoke("bench/optimize.py")
    out = printed_json(proc)
    assert json.loads(path.read_text()) == out
    runs = {(r["mode"], r["phase"]): r for r in out["runs"]}
    assert set(runs) == {(m, p) for m in ("mg", "direct", "naive") for p in ("uniform", "crisp")}
    assert all(runs[(m, "uniform")]["iterations"] == 2 and runs[(m, "crisp")]["iterations"] == 1 for m in
               ("mg", "direct", "naive"))
    assert all(s["method"].startswith("mg:") for s in runs[("mg", "crisp")]["last_solves"])
    assert all(s["method"].startswith("direct") for s in runs[("direct", "crisp")]["last_solves"])
    summary = out["summary"]
    assert finite(summary["speedup_over_direct"], summary["crisp_speedup_over_direct"],
                  summary["mg_median_s_per_iteration"], *summary["final_cost_relative_difference"].values())
    assert set(summary["targets_met"]) == set(out["targets"])
    assert out["scene"] == "tiny.toml" and out["machine"]["cores"] >= 1


def test_bench_late_design(smoke):
    proc, path = smoke("bench/late_design.py")
    ok(proc)
    import numpy as np

    data = np.load(path)
    assert data["x"].shape == (3, 240) and tuple(data["shape"]) == (6, 4, 10) and int(data["iteration"]) == 1


def test_bench_level_1mm(smoke):
    proc, _ = smoke("bench/level_1mm.py")
    out = printed_json(proc)
    assert out["level"] == "4mm" and out["n_elements"] == 30 and out["iterations"] == 1
    assert finite(out["s_per_iteration"], out["peak_rss_MB"], out["model_build_s"])
    assert set(out["targets_met"]) == {"s_per_iteration", "peak_rss_MB"}


def test_bench_lab(smoke):
    (proc,) = smoke("bench/lab.py")
    out = printed_json(proc)
    assert out["scene"] == "tiny.toml" and out["n_elements"] == 240
    assert out["rows"] == 1240 and out["poses_solved"] > 0  # 3 objects x 41 poses x 10 repeats + durability
    assert out["machine"]["cpu"] and out["machine"]["commit"]
    assert set(out["centre_force_N"]) == set(out["best_pose_force_N"]) == {"sphere", "cube", "coin"}
    assert finite(out["seconds"], *out["centre_force_N"].values()) and 0.0 <= out["failed_fraction"] <= 1.0


def test_bench_cantilever(smoke):
    (proc,) = smoke("bench/cantilever.py")
    out = printed_json(proc)
    assert out["iterations"] == 1 and out["status"] == "max_iter"
    assert finite(out["compliance"], out["relative_to_recorded"]) and out["compliance"] > 0
    assert 0.0 <= out["grey_indicator_Mnd"] <= 1.0


def test_bench_mma_geometry(smoke):
    (proc,) = smoke("bench/mma_geometry.py")
    out = printed_json(proc)
    assert [m["n"] for m in out["mma"]] == [25_000, 100_000]
    assert all(m["newton_steps"] > 0 and finite(m["best_s"]) for m in out["mma"])
    assert len(out["geometry"]) == 2
    assert all(g["exact"] and g["watertight"] and g["boxes"] > 0 for g in out["geometry"])


def test_bench_campaign_workers(smoke):
    if not POSTGRES_URL:
        if os.environ.get("CI"):
            pytest.fail("CI must smoke-test bench/campaign_workers.py: .ci/run exports GRIPFORGE_TEST_POSTGRES_URL")
        pytest.skip("needs a PostgreSQL server: eval \"$(.ci/postgres.sh up)\" exports GRIPFORGE_TEST_POSTGRES_URL")
    proc, out_path = smoke("bench/campaign_workers.py")
    out = printed_json(proc)
    assert json.loads(out_path.read_text()) == out
    (r,) = out["runs"]
    assert r["workers"] == 1 and r["trials"] == 1 and r["trials_per_worker"] == [1]
    assert out["fidelity"]["max_iter"] == 1 and out["scaling"]["speedup_vs_1_worker"] == {"1": 1.0}
    assert set(out["storage_overhead"]["round_trips_without_to_ms"]) >= {"tpe", "random", "repeats"}


# --- experiments/campaigns --------------------------------------------------------------------------------
def test_campaign_benchmark(smoke):
    proc, report = smoke("campaigns/benchmark.py")
    out = printed_json(proc)
    assert set(out) == {"median_ratio", "target_met", "seeds"} and isinstance(out["target_met"], bool)
    (seed,) = out["seeds"]
    assert seed["seed"] == 0 and seed["tested_open"] == 1 and seed["tested_closed"] == 1
    assert finite(seed["open_N"], seed["closed_N"])
    summary = json.loads((report / "benchmark.json").read_text())
    assert summary["seeds"] == out["seeds"] and {r["campaign"] for r in summary["runs"]} == {"closed-s0", "open-s0"}
    assert all(r["rounds_done"] == 1 and len(r["best_so_far_by_round"]) == 1 for r in summary["runs"])
    assert "Median ratio over seeds" in (report / "benchmark.md").read_text()
    assert (report / "benchmark.png").read_bytes()[:8] == PNG


# --- experiments/fidelity ---------------------------------------------------------------------------------
def test_fidelity_study(smoke):
    proc, tmp = smoke("fidelity/study.py")
    assert "recommended screening level:" in ok(proc).stdout
    report = json.loads((tmp / "report" / "report.json").read_text())
    assert set(report) == {"meta", "levels", "results", "designs", "recommendation"}
    assert report["meta"]["levels"] == ["2d", "4mm"] and report["meta"]["reference"] == "4mm"
    assert report["meta"]["lab"] is None and report["meta"]["settings"]["max_iter"] == 1
    assert all(report["results"][n]["finished"] == 1 for n in ("2d", "4mm"))
    assert report["recommendation"]["level"] in ("2d", "4mm")
    for level in ("2d", "4mm"):
        assert json.loads((tmp / "runs" / level / "seed_00" / "result.json").read_text())["iterations"] == 1
    assert report["meta"]["machine"]["cpu"] and report["meta"]["machine"]["commit"]
    assert (tmp / "report" / "report.md").read_text().strip()


# --- experiments/surrogate --------------------------------------------------------------------------------
def test_surrogate_bench_response(smoke):
    proc, out_path = smoke("surrogate/bench_response.py")
    out = printed_json(proc)
    assert json.loads(out_path.read_text()) == out
    timings = out["synthetic_in_process_s"]
    assert out["predict_designs"] == 6 and timings["without_predictions"] == timings["with_predictions"] == 6 * 3
    assert all(finite(v) for k, v in timings.items() if "_workers_" in k) and len(timings) == 6
    assert out["real_designs"] is None and out["cpu"] and out["commit"]


def test_surrogate_bench_train(smoke):
    proc, out_path = smoke("surrogate/bench_train.py")
    out = printed_json(proc)
    assert json.loads(out_path.read_text()) == out
    assert out["designs"] == 4 and out["predict_designs"] == 3 and out["n_predictions"] == out["predict_rows"] == 9
    assert out["members"] == len(out["epochs_per_member"]) and out["prediction_std_positive"] is True
    assert finite(out["fit_s"], out["predict_in_memory_s"], out["predict_from_run_folders_s"])
    assert out["cpu"] and out["commit"] and out["code_version"]


def test_surrogate_ceilings(smoke):
    proc, out_path = smoke("surrogate/ceilings.py")
    out = printed_json(proc)
    assert json.loads(out_path.read_text()) == out
    assert out["designs"] == 8 and out["grasps"] > 8
    r2 = out["r2_ceiling"]
    assert set(r2) == {"repeat_noise", "design_object", "design_times_profile", "design"}
    # knowing more explains more: per cell >= per (design, object) >= per design
    assert r2["repeat_noise"] >= r2["design_object"] - 1e-12 >= r2["design"] - 2e-12 and r2["repeat_noise"] <= 1


def test_surrogate_make_dataset(smoke):
    proc, set_dir, out = smoke("surrogate/make_dataset.py")
    assert (set_dir / "design_00" / "result.json").is_file()
    assert "dataset: 1 designs" in ok(proc).stdout
    design = out / "designs" / "lin-d00"
    assert design.is_symlink() and (design / "result.json").is_file()
    assert (design / "response.json").is_file()  # step 4, gripforge lab respond
    logs = sorted((out / "logs").rglob("*.parquet"))
    assert [p.relative_to(out / "logs").as_posix() for p in logs] == ["sets/r02.parquet"]
    import pyarrow.parquet as pq

    table = pq.read_table(logs[0])
    assert table.num_rows == 3 * 5 * 3  # three objects, five poses, three repeats
    assert set(table.column("design_id").to_pylist()) == {"lin-d00"}


def test_surrogate_make_pairs(smoke):
    proc, out = smoke("surrogate/make_pairs.py")
    summary = json.loads(ok(proc).stdout.strip().splitlines()[-1])
    assert summary["genomes"] == 3 and summary["pairs"] == 3 and summary["grasps"] == 3 * 12
    made = json.loads((out / "pairs.json").read_text())
    import pyarrow.parquet as pq

    full = pq.read_table(out / "logs" / "full" / "c000.parquet").column("design_id").to_pylist()
    pairs = pq.read_table(out / "logs" / "pairs" / "c000.parquet").column("design_id").to_pylist()
    screening_of = {e["full"]["design_id"]: e["screening"]["design_id"] for e in made["pairs"]}
    assert len(full) == len(pairs) == 36 and [screening_of[d] for d in full] == pairs  # the same rows, relabelled
    for e in made["pairs"]:
        for level in ("screening", "full"):
            run_dir = out / "designs" / e[level]["design_id"]
            assert (run_dir / "result.json").is_file() and (run_dir / "response.json").is_file()
    # genome g is the same draw whatever the run: the folder names are digests of the parameters
    from experiments.surrogate.make_pairs import genome_params
    from loop.campaign.config import load_config
    from loop.campaign.evaluate import design_id

    cfg = load_config(out.parent / "pairs.toml")
    assert design_id(cfg.screening, genome_params(cfg.space, 1)) == made["pairs"][1]["screening"]["design_id"]


def test_surrogate_pretrain(smoke):
    proc, tmp = smoke("surrogate/pretrain.py")
    summary = json.loads(ok(proc).stdout)
    assert summary["designs"] == 6 and summary["grasps"] == 72 and "shipped" not in summary
    assert set(summary["rank"]["prior_spearman"]) == {"cost", "closing"}
    assert summary["rank"]["designs"] == 6
    assert (tmp / "report" / "report.md").is_file() and (tmp / "pairs" / "registry" / "current.json").is_file()


def test_campaign_benchmark_surrogate(smoke):
    proc, tmp = smoke("campaigns/benchmark_surrogate.py")
    printed = printed_json(proc)
    result = json.loads((tmp / "result.json").read_text())
    assert set(printed) == {"ratio_d_over_b", "ratio_d_over_a", "wins_d_over_b", "targets_met"}
    assert result["seeds"] == [0, 1] and set(result["arms"]) == {"a", "b", "c", "d"}
    for arm in result["arms"].values():
        assert len(arm["best_force_N"]) == len(arm["holding"]) == len(arm["mto_iterations"]) == 2
        assert all(n > 0 for n in arm["mto_iterations"])
    for key in ("ratio_d_over_b", "ratio_d_over_a"):
        assert set(result[key]) >= {"median", "geomean", "ci90"}
        if result[key]["ci90"] is not None:
            lo, hi = result[key]["ci90"]
            assert lo <= result[key]["geomean"] <= hi
    assert 0 <= result["wins_d_over_b"] <= 2
    assert (tmp / "report" / "benchmark.md").is_file() and (tmp / "report" / "best_so_far.png").read_bytes()[:8] == PNG
    assert len(list((tmp / "report").glob("*/rounds.json"))) == 8
    assert not any(str(tmp) in p.read_text() for p in (tmp / "report").glob("*/rounds.json"))
    ranks = result["rank_correlations"]
    assert set(ranks) == {"a", "b", "c", "d"}
    assert all(len(rows) == 1 and rows[0]["seeds"] == 2 for rows in ranks.values())  # one round, two seeds
    assert all(row["surrogate_scored"] == 0 for arm in ("a", "b") for row in ranks[arm])
    assert "Rank correlations with the measured force" in (tmp / "report" / "benchmark.md").read_text()
    # the report again from the result file: the same ranks, the rounds copied, the run's commit kept
    again = run("campaigns/benchmark_surrogate.py", "--from-json", tmp / "result.json", "--report", tmp / "again",
                "--out", tmp / "runs")
    assert printed_json(again) == printed
    rebuilt = json.loads((tmp / "result.json").read_text())
    assert rebuilt["rank_correlations"] == ranks and rebuilt["commit"] == result["commit"] and rebuilt["report_commit"]
    assert (tmp / "again" / "benchmark.md").read_text() == (tmp / "report" / "benchmark.md").read_text()
    assert len(list((tmp / "again").glob("*/rounds.json"))) == 8


def test_the_benchmark_copies_round_records_with_paths_relative_to_their_campaign(tmp_path):
    """Round records written before they named files relative to the campaign folder are copied as if they had."""
    from experiments.campaigns.benchmark_surrogate import copy_rounds

    folder = tmp_path / "runs" / "sb-open-s1"
    folder.mkdir(parents=True)
    record = {"rounds": [{"logs": ["lab/r01.log.parquet"], "plan": "lab/r01-plan.csv",
                          "import": {"files": [f"{folder}/lab/r01.log.parquet"], "added": 3,
                                     "quarantine_file": f"{folder}/store/quarantine.csv", "other": "/elsewhere/x"}}]}
    (folder / "rounds.json").write_text(json.dumps(record))
    copy_rounds(folder, tmp_path / "copy.json")
    (copied,) = json.loads((tmp_path / "copy.json").read_text())["rounds"]
    assert copied["import"] == {"files": ["lab/r01.log.parquet"], "added": 3,
                                "quarantine_file": "store/quarantine.csv", "other": "/elsewhere/x"}
    assert copied["logs"] == ["lab/r01.log.parquet"] and copied["plan"] == "lab/r01-plan.csv"


def test_the_benchmark_report_from_a_file_that_is_not_its_result_is_one_clear_error(tmp_path):
    from experiments.campaigns.benchmark_surrogate import report_from_json

    (tmp_path / "other.json").write_text('{"seeds": [1]}')
    with pytest.raises(SystemExit, match=r"other.json: not a result of this benchmark \(no arms, runs"):
        report_from_json(tmp_path / "other.json", tmp_path / "report", tmp_path)
    with pytest.raises(SystemExit, match="cannot read it as JSON"):
        report_from_json(tmp_path / "missing.json", tmp_path / "report", tmp_path)
    assert not (tmp_path / "report").exists()
