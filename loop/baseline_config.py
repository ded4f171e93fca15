"""The configuration of one open-loop baseline set: its TOML file, read and checked.

See :mod:`loop.baseline` for what a set is and runs; this module holds what both the runner and the report
(:mod:`loop.baseline_report`) read: :class:`SetConfig`, :func:`load_config` and the set's scene.
"""

from __future__ import annotations

import os
import re
from dataclasses import dataclass, field, replace
from functools import cache
from pathlib import Path
from typing import Any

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
        Keyword arguments of :func:`loop.cppn.random_genome`.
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


def _get(data: dict, key: str, kind: type | tuple, where: Path, default: Any = ...) -> Any:
    if key not in data:
        if default is ...:
            raise LoopError(f"{where}: '{key}' is missing")
        return default
    value = data[key]
    kinds = kind if isinstance(kind, tuple) else (kind,)
    if not isinstance(value, kinds) or (isinstance(value, bool) and bool not in kinds):
        raise LoopError(f"{where}: '{key}' must be {getattr(kind, '__name__', kind)}, got {value!r}")
    return value


def _positive(data: dict, key: str, where: Path, default: Any = ...) -> int:
    value = _get(data, key, int, where, default)
    if value < 1:
        raise LoopError(f"{where}: '{key}' must be a positive integer, got {value}")
    return value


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
    data = read_toml(src, "set config")
    unknown = sorted(set(data) - _TOP_KEYS)
    if unknown:
        raise LoopError(f"{src}: unknown key(s) {unknown}; valid keys are {sorted(_TOP_KEYS)}")
    base = src.parent
    name = _get(data, "name", str, src)
    if not _NAME.match(name):
        raise LoopError(f"{src}: name {name!r} must be letters, digits, '_', '-' or '.' (it names a folder)")
    label = _get(data, "label", str, src, name)
    _get(data, "description", str, src, "")
    seed = _get(data, "seed", int, src)
    designs = _positive(data, "designs", src)
    stride = _positive(data, "stride", src, 5)
    cfg_init = _get(data, "init", str, src, "cppn")
    init = cfg_init if init is None else init
    for where, value in (("init", cfg_init), ("--init", init)):
        if value not in INITS:
            raise LoopError(f"{src}: {where} = {value!r}; choose one of {INITS}")
    if init == "uniform" and cfg_init != "uniform":
        name, label = f"{name}-uniform", f"{label} (uniform start)"
    levels, default_level = _levels(data, src)
    level = default_level if level is None else level
    if level not in levels:
        raise LoopError(f"{src}: level {level!r} is not among its levels {sorted(levels)}; add it to [levels]")
    if not _NAME.match(level):
        raise LoopError(f"{src}: level name {level!r} must be letters, digits, '_', '-' or '.' (it names a folder)")
    scene_path = (base / levels[level]).resolve()
    if not scene_path.is_file():
        raise LoopError(f"{src}: the scene of level {level!r}, {scene_path}, does not exist")
    table = dict(_get(data, "optimize", dict, src, {}))
    if "seed" in table:
        raise LoopError(f"{src}: put the seed at the top level (seed = ...), not in [optimize]")
    try:
        settings = Settings.from_dict(table)
    except FemError as exc:
        raise LoopError(f"{src}: {exc}") from None
    cppn = dict(_get(data, "cppn", dict, src, {}))
    bad = sorted(set(cppn) - _CPPN_KEYS)
    if bad:
        raise LoopError(f"{src}: unknown key(s) {bad} in [cppn]; valid keys are {sorted(_CPPN_KEYS)}")
    out_root = Path(out) if out is not None else base / _get(data, "out", str, src)
    return SetConfig(name, label, src.resolve(), level, scene_path, replace(settings, seed=seed), seed, designs,
                     stride, init, out_root.resolve(), cppn)


def _levels(data: dict, src: Path) -> tuple[dict[str, str], str]:
    """Levels (name -> scene path) and the default level's name."""
    if "scene" in data and "levels" in data:
        raise LoopError(f"{src}: give 'scene' (one level) or a [levels] table, not both")
    if "scene" in data:
        level = _get(data, "level", str, src, "default")
        return {level: _get(data, "scene", str, src)}, level
    levels = _get(data, "levels", dict, src, None)
    if not levels:
        raise LoopError(f"{src}: name the scene: scene = 'scene.toml', or [levels] with one scene file per level")
    for key, value in levels.items():
        if not isinstance(value, str):
            raise LoopError(f"{src}: levels.{key} must be the path of a scene file, got {value!r}")
    level = _get(data, "level", str, src, next(iter(levels)))
    return dict(levels), level




@cache
def set_scene(path: Path) -> Any:
    """The scene of a set (loaded once per process)."""
    from fem.scene import load_scene

    return load_scene(path)
