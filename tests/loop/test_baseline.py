"""gripforge baseline: a tiny set in parallel, tables, skip and resume, seeds, diversity, Pareto plot."""

from __future__ import annotations

import contextlib
import csv
import json
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import psutil
import pytest

import fem.optim.optimize
from fem.output.progress import Progress
from fem.scene import load_scene as scene_of
from loop.baseline.run import design_genome, initial_variables, load_config, parse_designs, run_set
from loop.design.cppn import Genome, layers_for_design
from loop.errors import LoopError
from tests.loop.tiny import gripforge, write_set_config

PNG = b"\x89PNG\r\n\x1a\n"
SUCCESS = ("converged", "max_iter", "stalled")


@pytest.fixture(scope="module")
def cppn_set(tmp_path_factory):
    """Three CPPN-seeded designs of a tiny scene, two worker processes, five iterations each."""
    folder = tmp_path_factory.mktemp("baseline")
    cfg = load_config(write_set_config(folder))
    return cfg, run_set(cfg, workers=2, log=None)


def test_a_set_writes_its_table_with_one_row_per_design(cppn_set):
    cfg, report = cppn_set
    assert sorted(report.ran) == [0, 1, 2] and report.skipped == []
    assert [o.status for o in report.outcomes] == ["max_iter"] * 3  # 5 iterations, each better than its start
    with open(cfg.set_dir / "table.csv") as fh:
        rows = list(csv.DictReader(fh))
    assert [int(r["design"]) for r in rows] == [0, 1, 2]
    assert {"status", "cost", "SE_mJ", "D_mm", "EL", "sealed", "vol_A-30", "vol_A-85", "vol_A-95",
            "seconds"} <= set(rows[0])
    for r in rows:
        assert float(r["SE_mJ"]) > 0 and float(r["D_mm"]) != 0 and r["sealed"] in ("True", "False")
        assert 0 < float(r["vol_A-30"]) < 1
    md = (cfg.set_dir / "table.md").read_text().splitlines()
    body = [ln for ln in md if ln.startswith("| ") and not ln.startswith("| design")]
    assert len(body) == 3 and body[0].startswith("| 0 | 1 | max_iter |")  # design 0 has one hidden layer
    assert any(ln.startswith("Diversity of all finished designs (n = 3") for ln in md)
    summary = json.loads((cfg.set_dir / "summary.json").read_text())
    assert summary["finished"] == 3 and summary["counts"] == {"max_iter": 3} and len(summary["points"]) == 3


def test_the_table_and_summary_are_in_the_paper_terms(cppn_set):
    """Table 1's columns (the paper's cost, SE without spring, EL in W, D/SE) and the paper's failure, counted."""
    cfg, _ = cppn_set
    with open(cfg.set_dir / "table.csv") as fh:
        rows = list(csv.DictReader(fh))
    for r in rows:
        result = json.loads((cfg.design_dir(int(r["design"])) / "result.json").read_text())
        assert float(r["EL_W"]) == pytest.approx(1e9 * float(r["EL"]), rel=1e-12)
        assert float(r["SE_struct_mJ"]) + float(r["spring_mJ"]) == pytest.approx(float(r["SE_mJ"]), rel=1e-12)
        assert float(r["paper_cost"]) == pytest.approx(result["paper"]["cost"], rel=1e-12)
        assert float(r["D_over_SE"]) == pytest.approx(abs(float(r["D_mm"])) / float(r["SE_struct_mJ"]), rel=1e-12)
        assert r["returned_initial"] in ("True", "False") and 0 <= float(r["topology_change"]) <= 1
    summary = json.loads((cfg.set_dir / "summary.json").read_text())
    assert summary["returned_initial_known"] == 3
    assert summary["returned_initial_topology"] == sum(r["returned_initial"] == "True" for r in rows)
    md = (cfg.set_dir / "table.md").read_text()
    assert "| returned initial | cost | paper cost | SE (mJ) | D (mm) | EL (W) | D/SE (mm/mJ) |" in md
    assert "returned the initial topology (the paper's failure)" in md


@pytest.mark.parametrize("name, cost", [("unpen", "unpen"), ("lin", "lin"), ("exp_n1", "exp"), ("exp_n2", "exp"),
                                        ("exp_n4", "exp")])
def test_the_paper_reading_configs_use_the_paper_scene_and_fixed_penalty(name, cost):
    path = Path(__file__).resolve().parents[2] / "experiments" / "paper" / "reading" / f"{name}.toml"
    cfg = load_config(path)
    assert (cfg.name, cfg.settings.cost, cfg.level, cfg.scene_path.name) == (name, cost, "2mm", "gripper_paper.toml")
    assert cfg.set_dir.parts[-3:] == ("paper-reading", "2mm", name)
    if cost == "lin":
        assert (cfg.settings.B, cfg.settings.E_id) == (1e-9, 0.0)  # 1 W and 0 W in the model's units
    if cost == "exp":
        assert cfg.settings.B == pytest.approx(1643.7e-9) and cfg.settings.A == pytest.approx(1643.7)


def test_each_design_folder_holds_run_genome_and_pictures(cppn_set):
    cfg, _ = cppn_set
    scene = scene_of(cfg.scene_path)
    for d in range(3):
        ddir = cfg.design_dir(d)
        for name in ("result.json", "config.json", "design.npz", "history.csv", "design.vti"):
            assert (ddir / name).is_file(), name
        for name in ("pattern.png", "overview.png"):
            assert (ddir / name).read_bytes()[:8] == PNG
        assert not (ddir / "checkpoint.npz").exists()
        assert Genome.from_json((ddir / "genome.json").read_text()) == design_genome(cfg, d)
        origin = json.loads((ddir / "baseline.json").read_text())
        assert origin["rng"] == f"numpy.random.default_rng([7, {d}])" and origin["wall_seconds"] > 0
        # rerunning one design alone gives the very same start: the genome depends on (seed, d) only
        with np.load(ddir / "design.npz") as data:
            np.testing.assert_array_equal(data["x_init"], initial_variables(cfg, scene, d)[0])
    assert (cfg.set_dir / "sheet.png").read_bytes()[:8] == PNG


def test_a_rerun_skips_finished_designs(cppn_set):
    cfg, _ = cppn_set
    stamps = {d: (cfg.design_dir(d) / "result.json").stat().st_mtime_ns for d in range(3)}
    again = run_set(cfg, workers=2, log=None)
    assert again.ran == [] and again.skipped == [0, 1, 2]
    assert {d: (cfg.design_dir(d) / "result.json").stat().st_mtime_ns for d in range(3)} == stamps
    assert len(again.rows) == 3


def test_designs_differ_between_designs_and_seeds(cppn_set, tmp_path):
    cfg, report = cppn_set
    maps = []
    for d in range(3):
        with np.load(cfg.design_dir(d) / "design.npz") as data:
            maps.append(data["material_map"])
    assert all(not np.array_equal(maps[i], maps[j]) for i, j in ((0, 1), (0, 2), (1, 2)))
    other = load_config(write_set_config(tmp_path, seed=8, designs=1))
    run_set(other, workers=1, log=None)
    with np.load(other.design_dir(0) / "design.npz") as data:
        assert np.abs(data["x_init"] - initial_variables(cfg, scene_of(cfg.scene_path), 0)[0]).max() > 0.1
        assert np.mean(data["material_map"] != maps[0]) > 0.05


def test_cppn_diversity_exceeds_the_uniform_start(cppn_set, tmp_path):
    cfg, report = cppn_set
    uniform = load_config(write_set_config(tmp_path), init="uniform")
    assert uniform.name == "lin-uniform" and uniform.level_dir == tmp_path / "runs" / "tiny"
    u = run_set(uniform, designs=[0, 1], workers=1, log=None)
    assert [r["status"] for r in u.rows] == ["max_iter", "max_iter"]
    du, dc = u.diversity["all"], report.diversity["all"]
    assert du["n_designs"] == 2 and du["hamming"] == 0.0 and du["jaccard"] == 0.0 and du["r1_rms"] < 1e-8
    assert dc["n_designs"] == 3 and dc["hamming"] > 0.05 and dc["jaccard"] > 0.2 and dc["r1_rms"] > 0.05


def test_pareto_plot_covers_every_set_of_the_level(cppn_set, tmp_path):
    cfg, _ = cppn_set
    assert (cfg.level_dir / "pareto.png").read_bytes()[:8] == PNG
    # a second set beside it joins the level's Pareto plot and set table
    second = load_config(write_set_config(tmp_path, name="exp", designs=1), out=cfg.out_root)
    run_set(second, workers=1, log=None)
    sets = (cfg.level_dir / "sets.md").read_text()
    assert "| lin | lin (test) | cppn | 3/3 |" in sets and "| exp | exp (test) | cppn | 1/1 |" in sets
    assert (cfg.level_dir / "pareto.png").read_bytes()[:8] == PNG


class _Interrupt(Progress):
    """A silent progress reporter that stops the run like Ctrl-C after iteration ``at``."""

    def __init__(self, at: int | None, seen: list[int]) -> None:
        super().__init__(None, enabled=False)
        self.at, self.seen = at, seen

    def update(self, iteration: int, **metrics) -> None:
        self.seen.append(iteration)
        if iteration == self.at:
            raise KeyboardInterrupt


def test_a_half_finished_design_resumes_from_its_checkpoint(tmp_path, monkeypatch):
    cfg = load_config(write_set_config(tmp_path, designs=1, max_iter=6))  # checkpoint every 2 iterations
    real = fem.optim.optimize.optimize
    seen: list[int] = []

    def optimize(scene, x0, settings, out_dir=None, progress=True, model=None, stop_at=None):
        return real(scene, x0, settings, out_dir=out_dir, progress=_Interrupt(stop_at, seen), model=model)

    monkeypatch.setattr(fem.optim.optimize, "optimize", lambda *a, **k: optimize(*a, **k, stop_at=5))
    with pytest.raises(KeyboardInterrupt):
        run_set(cfg, workers=1, log=None)
    ddir = cfg.design_dir(0)
    assert (ddir / "checkpoint.npz").is_file() and not (ddir / "result.json").exists()
    monkeypatch.setattr(fem.optim.optimize, "optimize", lambda *a, **k: optimize(*a, **k, stop_at=None))
    report = run_set(cfg, workers=1, log=None)
    assert seen == [1, 2, 3, 4, 5, 5, 6]  # the second session starts after the checkpoint of iteration 4
    assert report.ran == [0] and report.rows[0]["iterations"] == 6


def test_finished_designs_of_other_settings_are_refused(cppn_set, tmp_path):
    cfg, _ = cppn_set
    changed = load_config(write_set_config(tmp_path, max_iter=9), out=cfg.out_root)
    with pytest.raises(LoopError, match="design_00 was finished with other settings"):
        run_set(changed, workers=1, log=None)


def test_config_and_command_line_mistakes_are_one_line_errors(tmp_path, monkeypatch, capsys):
    path = write_set_config(tmp_path, extra='colour = "red"')
    assert gripforge(monkeypatch, ["baseline", str(path)]) == 2
    err = capsys.readouterr().err
    assert err.count("\n") == 1 and "unknown key(s) ['colour']" in err
    good = write_set_config(tmp_path / "good")
    for argv, words in ((["--designs", "2-7"], "designs 0-2"), (["--level", "fine"], "level 'fine'"),
                        (["--workers", "0"], "--workers 0")):
        assert gripforge(monkeypatch, ["baseline", str(good), *argv]) == 2
        err = capsys.readouterr().err
        assert err.count("\n") == 1 and words in err, err
    assert parse_designs("0-2,5", 20) == [0, 1, 2, 5] and parse_designs(None, 3) == [0, 1, 2]


def test_twenty_designs_span_the_paper_schedule_two_per_layer_count(tmp_path):
    cfg = load_config(write_set_config(tmp_path, designs=20))
    layers = [design_genome(cfg, d).n_layers for d in range(20)]
    assert layers == [layers_for_design(5 * d) for d in range(20)] == [n for n in range(1, 11) for _ in (0, 1)]


@pytest.mark.parametrize("name, cost, n", [("unpen", "unpen", 1.0), ("lin", "lin", 1.0), ("exp_n1", "exp", 1.0),
                                           ("exp_n2", "exp", 2.0), ("exp_n4", "exp", 4.0)])
def test_the_paper_configs_name_five_sets_at_two_levels(name, cost, n):
    path = Path(__file__).resolve().parents[2] / "experiments" / "paper" / f"{name}.toml"
    for level, shape in (("2mm", (25, 25, 50)), ("4mm", (12, 12, 25))):
        cfg = load_config(path, level=level)
        assert (cfg.name, cfg.settings.cost, cfg.settings.n, cfg.designs, cfg.stride) == (name, cost, n, 20, 5)
        scene = scene_of(cfg.scene_path)
        assert scene.grid.shape == shape and scene.grid.lengths == (50.0, 50.0, 100.0)
        assert cfg.set_dir.parts[-3:] == ("paper", level, name)
    assert load_config(path).level == "2mm"


@pytest.mark.skipif(not sys.platform.startswith("linux"), reason="the parent-death signal is Linux's prctl")
def test_killing_the_set_process_ends_its_workers(tmp_path):
    """A set killed by its own process (here SIGKILL: no handler of it runs) must not leave its workers running."""
    config = write_set_config(tmp_path / "set", designs=2, max_iter=400)
    script = ("from loop.baseline.run import load_config, run_set\n"
              f"run_set(load_config({str(config)!r}), workers=2, log=None)\n")
    parent = subprocess.Popen([sys.executable, "-c", script], cwd=Path(__file__).resolve().parents[2])
    workers: list[psutil.Process] = []
    try:
        deadline = time.monotonic() + 120
        while time.monotonic() < deadline and len(workers) < 2:
            time.sleep(0.5)
            workers = [c for c in psutil.Process(parent.pid).children() if "spawn_main" in " ".join(c.cmdline())]
        assert len(workers) == 2, "the set did not start two workers"
        first = next(iter((tmp_path / "set" / "runs").rglob("checkpoint.npz")), None)
        while first is None and time.monotonic() < deadline:  # the workers are optimising
            time.sleep(0.5)
            first = next(iter((tmp_path / "set" / "runs").rglob("checkpoint.npz")), None)
        parent.kill()
        parent.wait(timeout=30)
        _, alive = psutil.wait_procs(workers, timeout=30)
        assert not alive, f"workers still running after their set was killed: {[p.pid for p in alive]}"
    finally:
        if parent.poll() is None:
            parent.kill()
        for worker in workers:  # orphaned if the test failed: no longer children of this process
            with contextlib.suppress(psutil.NoSuchProcess):
                worker.kill()
