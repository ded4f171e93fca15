"""Tiny campaigns for the tests: the paper's gripper domain on very coarse grids, a few trials of a few iterations."""

from __future__ import annotations

import os
import re
import subprocess
import sys
import textwrap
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
init = "none"      # a cold start: the shipped model was trained for other levels than these coarse ones
update = "refit"
gate = "off"       # two tested designs a round: no rank correlation is defined yet; these test the machinery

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


def counting_optimize(mp, calls: list) -> None:
    """Wrap fem.optim.optimize.optimize (through ``mp.setattr``) so that every call records its run folder's name."""
    import fem.optim.optimize

    real = fem.optim.optimize.optimize

    def counted(scene, x0, settings=None, out_dir=None, **kwargs):
        calls.append(Path(out_dir).name)
        return real(scene, x0, settings, out_dir=out_dir, **kwargs)

    mp.setattr(fem.optim.optimize, "optimize", counted)


KILLER = """
import os, signal, sys
from pathlib import Path
import fem.optim.optimize
from loop import cli

real_save = fem.optim.optimize._Loop.save
folders = []

def save(self, path, *args, **kwargs):
    real_save(self, path, *args, **kwargs)
    name = Path(path).parent.name
    if name not in folders:
        folders.append(name)
    if len(folders) == 2 and self.iteration == 2:
        os.kill(os.getpid(), signal.SIGKILL)  # mid-TO of the second trial, its checkpoint at iteration 2 written

fem.optim.optimize._Loop.save = save
cli.COMMAND_MODULES = ("loop.commands.campaign",)
sys.exit(cli.main(["campaign", "run", sys.argv[1], "--quiet"]))
"""


def run_killed(config: Path, folder: Path, timeout: float = 300) -> subprocess.CompletedProcess:
    """``gripforge campaign run CONFIG`` in a child that SIGKILLs itself mid-TO of the second trial."""
    script = folder / "killer.py"
    script.write_text(textwrap.dedent(KILLER))
    env = {**os.environ, "PYTHONPATH": str(ROOT), "OMP_NUM_THREADS": "1", "MKL_NUM_THREADS": "1"}
    return subprocess.run([sys.executable, str(script), str(config)], env=env, cwd=folder, capture_output=True,
                          text=True, timeout=timeout)
