"""A tiny gripper-like scene as TOML text, and helpers shared by the loop tests."""

from __future__ import annotations

import tomllib
from pathlib import Path

import numpy as np

from loop import cli


def tiny_scene_toml(shape=(6, 4, 10), h: float | tuple[float, ...] = 2.0, symmetry: bool = True) -> str:
    """The paper's gripper in miniature: vacuum on top (clamped), atmosphere on the other outer faces."""
    size = f"{h}" if isinstance(h, float) else "[" + ", ".join(str(float(v)) for v in h) + "]"
    return f"""
name = "tiny_gripper"
dimension = 3
symmetry = {'["xmin"]' if symmetry else '[]'}

[grid]
shape = [{', '.join(str(n) for n in shape)}]
element_size_mm = {size}

[elasticity]
poisson = 0.45
penalty = 3.0
emin_ratio = 1e-4
solver = "direct"

[[materials]]
name = "A-30"
limit = 0.3

[[materials]]
name = "A-85"
limit = 0.2

[[materials]]
name = "A-95"
limit = 0.1

[filter]
radius_mm = 3.0

[darcy]
eta = 0.3
beta = 8.0

[[pressure]]
where = "xmax | ymin | ymax | zmin"
value_MPa = 0.0

[[pressure]]
where = "zmax"
value_MPa = -1.5e-4

[[supports]]
where = "zmax"

[output]
where = "zmin & xmax"
direction = [1.0, 0.0, 0.0]
closing_sign = -1.0
"""


def tiny_scene_dict(**kwargs) -> dict:
    return tomllib.loads(tiny_scene_toml(**kwargs))


def write_set_config(folder: Path, name: str = "lin", seed: int = 7, designs: int = 3, max_iter: int = 5,
                     init: str = "cppn", extra: str = "") -> Path:
    """A set config beside a tiny scene file, output root ``folder/runs``."""
    folder.mkdir(parents=True, exist_ok=True)
    (folder / "tiny.toml").write_text(tiny_scene_toml())
    path = folder / f"{name}.toml"
    path.write_text(f"""
name = "{name}"
label = "{name} (test)"
seed = {seed}
designs = {designs}
stride = 5
init = "{init}"
out = "runs"
level = "tiny"
{extra}
[levels]
tiny = "tiny.toml"

[optimize]
cost = "lin"
n = 1.0
max_iter = {max_iter}
checkpoint_every = 2
""")
    return path


def fields_from_map(material_map: np.ndarray, m: int = 3) -> np.ndarray:
    """Cascade variables ``r_n = [map >= n]`` whose thresholded material map is ``material_map``."""
    return np.stack([(material_map >= n).astype(float) for n in range(1, m + 1)])


def gripforge(monkeypatch, argv: list[str]) -> int:
    """``gripforge ARGV`` with this work's command modules registered."""
    monkeypatch.setattr(cli, "COMMAND_MODULES", ("loop.commands.export", "loop.commands.baseline"))
    return cli.main(argv)
