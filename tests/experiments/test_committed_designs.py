"""Committed results name designs that are committed too, and the analysis reproduces them.

Every committed result of a named design under ``experiments/`` commits the design beside it
(``design_<dd>/design.npz``, the variables ``x`` only, compressed), so that::

    gripforge analyze experiments/scenes/gripper_4mm.toml --json \
        --design experiments/paper/results/4mm/lin/design_03/design.npz

reproduces the design's ``result.json`` and its row of the set's ``table.csv``. One sealed design of the
linear set is re-analysed here through the command line, and its cost recomputed with the settings its
``set.json`` records; the others are checked for shape only. Committed reports hold no absolute path.
"""

from __future__ import annotations

import csv
import json
import os
import re
import subprocess
import sys
from functools import cache
from pathlib import Path
from typing import Any

import numpy as np
import pytest

ROOT = Path(__file__).resolve().parents[2]
EXPERIMENTS = ROOT / "experiments"
RESULTS_4MM = EXPERIMENTS / "paper" / "results" / "4mm"
LIN = RESULTS_4MM / "lin"

#: The design re-analysed: a sealed design of the linear set.
DESIGN = 3

#: Agreement of the re-analysis with the committed values: the elastic solve is a single-precision PARDISO
#: factorisation refined to a backward error of about 1e-9, so a fresh analysis of the design the run ended
#: with agrees with the run's own final analysis in SE and D to about 1e-9 (relative), not to the last bit.
RTOL = 1e-7

#: The 4 mm sets whose every design is committed.
SETS_4MM = ("unpen", "lin", "exp_n1", "exp_n2", "exp_n4", "lin-uniform")


def _table(set_dir: Path) -> list[dict[str, str]]:
    with (set_dir / "table.csv").open(newline="") as fh:
        return list(csv.DictReader(fh))


def _json(path: Path) -> Any:
    return json.loads(path.read_text())


def _row(set_dir: Path, design: int) -> dict[str, str]:
    (row,) = [r for r in _table(set_dir) if int(r["design"]) == design]
    return row


@cache
def _scene(path: str) -> Any:
    from fem.scene import load_scene

    return load_scene(ROOT / path)


def _design_files() -> list[Path]:
    return sorted(EXPERIMENTS.rglob("design.npz"))


def _set_json_of(npz: Path) -> Path:
    """The ``set.json`` of the set a design folder belongs to (``<set>/design_<dd>/design.npz``)."""
    return npz.parent.parent / "set.json"


def _analyze(scene: str, npz: Path) -> dict:
    """``gripforge analyze SCENE --design NPZ --json`` from the repository root, one BLAS thread."""
    env = {**os.environ, "OMP_NUM_THREADS": "1", "MKL_NUM_THREADS": "1", "OPENBLAS_NUM_THREADS": "1"}
    proc = subprocess.run([sys.executable, "-m", "loop.cli", "analyze", scene, "--design", str(npz.relative_to(ROOT)),
                           "--json"], cwd=ROOT, env=env, capture_output=True, text=True, timeout=900)
    assert proc.returncode == 0, proc.stderr
    return json.loads(proc.stdout)


@pytest.fixture(scope="module")
def analysed() -> dict[str, Any]:
    """``gripforge analyze <the set's scene> --design <design.npz> --json`` on the chosen design."""
    return _analyze(_json(LIN / "set.json")["scene"], LIN / f"design_{DESIGN:02d}" / "design.npz")


def test_the_chosen_design_is_a_sealed_linear_design():
    row = _row(LIN, DESIGN)
    result = _json(LIN / f"design_{DESIGN:02d}" / "result.json")
    assert row["sealed"] == "True" and result["sealing"]["sealed"] is True
    assert result["status"] == row["status"] and row["status"] in ("converged", "max_iter", "stalled")
    assert _json(LIN / "set.json")["settings"]["cost"] == "lin"


@pytest.mark.slow
def test_analyze_reproduces_the_committed_table_row_and_result(analysed):
    row = _row(LIN, DESIGN)
    result = _json(LIN / f"design_{DESIGN:02d}" / "result.json")
    assert analysed["converged"] is True
    assert analysed["scene"] == result["scene"]
    for key, column in (("strain_energy_mJ", "SE_mJ"), ("output_displacement_mm", "D_mm"), ("energy_loss", "EL")):
        assert analysed[key] == pytest.approx(float(row[column]), rel=RTOL, abs=0), key
        assert analysed[key] == pytest.approx(result[key], rel=RTOL, abs=0), key
    fractions = list(result["volume_fractions"].values())
    assert analysed["volume_fractions"] == pytest.approx(fractions, rel=1e-12)


@pytest.mark.slow
def test_the_cost_the_set_used_reproduces_the_committed_cost(analysed):
    """The set's settings (``set.json``) resolved as the optimiser resolves them, at the committed design."""
    from fem.analysis import Evaluation, Model
    from fem.optim.optimize import Settings
    from fem.physics.costs import CostFunction

    set_info = _json(LIN / "set.json")
    result = _json(LIN / f"design_{DESIGN:02d}" / "result.json")
    scene = _scene(set_info["scene"])
    # None is "automatic" in set.json; a settings table leaves the key out instead
    settings = Settings.from_dict({k: v for k, v in set_info["settings"].items() if v is not None})
    model = Model(scene)
    cost = CostFunction(settings.cost, settings.n, settings.A, settings.B, settings.E_id, scene.output.closing_sign,
                        settings.penalty_weight)
    # automatic E_id: the all-solid design's loss; automatic B: scaled at the scene's uniform design
    reference = model.evaluate(scene.uniform_design(), gradients=())
    sealed_loss = model.energy_loss(np.ones((scene.n_materials, scene.grid.n_elements)))
    cost = cost.resolve(reference, sealed_loss, reference)
    recorded = result["cost_function"]
    assert cost.kind == recorded["kind"] and cost.n == recorded["n"]
    assert cost.B == pytest.approx(recorded["B"], rel=RTOL)
    assert cost.E_id == pytest.approx(recorded["E_id"], rel=RTOL)

    with np.load(LIN / f"design_{DESIGN:02d}" / "design.npz") as data:
        x = np.array(data["x"])
    ev: Evaluation = model.evaluate(x, gradients=cost.gradients)
    value, _ = cost.value_and_gradient(ev)
    assert ev.strain_energy_mJ == pytest.approx(analysed["strain_energy_mJ"], rel=RTOL)
    assert value == pytest.approx(float(_row(LIN, DESIGN)["cost"]), rel=RTOL, abs=0)
    assert value == pytest.approx(result["cost"], rel=RTOL, abs=0)


def test_every_committed_design_loads_with_its_scenes_grid_shape():
    files = _design_files()
    assert files, "no design.npz under experiments/"
    for npz in files:
        set_json = _set_json_of(npz)
        assert set_json.is_file(), f"{npz.relative_to(ROOT)}: no set.json names its scene"
        scene = _scene(_json(set_json)["scene"])
        with np.load(npz, allow_pickle=False) as data:
            assert sorted(data.files) == ["x"], npz
            x = data["x"]
        assert x.dtype == np.float64, npz
        assert x.shape == (scene.n_materials, *scene.grid.shape), npz
        assert np.all((x >= 0) & (x <= 1)), npz


@pytest.mark.parametrize("name", SETS_4MM)
def test_every_4mm_table_row_has_its_design_and_result(name):
    set_dir = RESULTS_4MM / name
    rows = _table(set_dir)
    set_info = _json(set_dir / "set.json")
    assert set_info["level"] == "4mm"
    assert len(rows) == (3 if set_info["init"] == "uniform" else set_info["designs"])
    for row in rows:
        ddir = set_dir / f"design_{int(row['design']):02d}"
        assert (ddir / "design.npz").is_file(), ddir
        result = _json(ddir / "result.json")
        assert result["status"] == row["status"]
        assert result["cost"] == pytest.approx(float(row["cost"]), rel=1e-12)
        assert result["strain_energy_mJ"] == pytest.approx(float(row["SE_mJ"]), rel=1e-12)
    folders = sorted(p.name for p in set_dir.glob("design_*"))
    assert folders == [f"design_{int(r['design']):02d}" for r in rows]


# --- the paper reading at the paper mesh ---------------------------------------------------------------------
PAPER = EXPERIMENTS / "paper"
#: The paper reading's committed designs re-analysed: the first look's design 0 and, of every committed 2 mm set of
#: the reading, one design (the design number is the set's position in READING_SETS: each set a different start).
READING_SETS = ("unpen", "lin", "exp_n1", "exp_n2", "exp_n4")
#: Agreement the issue asks of ``gripforge analyze`` against a committed row (the solvers agree to about 1e-8).
READING_RTOL = 1e-6


def _reading_cases() -> list[tuple[Path, int]]:
    cases = [(PAPER / "reading" / "first-look", 0)]
    base = PAPER / "results" / "paper-reading" / "2mm"
    return cases + [(base / name, i) for i, name in enumerate(READING_SETS) if (base / name / "set.json").is_file()]


@pytest.mark.slow
@pytest.mark.parametrize("set_dir,design", _reading_cases(), ids=lambda v: v.name if isinstance(v, Path) else str(v))
def test_analyze_reproduces_a_paper_reading_design_and_its_paper_terms(set_dir: Path, design: int):
    """SE (the structure's: the reading has no spring), D and EL in W of the committed result, to 1e-6, and the
    paper's cost recomputed from them by hand (``-5 delta / SE + EL[W]``, lin; no EL term, unpen)."""
    set_info = _json(set_dir / "set.json")
    assert set_info["scene"] == "experiments/scenes/gripper_paper.toml" and set_info["level"] == "2mm"
    ddir = set_dir / f"design_{design:02d}"
    result = _json(ddir / "result.json")
    analysed = _analyze(set_info["scene"], ddir / "design.npz")
    assert analysed["converged"] is True and analysed["scene"] == result["scene"]
    assert analysed["spring_energy_mJ"] == 0.0 and result["spring_energy_mJ"] == 0.0
    for key in ("strain_energy_mJ", "structural_strain_energy_mJ", "output_displacement_mm",
                "closing_displacement_mm", "energy_loss_W"):
        assert analysed[key] == pytest.approx(result[key], rel=READING_RTOL, abs=0), key
    if (set_dir / "table.csv").is_file():
        row = _row(set_dir, design)
        for key, column in (("structural_strain_energy_mJ", "SE_struct_mJ"), ("output_displacement_mm", "D_mm"),
                            ("energy_loss_W", "EL_W")):
            assert analysed[key] == pytest.approx(float(row[column]), rel=READING_RTOL, abs=0), key
    kind = set_info["settings"]["cost"]
    if kind in ("unpen", "lin"):
        by_hand = -5.0 * analysed["closing_displacement_mm"] / analysed["structural_strain_energy_mJ"]
        if kind == "lin":
            by_hand += analysed["energy_loss_W"] / 1.0
        assert by_hand == pytest.approx(result["paper"]["cost"], rel=READING_RTOL, abs=0)


# --- no absolute paths in committed reports -------------------------------------------------------------------
#: A path of some machine: a POSIX root folder that holds users' or temporary files, or a Windows drive.
_MACHINE_PATH = re.compile(r"(?<![\w.~/-])(?:/(?:home|Users|tmp|work|root|mnt|opt|var|usr|private|scratch|data|srv"
                           r"|media)/|[A-Za-z]:\\)")
_TEXT = (".md", ".csv", ".txt", ".toml", ".py", ".json")


#: A JSON string that is an absolute path: it starts at a POSIX root, a home folder or a Windows drive.
_JSON_ABSOLUTE = re.compile(r'"((?:/|~/|[A-Za-z]:(?:\\\\|/))[^"]*)"')


def _committed(*folders: str) -> list[Path]:
    """Files of ``folders`` in git's index (every file under them outside a git checkout)."""
    try:
        out = subprocess.run(["git", "ls-files", "-z", *folders], cwd=ROOT, capture_output=True, text=True,
                             check=True, timeout=60).stdout
        return [ROOT / p for p in out.split("\0") if p and (ROOT / p).is_file()]
    except (OSError, subprocess.SubprocessError):
        return [p for f in folders for p in (ROOT / f).rglob("*") if p.is_file()]


def test_committed_records_hold_no_absolute_path():
    """JSON records and text reports under experiments/ and datasets/, and the JSON and CSV under docs/.

    (The prose of ``docs/*.md`` may show a user's own folders in an example command line.)
    """
    files = [p for p in _committed("experiments", "datasets") if p.suffix in _TEXT]
    files += [p for p in _committed("docs") if p.suffix in (".json", ".csv")]
    assert any(p.suffix == ".json" for p in files)
    found = []
    for path in files:
        text = path.read_text(errors="replace")
        if path.suffix == ".json":
            found += [(path, m.group(1)) for m in _JSON_ABSOLUTE.finditer(text)]
        found += [(path, m.group(0)) for m in _MACHINE_PATH.finditer(text)]
    assert not found, [(str(p.relative_to(ROOT)), s[:80]) for p, s in found]
