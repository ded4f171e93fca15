"""The CPPN genome as a define-by-run Optuna search space.

A trial draws, in this order (parameter names in quotes)::

    'schema'            one-choice categorical, loop.design.cppn.SCHEMA (pins the conventions)
    'weight_std'        one-choice categorical, the weight scale sigma_w of the space
    'coord_scale'       s, log-uniform in [s_lo, s_hi]
    'n_layers'          L, integer in [L_lo, L_hi]
    per layer l < L:
      'l{l}.units'      n_l, integer in [n_lo, n_hi]
      per unit u < n_l:
        'l{l}.act{u}'   categorical over the activations
        'l{l}.z{u}_{j}' z, uniform in [-sqrt(3), sqrt(3)], j < n_{l-1}  (n_{-1} = 4 inputs)
        'l{l}.b{u}'     b, uniform in [-sqrt(3) sigma_b, sqrt(3) sigma_b]
    'out.z{j}', 'out.b' the output weights (z) and bias, as above
    'cost_n'            optional: the cost's strain-energy exponent, uniform in [n_lo, n_hi]
    'limit.{material}'  optional: a material's volume limit, uniform in its range

and the genome's weights are the fan-in scaled draws

.. math::

    W_{l,uj} = z_{l,uj} \\, \\sigma_w / \\sqrt{n_{l-1}}, \\qquad
    w^{out}_j = z^{out}_j \\, \\sigma_w / \\sqrt{n_{L-1}}.

A uniform variable on :math:`[-\\sqrt{3}, \\sqrt{3}]` has mean 0 and variance 1,
so the random sampler draws weights and biases with the mean and variance of
:func:`loop.design.cppn.random_genome` (``N(0, sigma_w^2 / n_in)`` and
``N(0, sigma_b^2)``): the open-loop baseline over this space has the paper's
first two moments. The sampler sees bounded, unit-scaled weights whatever the
layer widths, which is what TPE and CMA-ES want.

:func:`genome_from_trial` needs only the trial's ``params`` (the scale
``sigma_w`` is one of them), so any finished trial of any campaign reads back
into the :class:`loop.design.cppn.Genome` that was evaluated, bit for bit: both go
through the same arithmetic on the same stored floats.
"""

from __future__ import annotations

import math
from collections.abc import Mapping, Sequence
from dataclasses import asdict, dataclass, field
from typing import Any, Protocol

from loop.design.cppn import ACTIVATIONS, INPUTS, SCHEMA, Genome
from loop.errors import LoopError

__all__ = ["Z_BOUND", "SearchSpace", "TrialDesign", "design_from_params", "genome_from_trial", "suggest_design"]

#: Half-width of the unit-variance uniform draws.
Z_BOUND = math.sqrt(3.0)


class _Suggests(Protocol):  # the part of optuna.trial.Trial this module uses
    def suggest_int(self, name: str, low: int, high: int) -> int: ...

    def suggest_float(self, name: str, low: float, high: float, *, log: bool = False) -> float: ...

    def suggest_categorical(self, name: str, choices: Sequence[Any]) -> Any: ...


def _pair(value: Any, where: str, kind: type = float, positive: bool = False) -> tuple[Any, Any]:
    ok = (isinstance(value, (list, tuple)) and len(value) == 2
          and all(isinstance(v, (int, float)) and not isinstance(v, bool) for v in value))
    if not ok or (kind is int and not all(isinstance(v, int) for v in value)):
        raise LoopError(f"{where} must be a pair [low, high] of {kind.__name__}s, got {value!r}")
    lo, hi = kind(value[0]), kind(value[1])
    if not (math.isfinite(lo) and math.isfinite(hi)) or lo > hi:
        raise LoopError(f"{where} = {list(value)}: low must not exceed high (and both be finite)")
    if positive and lo <= 0:
        raise LoopError(f"{where} = {list(value)}: both ends must be positive")
    return lo, hi


@dataclass(frozen=True)
class SearchSpace:
    """Bounds of the genome search space (the ``[space]`` table of a campaign config).

    Parameters
    ----------
    layers : (int, int)
        Hidden layers, inclusive range (the paper: 1 to 10).
    units : (int, int)
        Units per hidden layer, inclusive range (the paper: 16).
    activations : tuple of str
        Choices per unit, names of :data:`loop.design.cppn.ACTIVATIONS`.
    weight_std, bias_std : float
        ``sigma_w`` and ``sigma_b`` of the module docstring (as in :func:`loop.design.cppn.random_genome`).
    coord_scale : (float, float)
        Range of the input scale ``s`` (log-uniform).
    cost_n : (float, float) or None
        Range of the cost exponent ``n``; None keeps the config's ``n``.
    limits : dict of str to (float, float)
        Volume-limit range per material name; materials not named keep the scene's limit.
    """

    layers: tuple[int, int] = (1, 4)
    units: tuple[int, int] = (2, 8)
    activations: tuple[str, ...] = tuple(ACTIVATIONS)
    weight_std: float = 2.0
    bias_std: float = 1.0
    coord_scale: tuple[float, float] = (0.5, 8.0)
    cost_n: tuple[float, float] | None = None
    limits: dict[str, tuple[float, float]] = field(default_factory=dict)

    KEYS = ("layers", "units", "activations", "weight_std", "bias_std", "coord_scale", "cost_n", "limits")

    @classmethod
    def from_dict(cls, data: Mapping[str, Any], where: str = "space") -> SearchSpace:
        """Strictly build a space from a table; an unknown key or bad value names ``where.key``."""
        unknown = sorted(set(data) - set(cls.KEYS))
        if unknown:
            raise LoopError(f"unknown key(s) {unknown} in [{where}]; valid keys are {sorted(cls.KEYS)}")
        d = cls()
        layers = _pair(data.get("layers", d.layers), f"{where}.layers", int)
        units = _pair(data.get("units", d.units), f"{where}.units", int)
        for name, (lo, _) in (("layers", layers), ("units", units)):
            if lo < 1:
                raise LoopError(f"{where}.{name} must start at 1 or more, got {lo}")
        acts = data.get("activations", list(d.activations))
        if isinstance(acts, str) or not isinstance(acts, (list, tuple)) or not acts:
            raise LoopError(f"{where}.activations must be a non-empty list of names from {list(ACTIVATIONS)}")
        bad = [a for a in acts if a not in ACTIVATIONS]
        if bad or len(set(acts)) != len(acts):
            raise LoopError(f"{where}.activations {list(acts)}: use distinct names from {list(ACTIVATIONS)}")
        stds = {}
        for name in ("weight_std", "bias_std"):
            v = data.get(name, getattr(d, name))
            if isinstance(v, bool) or not isinstance(v, (int, float)) or not math.isfinite(v) or v < 0:
                raise LoopError(f"{where}.{name} must be a non-negative number, got {v!r}")
            stds[name] = float(v)
        coord = _pair(data.get("coord_scale", d.coord_scale), f"{where}.coord_scale", float, positive=True)
        cost_n = None
        if "cost_n" in data:
            cost_n = _pair(data["cost_n"], f"{where}.cost_n", float, positive=True)
        raw_limits = data.get("limits", {})
        if not isinstance(raw_limits, Mapping):
            raise LoopError(f"{where}.limits must be a table: material name = [low, high]")
        limits = {}
        for name, rng in raw_limits.items():
            lo, hi = _pair(rng, f"{where}.limits.{name}", float, positive=True)
            if hi > 1.0:
                raise LoopError(f"{where}.limits.{name} = {list(rng)}: a volume limit is a fraction in (0, 1]")
            limits[str(name)] = (lo, hi)
        return cls(layers, units, tuple(acts), stds["weight_std"], stds["bias_std"], coord, cost_n, limits)

    def as_dict(self) -> dict[str, Any]:
        out = asdict(self)
        out["limits"] = {k: list(v) for k, v in self.limits.items()}
        return out


@dataclass(frozen=True)
class TrialDesign:
    """What one trial's parameters define: the genome and the optional cost exponent and limits."""

    genome: Genome
    cost_n: float | None = None
    limits: dict[str, float] = field(default_factory=dict)


def _float(trial: _Suggests, name: str, lo: float, hi: float, log: bool = False) -> float:
    if lo == hi:  # a fixed value: still a parameter, so that the trial reads back without the config
        return float(trial.suggest_categorical(name, [lo]))
    return float(trial.suggest_float(name, lo, hi, log=log))


def _int(trial: _Suggests, name: str, lo: int, hi: int) -> int:
    return int(trial.suggest_int(name, lo, hi))


def suggest_design(trial: _Suggests, space: SearchSpace) -> TrialDesign:
    """Draw a genome (and the optional cost exponent and limits) from ``trial``, define-by-run.

    Parameters
    ----------
    trial : optuna.trial.Trial
        Anything with ``suggest_int``, ``suggest_float`` and ``suggest_categorical``.
    space : SearchSpace

    Returns
    -------
    TrialDesign
        Equal to :func:`genome_from_trial` of the trial once it has finished.
    """
    trial.suggest_categorical("schema", [SCHEMA])
    trial.suggest_categorical("weight_std", [space.weight_std])
    _float(trial, "coord_scale", *space.coord_scale, log=True)
    n_layers = _int(trial, "n_layers", *space.layers)
    n_in = len(INPUTS)
    bias = Z_BOUND * space.bias_std
    for li in range(n_layers):
        units = _int(trial, f"l{li}.units", *space.units)
        for u in range(units):
            trial.suggest_categorical(f"l{li}.act{u}", list(space.activations))
            for j in range(n_in):
                _float(trial, f"l{li}.z{u}_{j}", -Z_BOUND, Z_BOUND)
            _float(trial, f"l{li}.b{u}", -bias, bias)
        n_in = units
    for j in range(n_in):
        _float(trial, f"out.z{j}", -Z_BOUND, Z_BOUND)
    _float(trial, "out.b", -bias, bias)
    if space.cost_n is not None:
        _float(trial, "cost_n", *space.cost_n)
    for name, (lo, hi) in space.limits.items():
        _float(trial, f"limit.{name}", lo, hi)
    return design_from_params(trial.params)  # type: ignore[attr-defined]


def design_from_params(params: Mapping[str, Any]) -> TrialDesign:
    """The :class:`TrialDesign` of a trial's ``params`` (see the module docstring for the names).

    A key that fits no field is an error, so params of another space are not
    silently misread.
    """
    p = dict(params)
    try:
        sigma = float(p.pop("weight_std"))
    except KeyError:
        raise LoopError("trial params lack 'weight_std'; they were not drawn by loop.campaign.space") from None
    cost_n = p.pop("cost_n", None)
    limits = {k[len("limit."):]: float(p.pop(k)) for k in [k for k in p if k.startswith("limit.")]}
    genome_params: dict[str, Any] = {}
    n_layers = p.get("n_layers")
    if isinstance(n_layers, bool) or not isinstance(n_layers, int) or n_layers < 1:
        raise LoopError(f"trial params 'n_layers' must be a positive integer, got {n_layers!r}")
    fan_in = {li: len(INPUTS) if li == 0 else p.get(f"l{li - 1}.units") for li in range(n_layers)}
    fan_in["out"] = p.get(f"l{n_layers - 1}.units")
    for key, value in p.items():
        layer, dot, rest = key.partition(".")
        if dot and rest.startswith("z"):
            n_in = fan_in.get("out" if layer == "out" else _layer_index(layer, key))
            if not isinstance(n_in, int) or n_in < 1:
                raise LoopError(f"trial params: {key!r} belongs to no layer of the network")
            w_key = f"{layer}.w{rest[1:]}"
            genome_params[w_key] = float(value) * sigma / math.sqrt(n_in)
        else:
            genome_params[key] = value
    genome = Genome.from_params(genome_params)
    return TrialDesign(genome, None if cost_n is None else float(cost_n), limits)


def _layer_index(layer: str, key: str) -> int:
    if layer.startswith("l") and layer[1:].isdigit():
        return int(layer[1:])
    raise LoopError(f"trial params: {key!r} is not a parameter of loop.campaign.space")


def genome_from_trial(trial: Any) -> Genome:
    """The genome a (finished or running) trial evaluated, from its ``params`` alone.

    Parameters
    ----------
    trial : optuna.trial.FrozenTrial or optuna.trial.Trial
        Any object with a ``params`` mapping drawn by :func:`suggest_design`.
    """
    return design_from_params(trial.params).genome
