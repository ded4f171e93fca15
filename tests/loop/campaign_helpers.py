"""Tiny campaigns for the tests: the paper's gripper domain on very coarse grids, a few trials of a few iterations."""

from __future__ import annotations

import re
from functools import cache
from pathlib import Path

ROOT = Path(__file__).resolve().parents[2]


@cache
def _gripper_text() -> str:
    return (ROOT / "experiments" / "scenes" / "gripper.toml").read_text()


def coarse_gripper_toml(h: float, name: str) -> str:
    """``experiments/scenes/gripper.toml`` on hexes of ``h`` mm (filter radius 1.5 h), as TOML text."""
    n = (round(50 / h), round(50 / h), round(100 / h))
    text = re.sub(r"(?ms)^\[grid\].*?(?=^\[)", f"[grid]\nshape = [{n[0]}, {n[1]}, {n[2]}]\nelement_size_mm = {h}\n\n",
                  _gripper_text(), count=1)
    text = re.sub(r"(?m)^radius_mm = .*$", f"radius_mm = {1.5 * h}", text, count=1)
    return re.sub(r'(?m)^name = "gripper"$', f'name = "{name}"', text, count=1)


CONFIG = """
name = "{name}"
seed = {seed}
rounds = {rounds}
trials_per_round = 3
promote = 2
designs_per_round = 2
out = "out"
{top}
[cost]
kind = "lin"

[optimize]
max_iter = 3
checkpoint_every = 1

[fidelity.screening]
scene = "screen.toml"

[fidelity.full]
scene = "full.toml"
max_iter = 3

[space]
layers = [1, 2]
units = [2, 3]

[sampler]
n_startup_trials = 2

[surrogate]
kind = "paper_linear"
min_cv_r2 = "off"  # two tested designs a round: no surrogate earns a positive R^2; these test the machinery

[lab]
repeats = 2
{lab}
"""


def write_campaign(folder: Path, name: str = "tiny", rounds: int = 2, seed: int = 3, top: str = "",
                   lab: str = "") -> Path:
    """A campaign config beside two coarse scenes (screening 4 x 4 x 8, full 5 x 5 x 10 hexes)."""
    folder.mkdir(parents=True, exist_ok=True)
    (folder / "screen.toml").write_text(coarse_gripper_toml(12.5, "gripper_12mm"))
    (folder / "full.toml").write_text(coarse_gripper_toml(10.0, "gripper_10mm"))
    path = folder / f"{name}.toml"
    path.write_text(CONFIG.format(name=name, seed=seed, rounds=rounds, top=top, lab=lab))
    return path
