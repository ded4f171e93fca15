"""The three peer first-iteration values of docs/peer-checks.md, section 1, through `gripforge analyze`."""

from __future__ import annotations

import json
from pathlib import Path

import pytest

from loop.cli import main

SCENES = Path(__file__).resolve().parents[2] / "experiments" / "scenes"

REFERENCE = {
    "topress_arch": 3.283753e6,  # Kumar & Langelaar, TOPress (2D Darcy arch)
    "topress3d_base": 8.306023e6,  # Kumar, TOPress3D base problem
    "top3d_cantilever": 28354.78,  # Liu & Tovar, top3d cantilever
}


@pytest.mark.parametrize("solver", ["scene", "mg"])
@pytest.mark.parametrize("name", sorted(REFERENCE))
def test_first_iteration_compliance_matches_peer_code(name: str, solver: str, capsys: pytest.CaptureFixture) -> None:
    """With the scene's own solver, and with the multigrid CG chosen on the command line (``--solver mg``; these
    grids have fewer dofs than its ``coarse_max``, so its hierarchy is one factorised level and CG: several levels
    are checked in ``test_multigrid.py``)."""
    choice = ["--solver", solver] if solver != "scene" else []
    code = main(["analyze", str(SCENES / f"{name}.toml"), "--json", *choice])
    out = json.loads(capsys.readouterr().out)
    assert code == 0
    assert out["converged"]
    if solver == "mg":
        assert all(s["method"].startswith("mg:") for s in out["solves"])
    assert out["strain_energy"] == pytest.approx(REFERENCE[name], rel=1e-6)
    for key in ("output_displacement_mm", "energy_loss", "volume_fractions", "solves"):
        assert key in out
