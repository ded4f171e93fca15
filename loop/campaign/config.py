"""Campaign configs: one strict TOML file per campaign.

Every key, with its default (relative paths are relative to the config file)::

    name = "demo"                  # the campaign folder <out>/<name> and the Optuna study prefix
    description = ""
    seed = 0
    mode = "closed_loop"           # or "open_loop": random sampler, no surrogate, every design tested
    rounds = 3
    trials_per_round = 16          # screening trials asked per round (open loop: = designs_per_round)
    promote = 6                    # best screening trials re-optimised at the full fidelity per round
    designs_per_round = 3          # designs sent to the lab per round (<= promote)
    out = "runs"                   # default: runs/ under the current folder (loop.defaults.RUNS_ROOT), where
                                   # `campaign status NAME` looks; a value given is relative to the config file
    storage = "journal"            # journal file in the campaign folder, "journal:PATH", or an RDB URL
                                   # without a password in any form (user info or a query parameter such as
                                   # ?password=): loop.campaign.secrets says where the password comes from

    [cost]                         # the TO cost (fem.optim.optimize.Settings: cost, n, A, B, E_id, penalty_weight)
    kind = "lin"
    n = 1.0

    [optimize]                     # other fem.optim.optimize.Settings fields, for both fidelity levels
    max_iter = 100

    [fidelity.screening]           # required: the scene of the trials, and [optimize] overrides
    scene = "../scenes/gripper_4mm.toml"
    max_iter = 40
    [fidelity.full]                # optional (default: the screening level): promoted designs
    scene = "../scenes/gripper.toml"
    # level = "4mm"                # a named fidelity level (fem.fidelity.levels: 2d, 4mm, 2mm, 1mm) built from
                                   # `scene` as its 3D base; its iteration cap unless max_iter is given
    # pressure = "darcy"           # with level: "darcy" (default) or "fixed" (the sealed-membrane load)

    [space]                        # loop.campaign.space.SearchSpace
    layers = [1, 4]
    units = [2, 8]
    # cost_n = [1.0, 4.0]; [space.limits] A-30 = [0.15, 0.3]

    [sampler]
    kind = "tpe"                   # tpe | cmaes | nsga2 | random; other keys go to the Optuna sampler
                                   # (tpe: n_startup_trials, multivariate, ...; nsga2: population_size, ...)
    [acquisition]
    kind = "ucb"                   # ucb: mean + kappa std; ei: expected improvement; mean
    kappa = 1.0
    xi = 0.0                       # ei: improvement margin (N)
    prior = "cost"                 # before a surrogate exists: "cost" (-TO cost) or "closing" (closing D, mm)
    objectives = ["sphere"]        # "OBJECT", "OBJECT@robust" (mean over the plan's poses),
                                   # "OBJECT@durable" (at the durability cycle); several: multi-objective
    [surrogate]
    init = "default"               # the model round 1 starts from: "default" (shipped), "PATH[:vN]" (a registry),
                                   # or "none" (cold start); see loop.campaign.pretrained
    update = "correct"             # after each lab round: "correct" (a shrunk linear correction of the model's
                                   # predictions, seconds; loop.campaign.adapter), "refit" (retrain on every log,
                                   # minutes) or "none" (frozen); default "correct" with a model, else "refit"
    gate = "rank"                  # "rank": the surrogate scores a round only while it ranks the tested designs
                                   # no worse than the prior (loop.campaign.gate); "off": whenever there is one
    belief_weight = 10.0           # the model card's offline rank correlations count as this many designs
    data = []                      # refit: offline pairs (folders of experiments/surrogate/make_pairs.py) that
                                   # join the campaign's own in every refit
    kind = "gradient_boosting"     # refit: paper_linear | gradient_boosting | deep_ensemble
    folds = 5
    metric = "rmse"
    min_gain = 0.0
    response = false               # refit: also learn from the designs' actuated response and contact features
                                   # (gripforge lab respond; written for every design the loop meets)
    # [surrogate.params] ...       refit: model parameters

    [lab]
    backend = "virtual"            # or "rig": plan files out, log files in
    objects = ["sphere"]
    repeats = 3
    poses = "centre"               # loop.lab.plan.select_poses: all | translations | rotations | centre | [0, 5]
    vacuum_kPa = -74.0
    durability_cycles = 0          # 0: no durability retest
    config = ""                    # virtual: a TOML with [virtual_lab]; or inline [lab.virtual]
    outbox = "rig/outbox"          # rig: plan files go here (relative to the campaign folder)
    inbox = "rig/inbox"            # rig: log files named <plan_id>*.{csv,parquet,jsonl} are read from here
    poll_s = 10.0
    wait_s = 0.0                   # rig: how long `campaign run` waits for the logs (0: write the plan, stop)

    [selection]
    diversity = true               # greedy max-min Hamming distance among the promoted designs

Reading is strict: an unknown key, a wrong type or a value out of range is a
:class:`loop.errors.LoopError` that names the key (``fidelity.full.scene``).
Every number anywhere in the file (``[optimize]``, ``[space]``, ``[lab.virtual]``,
``[surrogate.params]`` included) must be finite and within :data:`MAX_MAGNITUDE`
(``seed``: an integer in [0, 2**32)); ``nan``, ``inf`` or ``-1e300`` name their key.
"""

from __future__ import annotations

import math
import os
import re
from collections.abc import Mapping
from dataclasses import dataclass, field, replace
from pathlib import Path
from typing import Any

from fem.config import ConfigTable
from loop.campaign.secrets import check_url, redact
from loop.campaign.space import SearchSpace
from loop.defaults import RUNS_ROOT
from loop.errors import LoopError

__all__ = ["ACQUISITIONS", "BACKENDS", "MAX_MAGNITUDE", "MODES", "PRIORS", "SAMPLERS", "AcquisitionConfig",
           "CampaignConfig",
           "Fidelity", "LabConfig", "Objective", "SamplerConfig", "SurrogateConfig", "load_config", "resolve_storage"]

MODES = ("closed_loop", "open_loop")
SAMPLERS = ("tpe", "cmaes", "nsga2", "random")
ACQUISITIONS = ("ucb", "ei", "mean")
PRIORS = ("cost", "closing")
#: What a campaign does to its surrogate after each lab round (loop.campaign.retraining).
UPDATES = ("correct", "refit", "none")
#: Whether the surrogate must out-rank the prior before it scores (loop.campaign.gate).
GATES = ("rank", "off")
BACKENDS = ("virtual", "rig")
OBJECTIVE_KINDS = ("force", "robust", "durable")
_NAME = re.compile(r"^[A-Za-z0-9][A-Za-z0-9_.\-]*$")
#: The largest magnitude of a number in a campaign config: no count, time, force, pressure or parameter of a
#: campaign comes near it, and a value beyond it (``-1e300``) would overflow a score or hang a loop.
MAX_MAGNITUDE = 1e9
#: The seed is an integer in [0, SEED_LIMIT) (NumPy's and Optuna's samplers take 32-bit seeds).
SEED_LIMIT = 2**32
_TOP = {"name", "description", "seed", "mode", "rounds", "trials_per_round", "promote", "designs_per_round", "out",
        "storage", "cost", "optimize", "fidelity", "space", "sampler", "acquisition", "surrogate", "lab", "selection"}
_COST_KEYS = {"kind": "cost", "n": "n", "A": "A", "B": "B", "E_id": "E_id", "penalty_weight": "penalty_weight"}
_SAMPLER_OPTIONS = {
    "tpe": {"n_startup_trials", "n_ei_candidates", "multivariate", "group", "constant_liar", "consider_endpoints",
            "prior_weight"},
    "cmaes": {"n_startup_trials", "sigma0", "restart_strategy", "popsize", "consider_pruned_trials", "with_margin"},
    "nsga2": {"population_size", "mutation_prob", "crossover_prob", "swapping_prob"},
    "random": set(),
}


# --- small typed readers ---------------------------------------------------------------
# --- the parts -----------------------------------------------------------------------------
@dataclass(frozen=True)
class Fidelity:
    """One fidelity level: a scene and the optimiser settings used on it."""

    name: str
    scene_path: Path
    settings: Any  # fem.optim.optimize.Settings
    level: str | None = None
    pressure: str | None = None

    def load_scene(self) -> Any:
        """The scene of this level: ``scene_path`` itself, or fidelity level ``level`` built from it as base."""
        from fem.fidelity.levels import level_scene_dict
        from fem.scene import load_scene, scene_from_dict

        if self.level is None:
            return load_scene(self.scene_path)
        return scene_from_dict(level_scene_dict(self.level, self.scene_path, self.pressure))

    def identity(self) -> dict[str, Any]:
        """What names the level in a run folder's digest: the level and pressure model, when given."""
        return {} if self.level is None else {"level": self.level, "pressure": self.pressure or "darcy"}

    def as_dict(self) -> dict[str, Any]:
        import hashlib

        digest = hashlib.sha256(self.scene_path.read_bytes()).hexdigest() if self.scene_path.is_file() else None
        return {"name": self.name, "scene": str(self.scene_path), "scene_sha256": digest,
                "level": self.level, "pressure": self.pressure, "settings": self.settings.as_dict()}


@dataclass(frozen=True)
class SamplerConfig:
    """An Optuna sampler: ``kind`` and its keyword options."""

    kind: str = "tpe"
    options: dict[str, Any] = field(default_factory=dict)


@dataclass(frozen=True)
class Objective:
    """One objective: the retention force of ``object`` at the centre (``force``), over the plan's poses
    (``robust``) or at the durability cycle (``durable``); always maximised."""

    object: str
    kind: str = "force"

    @property
    def name(self) -> str:
        return self.object if self.kind == "force" else f"{self.object}@{self.kind}"

    @classmethod
    def parse(cls, text: Any, where: str) -> Objective:
        from loop.lab.schema import OBJECTS

        if not isinstance(text, str):
            raise LoopError(f"{where}: an objective is a string such as 'sphere' or 'cube@robust', got {text!r}")
        obj, _, kind = text.partition("@")
        kind = kind or "force"
        if obj not in OBJECTS or kind not in OBJECTIVE_KINDS:
            raise LoopError(f"{where}: objective {text!r}; use OBJECT[@KIND] with OBJECT in {sorted(OBJECTS)} and "
                            f"KIND in {list(OBJECTIVE_KINDS)}")
        return cls(obj, kind)


@dataclass(frozen=True)
class AcquisitionConfig:
    """How a design is scored: the surrogate's acquisition, or the prior before any surrogate."""

    kind: str = "ucb"
    kappa: float = 1.0
    xi: float = 0.0
    prior: str = "cost"
    objectives: tuple[Objective, ...] = (Objective("sphere"),)

    @property
    def multi_objective(self) -> bool:
        return len(self.objectives) > 1


@dataclass(frozen=True)
class SurrogateConfig:
    """The surrogate retrained after every lab round (``enabled`` is False in the open loop)."""

    kind: str = "gradient_boosting"
    params: dict[str, Any] = field(default_factory=dict)
    folds: int = 5
    metric: str = "rmse"
    min_gain: float = 0.0
    enabled: bool = True
    response: bool = False
    init: Any = None  # loop.campaign.pretrained.InitModel, or None for a cold start
    update: str = "refit"
    gate: str = "rank"
    belief_weight: float = 10.0
    data: tuple[Path, ...] = ()

    def as_dict(self) -> dict[str, Any]:
        return {"kind": self.kind, "params": dict(self.params), "folds": self.folds, "metric": self.metric,
                "min_gain": self.min_gain, "enabled": self.enabled,
                "init": None if self.init is None else self.init.identity(), "update": self.update,
                "gate": self.gate, "belief_weight": self.belief_weight,
                **({"response": True} if self.response else {}),
                **({"data": [str(p) for p in self.data]} if self.data else {})}


@dataclass(frozen=True)
class LabConfig:
    """The lab rounds: the test plan and the backend that answers it."""

    backend: str = "virtual"
    objects: tuple[str, ...] = ("sphere",)
    repeats: int = 3
    poses: str | tuple[int, ...] = "centre"
    vacuum_kPa: float = -74.0
    durability_cycles: int | None = None
    virtual: Any = None  # loop.lab.virtual_config.VirtualLabConfig
    outbox: str = "rig/outbox"
    inbox: str = "rig/inbox"
    poll_s: float = 10.0
    wait_s: float = 0.0


@dataclass(frozen=True)
class CampaignConfig:
    """A resolved campaign config (build it with :func:`load_config`)."""

    name: str
    source: Path
    description: str
    mode: str
    seed: int
    rounds: int
    trials_per_round: int
    promote: int
    designs_per_round: int
    out_root: Path
    storage: str
    screening: Fidelity
    full: Fidelity
    space: SearchSpace
    sampler: SamplerConfig
    acquisition: AcquisitionConfig
    surrogate: SurrogateConfig
    lab: LabConfig
    diversity: bool = True

    @property
    def campaign_dir(self) -> Path:
        return self.out_root / self.name

    @property
    def open_loop(self) -> bool:
        return self.mode == "open_loop"

    @property
    def two_levels(self) -> bool:
        """True when promoted designs are re-optimised on another level than the trials."""
        return (self.full.scene_path != self.screening.scene_path or self.full.settings != self.screening.settings
                or self.full.identity() != self.screening.identity())

    def storage_spec(self) -> str:
        """The storage: an RDB URL, or ``journal:<absolute path>``."""
        return resolve_storage(self.storage, self.campaign_dir)

    def as_dict(self) -> dict[str, Any]:
        """The resolved config as JSON-ready values (recorded in ``campaign.json``)."""
        lab = self.lab
        return {
            "name": self.name, "source": str(self.source), "description": self.description, "mode": self.mode,
            "seed": self.seed, "rounds": self.rounds, "trials_per_round": self.trials_per_round,
            "promote": self.promote, "designs_per_round": self.designs_per_round, "out": str(self.out_root),
            "storage": redact(self.storage), "screening": self.screening.as_dict(), "full": self.full.as_dict(),
            "space": self.space.as_dict(), "sampler": {"kind": self.sampler.kind, **self.sampler.options},
            "acquisition": {"kind": self.acquisition.kind, "kappa": self.acquisition.kappa,
                            "xi": self.acquisition.xi, "prior": self.acquisition.prior,
                            "objectives": [o.name for o in self.acquisition.objectives]},
            "surrogate": self.surrogate.as_dict(),
            "lab": {"backend": lab.backend, "objects": list(lab.objects), "repeats": lab.repeats,
                    "poses": lab.poses if isinstance(lab.poses, str) else list(lab.poses),
                    "vacuum_kPa": lab.vacuum_kPa, "durability_cycles": lab.durability_cycles,
                    "virtual": None if lab.virtual is None else lab.virtual.as_dict(), "outbox": lab.outbox,
                    "inbox": lab.inbox, "poll_s": lab.poll_s, "wait_s": lab.wait_s},
            "selection": {"diversity": self.diversity},
        }


def resolve_storage(storage: str, campaign_dir: Path) -> str:
    """``'journal'`` (the campaign folder's ``optuna.journal``), ``'journal:PATH'`` or an RDB URL, resolved."""
    return f"journal:{Path(campaign_dir) / 'optuna.journal'}" if storage == "journal" else storage


# --- reading ---------------------------------------------------------------------------
def _settings(table: dict, where: str, src: Path) -> Any:
    from fem.errors import FemError
    from fem.optim.optimize import Settings

    try:
        return Settings.from_dict(table, where)
    except (FemError, TypeError) as exc:
        raise LoopError(f"{src}: {exc}") from None


def _fidelities(top: ConfigTable, base: Path, seed: int) -> tuple[Fidelity, Fidelity]:
    from fem.optim.optimize import Settings

    cost = top.sub("cost")
    cost.check(set(_COST_KEYS))
    common: dict[str, Any] = {_COST_KEYS[k]: v for k, v in cost.data.items()}
    opt = top.sub("optimize")
    fields_ = set(Settings.__dataclass_fields__)
    level_keys = fields_ - {"cost", "n", "A", "B", "E_id", "seed"}
    opt.check(level_keys)
    common.update(opt.data)
    fid = top.sub("fidelity")
    fid.check({"screening", "full"})
    if "screening" not in fid.data:
        raise LoopError(f"{top.source}: fidelity.screening is missing; give [fidelity.screening] scene = 'scene.toml'")
    levels = {}
    for name in ("screening", "full"):
        if name not in fid.data:
            continue
        t = fid.sub(name)
        t.check({"scene", "level", "pressure"} | level_keys)
        scene = (base / t.get("scene", str)).resolve()
        if not scene.is_file():
            raise t.fail("scene", f"= {t.data['scene']!r}: {scene} does not exist")
        lv, pressure = _level(t, name, scene)
        values = {**common, **{k: v for k, v in t.data.items() if k not in ("scene", "level", "pressure")},
                  "seed": seed}
        if lv is not None and "max_iter" not in values:
            values["max_iter"] = lv.max_iter
        settings = _settings(values, f"fidelity.{name}", top.source)
        if pressure == "fixed" and settings.cost in ("lin", "exp"):
            raise t.fail("pressure", f"= 'fixed' has no Darcy model, so cost {settings.cost!r} (an energy-loss "
                         "penalty) is undefined; use [cost] kind = 'unpen' or 'compliance', or pressure = 'darcy'")
        levels[name] = Fidelity(name, scene, settings, None if lv is None else lv.name, pressure)
    screening = levels["screening"]
    full = levels.get("full") or replace(screening, name="full")
    return screening, full


def _level(t: ConfigTable, name: str, scene: Path) -> tuple[Any, str | None]:
    """The named fidelity level of ``[fidelity.<name>]`` (None when it names none) and its pressure model.

    The level is built from ``scene`` as its 3D base, here once, so that a wrong base or level fails
    when the config is read rather than in the first trial. The lab tests the full level's designs
    on the 3D gripper, so that level must be 3D.
    """
    from fem.errors import FemError
    from fem.fidelity.levels import LEVELS, PRESSURE_MODELS, get_level, level_scene_dict

    if "level" not in t.data:
        if "pressure" in t.data:
            raise t.fail("pressure", "needs a level (pressure models belong to fem.fidelity levels); add level = "
                         f"one of {list(LEVELS)}")
        return None, None
    lv = get_level(t.choice("level", tuple(LEVELS)))
    pressure = t.choice("pressure", PRESSURE_MODELS, None) if "pressure" in t.data else None
    if name == "full" and lv.dimension != 3:
        raise t.fail("level", f"= {lv.name!r}: the lab tests the full level's designs on the 3D gripper; choose a "
                     "3D level (4mm, 2mm or 1mm) for fidelity.full, and 2d for fidelity.screening only")
    try:
        level_scene_dict(lv.name, scene, pressure)
    except FemError as exc:
        raise t.fail("scene", f"= {t.data['scene']!r} cannot be the base of level {lv.name!r}: {exc}") from None
    return lv, pressure


def _sampler(top: ConfigTable, open_loop: bool, n_objectives: int) -> SamplerConfig:
    t = top.sub("sampler")
    default = "random" if open_loop else "tpe"
    kind = t.choice("kind", SAMPLERS, default)
    t.check({"kind"} | _SAMPLER_OPTIONS[kind])
    if open_loop and kind != "random":
        raise t.fail("kind", f"= {kind!r}: the open loop draws designs at random; drop sampler.kind or use 'random'")
    if kind == "cmaes" and n_objectives > 1:
        raise t.fail("kind", "= 'cmaes' is single-objective; use 'nsga2' or 'tpe' for several objectives")
    options = {k: v for k, v in t.data.items() if k != "kind"}
    for k, v in options.items():
        if not isinstance(v, (int, float, bool, str)):
            raise t.fail(k, f"must be a number, bool or string, got {v!r}")
    return SamplerConfig(kind, options)


def _acquisition(top: ConfigTable, lab_objects: tuple[str, ...], durability: int | None) -> AcquisitionConfig:
    t = top.sub("acquisition")
    t.check({"kind", "kappa", "xi", "prior", "objectives"})
    kind = t.choice("kind", ACQUISITIONS, "ucb")
    kappa = t.get("kappa", float, 1.0)
    if kappa < 0:
        raise t.fail("kappa", f"must be >= 0, got {kappa}")
    xi = t.get("xi", float, 0.0)
    prior = t.choice("prior", PRIORS, "cost")
    raw = t.get("objectives", list, [lab_objects[0]])
    if not raw:
        raise t.fail("objectives", "is empty; name at least one, e.g. ['sphere']")
    objectives = tuple(Objective.parse(o, f"{t.source}: {t.key('objectives')}") for o in raw)
    for o in objectives:
        if o.object not in lab_objects:
            raise t.fail("objectives", f"name {o.object!r}, which lab.objects {list(lab_objects)} does not test")
        if o.kind == "durable" and durability is None:
            raise t.fail("objectives", f"{o.name!r} needs lab.durability_cycles > 0")
    if len({o.name for o in objectives}) != len(objectives):
        raise t.fail("objectives", f"{raw} lists an objective twice")
    return AcquisitionConfig(kind, kappa, xi, prior, objectives)


def _surrogate(top: ConfigTable, open_loop: bool, base: Path, screening: Fidelity, full: Fidelity
               ) -> SurrogateConfig:
    from loop.campaign.pretrained import check_pair, resolve_init
    from surrogate.base import MODEL_KINDS
    from surrogate.registry import METRICS

    t = top.sub("surrogate")
    if "min_cv_r2" in t.data:
        raise t.fail("min_cv_r2", "was replaced by the rank-correlation gate: remove it (gate = \"rank\", the "
                                  "default, or gate = \"off\")")
    t.check({"kind", "params", "folds", "metric", "min_gain", "response", "init", "update", "gate",
             "belief_weight", "data"})
    kind = t.choice("kind", tuple(sorted(MODEL_KINDS)), "gradient_boosting")
    params = t.get("params", dict, {})
    folds = t.positive("folds", 5)
    if folds < 2:
        raise t.fail("folds", f"must be at least 2, got {folds}")
    metric = t.choice("metric", tuple(sorted(METRICS)), "rmse")
    min_gain = t.get("min_gain", float, 0.0)
    given = t.get("init", str, "none" if open_loop else "default")
    if open_loop and given != "none":
        raise t.fail("init", f"= {given!r}: the open loop uses no surrogate; remove it")
    where = f"{t.prefix}{t.key('init')}"
    init = resolve_init(given, base, where)
    if init is not None:
        check_pair(init, screening, full, where)
    update = t.choice("update", UPDATES, "correct" if init is not None else "refit")
    if update == "correct" and init is None:
        raise t.fail("update", '= "correct" corrects a pretrained model: give init, or use update = "refit"')
    gate = t.choice("gate", GATES, "rank")
    belief_weight = t.get("belief_weight", float, 10.0)
    if belief_weight < 0:
        raise t.fail("belief_weight", f"must be >= 0 (designs), got {belief_weight}")
    data = []
    for i, entry in enumerate(t.get("data", list, [])):
        folder = (base / entry).resolve() if isinstance(entry, str) else None
        if folder is None or not (folder / "designs").is_dir() or not _pair_logs(folder):
            raise t.fail("data", f"[{i}] = {entry!r}: give folders written by experiments/surrogate/make_pairs.py "
                                 "(each with designs/ and logs/pairs/*.parquet), relative to the config file")
        data.append(folder)
    if data and update != "refit":
        raise t.fail("data", f'joins the campaign\'s own pairs in a refit: set update = "refit" (it is {update!r})')
    return SurrogateConfig(kind, dict(params), folds, metric, min_gain, enabled=not open_loop,
                           response=t.get("response", bool, False), init=init, update=update, gate=gate,
                           belief_weight=belief_weight, data=tuple(data))


def _pair_logs(folder: Path) -> list[Path]:
    """The pairs logs of a folder written by ``experiments/surrogate/make_pairs.py``."""
    return sorted((folder / "logs" / "pairs").glob("*.parquet"))


def _lab(top: ConfigTable, base: Path) -> LabConfig:
    from loop.lab.plan import select_poses
    from loop.lab.schema import LIMITS, OBJECTS
    from loop.lab.virtual_config import load_config as load_virtual

    t = top.sub("lab")
    t.check({"backend", "objects", "repeats", "poses", "vacuum_kPa", "durability_cycles", "config", "virtual",
             "outbox", "inbox", "poll_s", "wait_s"})
    backend = t.choice("backend", BACKENDS, "virtual")
    objects = t.get("objects", list, ["sphere"])
    if not objects or any(o not in OBJECTS for o in objects) or len(set(objects)) != len(objects):
        raise t.fail("objects", f"= {objects}: choose distinct objects from {sorted(OBJECTS)}")
    repeats = t.positive("repeats", 3)
    poses = t.get("poses", (str, list), "centre")
    try:
        select_poses(poses)
    except LoopError as exc:
        raise t.fail("poses", f"= {poses!r}: {exc}") from None
    vacuum = t.get("vacuum_kPa", float, -74.0)
    lo, hi, hint = LIMITS["vacuum_kPa"]
    if not lo <= vacuum <= hi:
        raise t.fail("vacuum_kPa", f"= {vacuum}: {hint}")
    durability = t.get("durability_cycles", int, 0)
    if durability < 0:
        raise t.fail("durability_cycles", f"must be >= 0 (0: no retest), got {durability}")
    config_path = t.get("config", str, "")
    inline = t.get("virtual", dict, {})
    virtual = None
    if backend == "virtual":
        path = (base / config_path) if config_path else None
        try:
            virtual = load_virtual(path, **inline)
        except (LoopError, TypeError) as exc:
            raise LoopError(f"{t.source}: lab.virtual / lab.config: {exc}") from None
    elif config_path or inline:
        raise t.fail("backend", "= 'rig' takes no virtual-lab parameters (lab.config, [lab.virtual])")
    poll = t.get("poll_s", float, 10.0)
    wait = t.get("wait_s", float, 0.0)
    if poll <= 0 or wait < 0:
        raise t.fail("poll_s" if poll <= 0 else "wait_s", "must be positive (wait_s: >= 0)")
    return LabConfig(backend, tuple(objects), repeats, poses if isinstance(poses, str) else tuple(poses), vacuum,
                     durability or None, virtual, t.get("outbox", str, "rig/outbox"), t.get("inbox", str, "rig/inbox"),
                     poll, wait)


def _storage(top: ConfigTable, base: Path) -> str:
    value = top.get("storage", str, "journal")
    if value == "journal":
        return value
    if value.startswith("journal:"):
        path = value[len("journal:"):]
        if not path:
            raise top.fail("storage", "= 'journal:' needs a file path, e.g. 'journal:optuna.journal'")
        return f"journal:{(base / path).resolve()}"
    if re.match(r"^[a-z][a-z0-9+]*://", value):
        return check_url(value, f"{top.source}: storage")  # no password, any form
    raise top.fail("storage", f"= {value!r}; give 'journal', 'journal:PATH' or an RDB URL such as "
                              "'sqlite:///campaign.db' or 'postgresql://user@host/db'")


def _check_limits(space: SearchSpace, scene_path: Path, src: Path) -> None:
    """Every material of ``[space.limits]`` must be a material of the scene."""
    if not space.limits:
        return
    from fem.output.io import read_toml

    mats = read_toml(scene_path, "scene file").get("materials", [])
    names = [m.get("name") for m in mats if isinstance(m, Mapping)]
    bad = sorted(set(space.limits) - set(names))
    if bad:
        raise LoopError(f"{src}: space.limits names {bad}, which are not materials of {scene_path} ({names})")


def _check_numbers(value: Any, key: str, src: Path) -> None:
    """Every number below ``value`` finite and within :data:`MAX_MAGNITUDE`; the seed in [0, 2**32)."""
    if isinstance(value, Mapping):
        for k, v in value.items():
            _check_numbers(v, f"{key}.{k}" if key else str(k), src)
    elif isinstance(value, list):
        for i, v in enumerate(value):
            _check_numbers(v, f"{key}[{i}]", src)
    elif isinstance(value, (int, float)) and not isinstance(value, bool):
        if key == "seed":
            if isinstance(value, int) and not 0 <= value < SEED_LIMIT:
                raise LoopError(f"{src}: seed = {value}: give an integer in [0, {SEED_LIMIT}), e.g. seed = 0")
            return
        if not math.isfinite(value):
            raise LoopError(f"{src}: {key} = {value!r} is not a finite number; give a finite value (or drop "
                            f"{key.rsplit('.', 1)[-1]} for its default)")
        if abs(value) > MAX_MAGNITUDE:
            raise LoopError(f"{src}: {key} = {value!r} is beyond any sensible value (|x| <= {MAX_MAGNITUDE:g}); "
                            "check the number (a typo in the exponent?)")


def load_config(path: str | os.PathLike[str]) -> CampaignConfig:
    """Read a campaign config strictly (see the module docstring for every key).

    Raises
    ------
    LoopError
        For a missing file, invalid TOML, an unknown key or a bad value; the message names the key.
    """
    from fem.errors import FemError
    from fem.output.io import read_toml

    src = Path(path)
    try:
        data = read_toml(src, "campaign config")
    except FemError as exc:
        raise LoopError(str(exc)) from None
    top = ConfigTable(data, "", LoopError, src)
    top.check(_TOP)
    _check_numbers(data, "", src)
    base = src.parent
    name = top.get("name", str)
    if not _NAME.match(name):
        raise top.fail("name", f"= {name!r}: use letters, digits, '_', '-' or '.' (it names a folder)")
    mode = top.choice("mode", MODES, "closed_loop")
    open_loop = mode == "open_loop"
    seed = top.get("seed", int, 0)
    rounds = top.positive("rounds", 3)
    designs = top.positive("designs_per_round", 3)
    trials = top.positive("trials_per_round", designs if open_loop else 16)
    promote = top.positive("promote", trials if open_loop else max(designs, min(trials, 2 * designs)))
    if open_loop and (trials != designs or promote != designs):
        raise top.fail("trials_per_round", f"= {trials}, promote = {promote}: the open loop tests every design, so "
                                           f"both must equal designs_per_round ({designs}); leave them out")
    if promote > trials:
        raise top.fail("promote", f"= {promote} exceeds trials_per_round = {trials}")
    if designs > promote:
        raise top.fail("designs_per_round", f"= {designs} exceeds promote = {promote} (the lab batch is chosen "
                                            "among the promoted designs)")
    screening, full = _fidelities(top, base, seed)
    try:
        space = SearchSpace.from_dict(top.get("space", dict, {}))
    except LoopError as exc:
        raise LoopError(f"{src}: {exc}") from None
    _check_limits(space, screening.scene_path, src)
    lab = _lab(top, base)
    acquisition = _acquisition(top, lab.objects, lab.durability_cycles)
    sampler = _sampler(top, open_loop, len(acquisition.objectives))
    surrogate = _surrogate(top, open_loop, base, screening, full)
    sel = top.sub("selection")
    sel.check({"diversity"})
    out = top.get("out", str, None)
    if out is not None and not out.strip():
        raise top.fail("out", "is empty; give a folder (relative to the config file), or drop it for runs/ under "
                              "the current folder")
    out_root = (Path.cwd() / RUNS_ROOT).resolve() if out is None else (base / out).resolve()
    return CampaignConfig(name, src.resolve(), top.get("description", str, ""), mode, seed, rounds, trials, promote,
                          designs, out_root, _storage(top, base), screening, full, space, sampler, acquisition,
                          surrogate, lab, sel.get("diversity", bool, True))
