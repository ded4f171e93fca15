"""CPPN genomes: 2D patterns that seed the topology optimisation (paper section 4).

A compositional pattern-producing network (CPPN) maps the coordinates of each
element of a 2D ``(x, z)`` grid to a value in ``[0, 1]``; the value, scaled to
each material's volume limit, is the initial pseudo-density. 3D designs copy
the pattern along the extrusion axis y (array axis 1).

Schema ``gripforge.cppn/1`` (pinned; a genome names its schema and nothing
else is accepted):

* Inputs, in this order, at the centre of element ``(i, k)`` of an
  ``(nx, nz)`` grid::

      x = (2 i + 1) / nx - 1,   z = (2 k + 1) / nz - 1     (both in (-1, 1))
      d = sqrt(x^2 + z^2)                                    (in [0, sqrt(2)))
      u = [s x, s z, s d, 1]                                 (s = coord_scale)

  x and z span the pattern's grid whatever its aspect ratio; the last input is
  the constant bias input 1 (not scaled).
* Hidden layer ``l`` with ``n_l`` units, weights ``W_l`` of shape
  ``(n_l, n_{l-1})`` (``n_0 = 4``), bias ``b_l`` and one activation per unit::

      h_l = f_l(W_l h_{l-1} + b_l),      h_0 = u

  with activations pinned to unit frequency and width:
  ``sin(a)``, ``gaussian(a) = exp(-a^2)``, ``sigmoid(a) = 1 / (1 + exp(-a))``
  and ``identity(a) = a`` (not ``sin(5a)``, not ``exp(-a^2 / 2)``).
* Output: ``p = sigmoid(w . h_L + b)``, in ``(0, 1]``. The sigmoid argument is
  clipped to ``[-500, 500]``, which keeps ``p > 0`` and changes it by less than
  ``1e-217``.

The pattern is turned into initial variables by :func:`scale_to_mean`, one per
material (the paper uses the same pattern for every material).
"""

from __future__ import annotations

import json
import math
from collections.abc import Callable, Mapping, Sequence
from dataclasses import dataclass
from typing import Any

import numpy as np

from loop.errors import LoopError

__all__ = [
    "ACTIVATIONS",
    "INPUTS",
    "SCHEMA",
    "Genome",
    "Layer",
    "genome_for_design",
    "initial_design",
    "layers_for_design",
    "pattern",
    "random_genome",
    "scale_to_mean",
]

#: Schema version of every genome this module writes and reads.
SCHEMA = "gripforge.cppn/1"
#: Network inputs in order: scaled coordinates, scaled distance, bias input.
INPUTS = ("x", "z", "d", "bias")
#: The one output squashing of the schema.
OUTPUT_ACTIVATION = "sigmoid"
#: Clip of the sigmoid argument (keeps the output strictly positive).
_SIGMOID_CLIP = 500.0


def _sigmoid(a: np.ndarray) -> np.ndarray:
    return 1.0 / (1.0 + np.exp(-np.clip(a, -_SIGMOID_CLIP, _SIGMOID_CLIP)))


def _gaussian(a: np.ndarray) -> np.ndarray:
    return np.exp(-np.square(a))


def _identity(a: np.ndarray) -> np.ndarray:
    return a


#: Activation functions by name, pinned to unit frequency and width.
ACTIVATIONS: dict[str, Callable[[np.ndarray], np.ndarray]] = {
    "sin": np.sin,
    "gaussian": _gaussian,
    "sigmoid": _sigmoid,
    "identity": _identity,
}


# --- validation helpers ------------------------------------------------------------
def _real(value: Any, where: str) -> float:
    if isinstance(value, bool) or not isinstance(value, (int, float, np.integer, np.floating)):
        raise LoopError(f"{where} must be a number, got {value!r}")
    out = float(value)
    if not math.isfinite(out):
        raise LoopError(f"{where} must be finite, got {out!r}")
    return out


def _count(value: Any, where: str) -> int:
    if isinstance(value, bool) or not isinstance(value, (int, np.integer)) or value < 1:
        raise LoopError(f"{where} must be a positive integer, got {value!r}")
    return int(value)


def _sequence(value: Any, where: str) -> Sequence[Any]:
    if isinstance(value, (str, bytes)) or not isinstance(value, (Sequence, np.ndarray)):
        raise LoopError(f"{where} must be a list, got {type(value).__name__}")
    return value


def _activation(value: Any, where: str) -> str:
    if value not in ACTIVATIONS:
        raise LoopError(f"{where}: unknown activation {value!r}; use one of {', '.join(ACTIVATIONS)}")
    return str(value)


def _check_layer(
    activations: Any, weights: Any, bias: Any, where: str
) -> tuple[tuple[str, ...], tuple[tuple[float, ...], ...], tuple[float, ...]]:
    """Validate and coerce one layer's fields; messages start with ``where``."""
    acts = tuple(
        _activation(a, f"{where}.activations[{u}]")
        for u, a in enumerate(_sequence(activations, f"{where}.activations"))
    )
    if not acts:
        raise LoopError(f"{where}.activations is empty; a layer needs at least one unit")
    rows = _sequence(weights, f"{where}.weights")
    if len(rows) != len(acts):
        raise LoopError(
            f"{where}.weights has {len(rows)} rows, the layer has {len(acts)} units (one row each)"
        )
    W = tuple(
        tuple(
            _real(w, f"{where}.weights[{u}][{j}]")
            for j, w in enumerate(_sequence(row, f"{where}.weights[{u}]"))
        )
        for u, row in enumerate(rows)
    )
    n_in = len(W[0])
    if n_in == 0 or any(len(row) != n_in for row in W):
        raise LoopError(
            f"{where}.weights rows must all have the same positive length, got {[len(r) for r in W]}"
        )
    b = tuple(_real(v, f"{where}.bias[{u}]") for u, v in enumerate(_sequence(bias, f"{where}.bias")))
    if len(b) != len(acts):
        raise LoopError(f"{where}.bias has {len(b)} entries, the layer has {len(acts)} units")
    return acts, W, b


# --- genome ------------------------------------------------------------------------
@dataclass(frozen=True)
class Layer:
    """One hidden layer: ``h = f(W h_prev + b)`` with one activation per unit.

    Parameters
    ----------
    activations : tuple of str
        Activation of each unit, names from :data:`ACTIVATIONS`.
    weights : tuple of tuple of float
        Weight matrix ``W``, one row per unit, shape ``(units, n_inputs)``.
    bias : tuple of float
        Bias ``b``, one per unit.
    """

    activations: tuple[str, ...]
    weights: tuple[tuple[float, ...], ...]
    bias: tuple[float, ...]

    def __post_init__(self) -> None:
        acts, W, b = _check_layer(self.activations, self.weights, self.bias, "layer")
        object.__setattr__(self, "activations", acts)
        object.__setattr__(self, "weights", W)
        object.__setattr__(self, "bias", b)

    @property
    def units(self) -> int:
        return len(self.activations)

    @property
    def n_inputs(self) -> int:
        return len(self.weights[0])

    def forward(self, H: np.ndarray) -> np.ndarray:
        """Apply the layer to ``H`` of shape ``(n_points, n_inputs)``."""
        A = H @ np.asarray(self.weights).T + np.asarray(self.bias)
        out = np.empty_like(A)
        names = np.asarray(self.activations)
        for name, f in ACTIVATIONS.items():
            cols = np.flatnonzero(names == name)
            if cols.size:
                out[:, cols] = f(A[:, cols])
        return out

    def to_dict(self) -> dict[str, Any]:
        return {
            "activations": list(self.activations),
            "weights": [list(r) for r in self.weights],
            "bias": list(self.bias),
        }


@dataclass(frozen=True)
class Genome:
    """A CPPN genome: a plain, serialisable description of the network.

    Parameters
    ----------
    layers : tuple of Layer
        Hidden layers, first to last; the first takes the ``len(INPUTS) = 4``
        inputs, each next one the previous layer's units.
    output_weights : tuple of float
        Output weights ``w``, one per unit of the last layer.
    output_bias : float
        Output bias ``b``; the output is ``sigmoid(w . h_L + b)``.
    coord_scale : float
        Factor ``s > 0`` on the inputs x, z and d (not on the bias input).
    schema : str
        Must be :data:`SCHEMA`; pins the conventions of the module docstring.
    """

    layers: tuple[Layer, ...]
    output_weights: tuple[float, ...]
    output_bias: float
    coord_scale: float
    schema: str = SCHEMA

    def __post_init__(self) -> None:
        if self.schema != SCHEMA:
            raise LoopError(f"genome.schema is {self.schema!r}; this version reads only {SCHEMA!r}")
        layers = tuple(_sequence(self.layers, "genome.layers"))
        if not layers:
            raise LoopError("genome.layers is empty; a CPPN needs at least one hidden layer")
        n_prev = len(INPUTS)
        for i, layer in enumerate(layers):
            if not isinstance(layer, Layer):
                raise LoopError(f"genome.layers[{i}] must be a Layer, got {type(layer).__name__}")
            if layer.n_inputs != n_prev:
                raise LoopError(
                    f"genome.layers[{i}].weights has {layer.n_inputs} columns, its input has {n_prev} values"
                )
            n_prev = layer.units
        w = tuple(
            _real(v, f"genome.output_weights[{j}]")
            for j, v in enumerate(_sequence(self.output_weights, "genome.output_weights"))
        )
        if len(w) != n_prev:
            raise LoopError(f"genome.output_weights has {len(w)} entries, the last layer has {n_prev} units")
        scale = _real(self.coord_scale, "genome.coord_scale")
        if scale <= 0:
            raise LoopError(f"genome.coord_scale must be positive, got {scale}")
        object.__setattr__(self, "layers", layers)
        object.__setattr__(self, "output_weights", w)
        object.__setattr__(self, "output_bias", _real(self.output_bias, "genome.output_bias"))
        object.__setattr__(self, "coord_scale", scale)

    @property
    def n_layers(self) -> int:
        return len(self.layers)

    # --- JSON ----------------------------------------------------------------------
    def to_dict(self) -> dict[str, Any]:
        """A JSON-ready dict (lists, floats and strings only)."""
        return {
            "schema": self.schema,
            "inputs": list(INPUTS),
            "coord_scale": self.coord_scale,
            "layers": [layer.to_dict() for layer in self.layers],
            "output": {
                "activation": OUTPUT_ACTIVATION,
                "weights": list(self.output_weights),
                "bias": self.output_bias,
            },
        }

    @classmethod
    def from_dict(cls, data: Mapping[str, Any]) -> Genome:
        """Inverse of :meth:`to_dict`; every field is checked and named on error."""
        if not isinstance(data, Mapping):
            raise LoopError(f"genome must be a JSON object, got {type(data).__name__}")
        _keys(data, {"schema", "inputs", "coord_scale", "layers", "output"}, "genome")
        if data["schema"] != SCHEMA:
            raise LoopError(f"genome.schema is {data['schema']!r}; this version reads only {SCHEMA!r}")
        if list(_sequence(data["inputs"], "genome.inputs")) != list(INPUTS):
            raise LoopError(
                f"genome.inputs must be {list(INPUTS)} in schema {SCHEMA}, got {data['inputs']!r}"
            )
        layers = []
        for i, ld in enumerate(_sequence(data["layers"], "genome.layers")):
            where = f"genome.layers[{i}]"
            if not isinstance(ld, Mapping):
                raise LoopError(f"{where} must be an object, got {type(ld).__name__}")
            _keys(ld, {"activations", "weights", "bias"}, where)
            layers.append(Layer(*_check_layer(ld["activations"], ld["weights"], ld["bias"], where)))
        out = data["output"]
        if not isinstance(out, Mapping):
            raise LoopError(f"genome.output must be an object, got {type(out).__name__}")
        _keys(out, {"activation", "weights", "bias"}, "genome.output")
        if out["activation"] != OUTPUT_ACTIVATION:
            raise LoopError(
                f"genome.output.activation must be {OUTPUT_ACTIVATION!r} in schema {SCHEMA}, "
                f"got {out['activation']!r}"
            )
        return cls(
            tuple(layers),
            tuple(_sequence(out["weights"], "genome.output.weights")),
            out["bias"],
            data["coord_scale"],
        )

    def to_json(self, indent: int | None = None) -> str:
        """Serialise exactly (floats are written with ``repr``, which round-trips)."""
        return json.dumps(self.to_dict(), indent=indent, allow_nan=False)

    @classmethod
    def from_json(cls, text: str) -> Genome:
        """Inverse of :meth:`to_json`: ``Genome.from_json(g.to_json()) == g``."""
        try:
            data = json.loads(text)
        except (TypeError, json.JSONDecodeError) as exc:
            raise LoopError(f"genome JSON could not be parsed: {exc}") from None
        return cls.from_dict(data)

    # --- flat parameters (for an Optuna trial) -----------------------------------------
    def to_params(self) -> dict[str, str | int | float]:
        """A flat dict of named scalars.

        Keys: ``schema``, ``coord_scale``, ``n_layers``; per layer ``l``:
        ``l{l}.units``, ``l{l}.act{u}``, ``l{l}.w{u}_{j}`` (row u, column j),
        ``l{l}.b{u}``; output: ``out.w{j}``, ``out.b``.
        """
        params: dict[str, str | int | float] = {
            "schema": self.schema,
            "coord_scale": self.coord_scale,
            "n_layers": self.n_layers,
        }
        for li, layer in enumerate(self.layers):
            params[f"l{li}.units"] = layer.units
            for u, (act, row, b) in enumerate(zip(layer.activations, layer.weights, layer.bias, strict=True)):
                params[f"l{li}.act{u}"] = act
                for j, w in enumerate(row):
                    params[f"l{li}.w{u}_{j}"] = w
                params[f"l{li}.b{u}"] = b
        for j, w in enumerate(self.output_weights):
            params[f"out.w{j}"] = w
        params["out.b"] = self.output_bias
        return params

    @classmethod
    def from_params(cls, params: Mapping[str, Any]) -> Genome:
        """Inverse of :meth:`to_params`; a missing or unused key is an error."""
        used: set[str] = set()

        def get(key: str) -> Any:
            if key not in params:
                raise LoopError(f"genome params lack {key!r} (see Genome.to_params for the key names)")
            used.add(key)
            return params[key]

        if get("schema") != SCHEMA:
            raise LoopError(
                f"genome params 'schema' is {params['schema']!r}; this version reads only {SCHEMA!r}"
            )
        n_layers = _count(get("n_layers"), "genome params 'n_layers'")
        layers = []
        n_in = len(INPUTS)
        for li in range(n_layers):
            units = _count(get(f"l{li}.units"), f"genome params 'l{li}.units'")
            acts = [get(f"l{li}.act{u}") for u in range(units)]
            W = [[get(f"l{li}.w{u}_{j}") for j in range(n_in)] for u in range(units)]
            b = [get(f"l{li}.b{u}") for u in range(units)]
            layers.append(Layer(*_check_layer(acts, W, b, f"genome params layer {li}")))
            n_in = units
        w_out = [get(f"out.w{j}") for j in range(n_in)]
        genome = cls(tuple(layers), tuple(w_out), get("out.b"), get("coord_scale"))
        extra = sorted(set(params) - used)
        if extra:
            raise LoopError(f"genome params have keys that fit no field of the network: {extra[:5]}")
        return genome


def _keys(data: Mapping[str, Any], expected: set[str], where: str) -> None:
    missing = sorted(expected - set(data))
    extra = sorted(set(data) - expected)
    if missing:
        raise LoopError(f"{where} lacks field(s) {missing}")
    if extra:
        raise LoopError(f"{where} has unknown field(s) {extra}; expected {sorted(expected)}")


# --- random genomes ----------------------------------------------------------------
def layers_for_design(ii: int) -> int:
    """Hidden layers of design number ``ii`` (0-based): ``n_l = floor(ii / 10) + 1``."""
    if isinstance(ii, bool) or not isinstance(ii, (int, np.integer)) or ii < 0:
        raise LoopError(f"design number ii must be a non-negative integer, got {ii!r}")
    return int(ii) // 10 + 1


def random_genome(
    rng: np.random.Generator,
    n_layers: int,
    units: int | Sequence[int] = 16,
    weight_std: float = 2.0,
    bias_std: float = 1.0,
    coord_scale: float = 2.0,
    activations: Sequence[str] = tuple(ACTIVATIONS),
) -> Genome:
    """Draw a genome with random weights and activations.

    Every weight ``W_ij ~ N(0, weight_std^2 / n_in)`` with ``n_in`` the
    inputs of its layer (output weights too), every bias
    ``b_i ~ N(0, bias_std^2)``, every unit's activation uniformly from
    ``activations``. The fan-in scaling keeps the pre-activation variance
    about ``weight_std^2`` times the mean square of the inputs at any depth;
    the defaults (``weight_std = 2``, ``coord_scale = 2``) give patterns whose
    roughness grows with depth without turning to noise or to a constant.
    Draws happen in a fixed order (per layer: activations, weights row by row,
    biases; then output weights and bias), so the same generator state always
    gives the same genome.

    Parameters
    ----------
    rng : numpy.random.Generator
        The only source of randomness.
    n_layers : int
        Number of hidden layers (``>= 1``).
    units : int or sequence of int
        Units per hidden layer (one value for all, or one per layer).
    weight_std, bias_std : float
        Standard deviations of weights and biases (``>= 0``).
    coord_scale : float
        Input scale ``s`` stored in the genome.
    activations : sequence of str
        Names to draw from (a subset of :data:`ACTIVATIONS`).
    """
    if not isinstance(rng, np.random.Generator):
        raise LoopError(f"rng must be a numpy.random.Generator, got {type(rng).__name__}")
    n_layers = _count(n_layers, "n_layers")
    sizes = [units] * n_layers if isinstance(units, (int, np.integer)) else list(_sequence(units, "units"))
    if len(sizes) != n_layers:
        raise LoopError(f"units has {len(sizes)} entries for {n_layers} layers")
    sizes = [_count(n, f"units[{i}]") for i, n in enumerate(sizes)]
    for name, std in (("weight_std", weight_std), ("bias_std", bias_std)):
        if _real(std, name) < 0:
            raise LoopError(f"{name} must be non-negative, got {std}")
    names = [_activation(a, f"activations[{i}]") for i, a in enumerate(_sequence(activations, "activations"))]
    if not names:
        raise LoopError("activations is empty; name at least one of " + ", ".join(ACTIVATIONS))
    layers = []
    n_in = len(INPUTS)
    for n in sizes:
        acts = tuple(names[i] for i in rng.integers(0, len(names), size=n))
        W = rng.normal(0.0, weight_std / math.sqrt(n_in), size=(n, n_in))
        b = rng.normal(0.0, bias_std, size=n)
        layers.append(Layer(acts, tuple(map(tuple, W.tolist())), tuple(b.tolist())))
        n_in = n
    w_out = rng.normal(0.0, weight_std / math.sqrt(n_in), size=n_in)
    b_out = rng.normal(0.0, bias_std)
    return Genome(tuple(layers), tuple(w_out.tolist()), float(b_out), coord_scale)


def genome_for_design(ii: int, rng: np.random.Generator, **kwargs: Any) -> Genome:
    """The paper's schedule: design ``ii`` (0-based) gets ``floor(ii / 10) + 1`` layers.

    Designs 0-9 have one hidden layer, 90-99 ten. ``kwargs`` go to
    :func:`random_genome`.
    """
    return random_genome(rng, layers_for_design(ii), **kwargs)


# --- patterns and initial designs --------------------------------------------------
def _shape2d(shape: Sequence[int]) -> tuple[int, int]:
    shape = tuple(_sequence(shape, "shape"))
    if len(shape) != 2:
        raise LoopError(f"pattern shape must be (nx, nz), got {shape!r}")
    return _count(shape[0], "shape[0] (nx)"), _count(shape[1], "shape[1] (nz)")


def pattern(genome: Genome, shape: Sequence[int]) -> np.ndarray:
    """Evaluate the CPPN on an ``(nx, nz)`` grid; values in ``(0, 1]``.

    Element ``(i, k)`` is evaluated at ``x = (2i+1)/nx - 1``, ``z = (2k+1)/nz - 1``
    (see the module docstring). The result is a deterministic function of the
    genome and the shape.
    """
    nx, nz = _shape2d(shape)
    x = (2.0 * np.arange(nx) + 1.0) / nx - 1.0
    z = (2.0 * np.arange(nz) + 1.0) / nz - 1.0
    X, Z = np.meshgrid(x, z, indexing="ij")
    D = np.sqrt(X**2 + Z**2)
    s = genome.coord_scale
    H = np.stack([s * X.ravel(), s * Z.ravel(), s * D.ravel(), np.ones(X.size)], axis=1)
    for layer in genome.layers:
        H = layer.forward(H)
    p = _sigmoid(H @ np.asarray(genome.output_weights) + genome.output_bias)
    return p.reshape(nx, nz)


def scale_to_mean(values: np.ndarray, target: float) -> np.ndarray:
    """Scale a non-negative field linearly, clip at 1, so that its mean is ``target``.

    The rule: ``x = min(t * p, 1)`` with the one ``t >= 0`` that solves
    ``mean(x) = target``. Without clipping (``t * max(p) <= 1``) this is the
    paper's linear scaling ``t = target / mean(p)``. With clipping, the mean
    ``m(t)`` is continuous, non-decreasing and piecewise linear: with the values
    sorted ``q_1 >= ... >= q_N`` and the top ``k`` saturated,
    ``m(t) = (k + t * sum_{i>k} q_i) / N``, so ``t`` is solved exactly on the
    segment where ``m`` crosses the target (no iteration).

    Degenerate cases: ``target = 1`` gives all ones; a field with no positive
    value (e.g. constant 0) gives the uniform field ``target``; a constant
    positive field gives ``target`` everywhere (by the rule itself); if even
    ``t -> inf`` falls short (too few positive values), positive values become
    1 and the zeros take the one uniform value that meets the target.

    Parameters
    ----------
    values : ndarray
        Finite, non-negative values (any shape).
    target : float
        The mean to meet, in ``(0, 1]``.

    Returns
    -------
    ndarray
        Same shape as ``values``, in ``[0, 1]``, with ``mean == target`` up to
        rounding (about ``1e-15``).
    """
    p = np.asarray(values, dtype=float)
    target = _real(target, "target")
    if not 0.0 < target <= 1.0:
        raise LoopError(f"target mean {target} is outside (0, 1]")
    if p.size == 0 or not np.all(np.isfinite(p)) or np.any(p < 0):
        raise LoopError("values to scale must be a non-empty array of finite, non-negative numbers")
    if target == 1.0:
        return np.ones_like(p)
    q = np.sort(p.ravel())[::-1]
    N = q.size
    if q[0] == 0.0:
        return np.full_like(p, target)
    # tail[k] = sum of q[k:], the unsaturated values when the top k saturate
    tail = np.concatenate([np.cumsum(q[::-1])[::-1], [0.0]])
    # mean at the breakpoint t = 1/q_k (0-based q[k-1]) for k = 1..n_pos
    n_pos = int(np.count_nonzero(q))
    k_all = np.arange(1, n_pos + 1)
    m_break = (k_all + tail[k_all] / q[:n_pos]) / N
    k = int(np.searchsorted(m_break, target, side="right"))  # saturated values at the solution
    if k >= n_pos:  # every positive value saturated and still short
        out = np.where(p > 0, 1.0, (N * target - n_pos) / (N - n_pos))
        return out
    t = (N * target - k) / tail[k]
    return np.minimum(t * p, 1.0)


def initial_design(
    genome: Genome, grid_shape: Sequence[int], limits: Sequence[float]
) -> tuple[np.ndarray, ...]:
    """Initial variables, one array per material, from a genome.

    The pattern on ``(nx, nz)`` is scaled by :func:`scale_to_mean` to each
    material's limit (so ``mean(x_m) = limit_m`` exactly, values in [0, 1]).
    A 3D ``grid_shape`` ``(nx, ny, nz)`` copies the pattern along y (axis 1),
    so every ``x_m[:, j, :]`` is the same and the 3D mean equals the 2D mean.

    Parameters
    ----------
    genome : Genome
    grid_shape : tuple of int
        ``(nx, nz)`` or ``(nx, ny, nz)``; an object with a ``shape``
        attribute (a :class:`fem.mesh.grid.Grid`) is accepted too.
    limits : sequence of float
        Volume limits ``r_m,max`` in ``(0, 1]``, one per material variable.
    """
    shape = tuple(getattr(grid_shape, "shape", grid_shape))
    if len(shape) not in (2, 3):
        raise LoopError(f"grid_shape must be (nx, nz) or (nx, ny, nz), got {shape!r}")
    limits = list(_sequence(limits, "limits"))
    if not limits:
        raise LoopError("limits is empty; give one volume limit per material")
    checked = []
    for m, lim in enumerate(limits):
        v = _real(lim, f"limits[{m}]")
        if not 0.0 < v <= 1.0:
            raise LoopError(
                f"limits[{m}] = {v} is outside (0, 1]; a volume limit is a fraction of the domain"
            )
        checked.append(v)
    nx, nz = _shape2d((shape[0], shape[-1]))
    p = pattern(genome, (nx, nz))
    out = []
    for v in checked:
        x = scale_to_mean(p, v)
        if len(shape) == 3:
            ny = _count(shape[1], "grid_shape[1] (ny)")
            x = np.ascontiguousarray(np.broadcast_to(x[:, None, :], (nx, ny, nz)))
        out.append(x)
    return tuple(out)
