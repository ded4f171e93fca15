"""The configuration of one open-loop baseline set: its TOML file, read and checked.

See :mod:`loop.baseline.run` for what a set is and runs; this module holds what both the runner and the report
(:mod:`loop.baseline.report`) read: :class:`SetConfig`, :func:`load_config` and the set's scene.
"""

from __future__ import annotations

import os
import re
from dataclasses import dataclass, field, replace
from functools import cache
from pathlib import Path
from typing import Any

from fem.config import ConfigTable
from fem.errors import FemError
from fem.optim.optimize import Settings
from fem.output.io import read_toml
from loop.errors import LoopError

INITS = ("cppn", "uniform")
_NAME = re.compile(r"^[A-Za-z0-9][A-Za-z0-9_.\-]*$")
_TOP_KEYS = {"name", "label", "description", "seed", "designs", "stride", "init", "out", "level", "scene", "levels",
             "optimize", "cppn"}
_CPPN_KEYS = {"units", "weight_std", "bias_std", "coord_scale", "activations"}


@dataclass(frozen=True)
class SetConfig:
    """A resolved set config (build it with :func:`load_config`).

    Attributes
    ----------
    name, label : str
        Folder name of the set and its legend label.
    source : Path
        The config file.
    level : str
        Fidelity level (a key of the config's ``levels``), also a folder name.
    scene_path : Path
        Scene file of that level.
    settings : Settings
        Optimiser settings (``seed`` set to the set's seed).
    seed, designs, stride : int
        Set seed, number of designs, schedule stride (``ii = stride * d``).
    init : {'cppn', 'uniform'}
    out_root : Path
        Output root; the set lives in ``out_root / level / name``.
    cppn : dict
        Keyword arguments of :func:`loop.design.cppn.random_genome`.
    """

    name: str
    label: str
    source: Path
    level: str
    scene_path: Path
    settings: Settings
    seed: int
    designs: int
    stride: int
    init: str
    out_root: Path
    cppn: dict = field(default_factory=dict)

    @property
    def level_dir(self) -> Path:
        return self.out_root / self.level

    @property
    def set_dir(self) -> Path:
        return self.level_dir / self.name

    def design_dir(self, d: int) -> Path:
        return self.set_dir / f"design_{d:02d}"

    def as_dict(self) -> dict[str, Any]:
        return {"name": self.name, "label": self.label, "source": str(self.source), "level": self.level,
                "scene": str(self.scene_path), "settings": self.settings.as_dict(), "seed": self.seed,
                "designs": self.designs, "stride": self.stride, "init": self.init, "out": str(self.out_root),
                "cppn": dict(self.cppn), "genome_rule": "genome_for_design(stride * d, default_rng([seed, d]), **cppn)"}


def load_config(path: str | os.PathLike[str], level: str | None = None, init: str | None = None,
                out: str | os.PathLike[str] | None = None) -> SetConfig:
    """Read a set config strictly (an unknown key is an error).

    Parameters
    ----------
    path : path-like
        The TOML file.
    level : str, optional
        Override of the config's ``level`` (a key of ``levels``).
    init : {'cppn', 'uniform'}, optional
        Override of ``init``; ``'uniform'`` on a CPPN config names the set
        ``<name>-uniform`` so that it lands beside, not over, the CPPN set.
    out : path-like, optional
        Override of the output root (relative to the working directory).
    """
    src = Path(path)
    top = ConfigTable(read_toml(src, "set config"), "", LoopError, src)
    top.check(_TOP_KEYS)
    base = src.parent
    name = top.get("name", str)
    if not _NAME.match(name):
        raise LoopError(f"{src}: name {name!r} must be letters, digits, '_', '-' or '.' (it names a folder)")
    label = top.get("label", str, name)
    top.get("description", str, "")
    seed = top.get("seed", int)
    designs = top.positive("designs")
    stride = top.positive("stride", 5)
    cfg_init = top.get("init", str, "cppn")
    init = cfg_init if init is None else init
    for where, value in (("init", cfg_init), ("--init", init)):
        if value not in INITS:
            raise LoopError(f"{src}: {where} = {value!r}; choose one of {INITS}")
    if init == "uniform" and cfg_init != "uniform":
        name, label = f"{name}-uniform", f"{label} (uniform start)"
    levels, default_level = _levels(top)
    level = default_level if level is None else level
    if level not in levels:
        raise LoopError(f"{src}: level {level!r} is not among its levels {sorted(levels)}; add it to [levels]")
    if not _NAME.match(level):
        raise LoopError(f"{src}: level name {level!r} must be letters, digits, '_', '-' or '.' (it names a folder)")
    scene_path = (base / levels[level]).resolve()
    if not scene_path.is_file():
        raise LoopError(f"{src}: the scene of level {level!r}, {scene_path}, does not exist")
    table = dict(top.get("optimize", dict, {}))
    if "seed" in table:
        raise LoopError(f"{src}: put the seed at the top level (seed = ...), not in [optimize]")
    try:
        settings = Settings.from_dict(table)
    except FemError as exc:
        raise LoopError(f"{src}: {exc}") from None
    cppn_table = top.sub("cppn")
    cppn_table.check(_CPPN_KEYS)
    cppn = cppn_table.data
    out_root = Path(out) if out is not None else base / top.get("out", str)
    return SetConfig(name, label, src.resolve(), level, scene_path, replace(settings, seed=seed), seed, designs,
                     stride, init, out_root.resolve(), cppn)


def _levels(top: ConfigTable) -> tuple[dict[str, str], str]:
    """Levels (name -> scene path) and the default level's name."""
    src = top.source
    if "scene" in top.data and "levels" in top.data:
        raise LoopError(f"{src}: give 'scene' (one level) or a [levels] table, not both")
    if "scene" in top.data:
        level = top.get("level", str, "default")
        return {level: top.get("scene", str)}, level
    levels = top.get("levels", dict, None)
    if not levels:
        raise LoopError(f"{src}: name the scene: scene = 'scene.toml', or [levels] with one scene file per level")
    for key, value in levels.items():
        if not isinstance(value, str):
            raise LoopError(f"{src}: levels.{key} must be the path of a scene file, got {value!r}")
    level = top.get("level", str, next(iter(levels)))
    return dict(levels), level


@cache
def set_scene(path: Path) -> Any:
    """The scene of a set (loaded once per process)."""
    from fem.scene import load_scene

    return load_scene(path)
