"""Scene files (TOML): everything one analysis or optimisation needs.

A scene states the grid, materials, interpolation, filter, Darcy model,
pressure conditions, supports, symmetry planes, loads, output edge and
volume limits. Reading is strict: an unknown key, a wrong type or an
impossible value fails with one message that names the key (for example
``elasticity.poisson``) and says how to fix it; nothing is silently
ignored. See ``experiments/scenes/*.toml`` for annotated examples.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from fem.config import ConfigTable, check_number
from fem.errors import FemError
from fem.mesh.grid import Grid
from fem.mesh.selectors import Selector, parse_selector
from fem.output.io import read_toml
from fem.physics.darcy import DarcyParameters
from fem.physics.elements import FORMULATIONS
from fem.physics.materials import LIBRARY, Material, SimpInterpolation
from fem.solve import SolverOption, parse_option

COMPONENTS = {2: ("x", "z"), 3: ("x", "y", "z")}

#: Ranges of fields with a physical scale, ``key -> (low, high, what a sensible value is)`` (both ends allowed
#: where the field's own check allows them).
RANGES: dict[str, tuple[float, float, str]] = {
    "value_MPa": (-1e3, 1e3, "a gauge pressure in MPa (vacuum grippers: about -1e-4 to -0.1)"),
    "youngs_modulus_MPa": (0.0, 1e7, "a modulus in MPa (elastomers: 0.1 to 100)"),
    "force_N": (-1e9, 1e9, "a force per node in N"),
    "element_size_mm": (0.0, 1e6, "an element edge in mm"),
    "thickness_mm": (0.0, 1e6, "a thickness in mm"),
    "spring_N_per_mm": (0.0, 1e9, "a stiffness in N/mm"),
}


@dataclass(frozen=True)
class PressureCondition:
    """Prescribed pressure (MPa, gauge) on the nodes a selector picks."""

    where: Selector
    value_MPa: float


@dataclass(frozen=True)
class Support:
    """Fixed displacement components on the nodes a selector picks."""

    where: Selector
    components: tuple[str, ...]


@dataclass(frozen=True)
class NodalLoad:
    """A force (N) applied to each node a selector picks."""

    where: Selector
    force_N: tuple[float, ...]


COST_TERMS = ("mean", "sum")


@dataclass(frozen=True)
class OutputEdge:
    """Nodes whose mean displacement along ``direction`` is the output ``D``.

    ``closing_sign`` says which sign of ``D`` closes the gripper: the closing
    displacement of the cost functions is ``delta = closing_sign * D``.
    ``spring_N_per_mm`` is the stiffness of the work piece the output pushes
    against (the standard output spring of compliant-mechanism design), shared
    equally by the output nodes along ``direction``: without it a patch of void
    at the output edge can "move" freely and fake a large displacement.
    ``cost_term`` says what the cost functions take as the displacement term:
    ``'mean'``, ``D`` itself, or ``'sum'``, the paper's ``L u`` with ``L`` the
    binary vector of the output nodes, that is ``|L| D``
    (:attr:`fem.physics.costs.CostFunction.output_scale`).
    """

    where: Selector
    direction: tuple[float, ...]
    closing_sign: float = 1.0
    spring_N_per_mm: float = 0.0
    cost_term: str = "mean"

    def cost_scale(self, grid: Grid) -> float:
        """``|L|``, the number of output nodes, when the cost sums them (``cost_term = 'sum'``); else 1."""
        return float(self.where.nodes(grid).size) if self.cost_term == "sum" else 1.0


@dataclass(frozen=True)
class SceneMaterial:
    """A material of the cascade with its volume limit and initial value."""

    material: Material
    limit: float
    initial: float


@dataclass(frozen=True)
class Scene:
    """A resolved, validated scene. Build it with :func:`load_scene` or :func:`scene_from_dict`."""

    name: str
    description: str
    grid: Grid
    formulation: str
    thickness_mm: float
    poisson: float
    penalty: float
    emin_MPa: float
    materials: tuple[SceneMaterial, ...]
    filter_radius_mm: float
    darcy: DarcyParameters | None
    pressures: tuple[PressureCondition, ...]
    supports: tuple[Support, ...]
    symmetry: tuple[str, ...]
    loads: tuple[NodalLoad, ...]
    output: OutputEdge | None
    elastic_solver: SolverOption
    pressure_solver: SolverOption
    raw: dict = field(repr=False, compare=False, default_factory=dict)

    @property
    def dim(self) -> int:
        return self.grid.dim

    @property
    def n_materials(self) -> int:
        return len(self.materials)

    @property
    def limits(self) -> np.ndarray:
        return np.array([m.limit for m in self.materials])

    @property
    def interpolation(self) -> SimpInterpolation:
        return SimpInterpolation(tuple(m.material.youngs_modulus_MPa for m in self.materials),
                                 self.emin_MPa, self.penalty)

    def uniform_design(self) -> np.ndarray:
        """The initial uniform design, shape ``(m, nel)``."""
        return np.repeat(np.array([[m.initial] for m in self.materials]), self.grid.n_elements, axis=1)


# --- strict reading helpers -------------------------------------------------------


def _floats(t: ConfigTable, name: str, n: int | None = None, default: Any = ...) -> tuple[float, ...]:
    value = t.get(name, (list, float), default)
    if isinstance(value, float):
        return (value,) * (n or 1)
    if not all(isinstance(v, (int, float)) and not isinstance(v, bool) for v in value):
        raise FemError(f"{t.key(name)} must be a list of numbers, got {value!r}")
    if n is not None and len(value) != n:
        raise FemError(f"{t.key(name)} needs {n} numbers, got {len(value)}")
    return tuple(check_number(f"{t.key(name)}[{i}]", float(v), ranges=RANGES) for i, v in enumerate(value))


def _selector(t: ConfigTable, grid: Grid, name: str = "where") -> Selector:
    sel = parse_selector(t.get(name, str), t.key(name))
    if sel.nodes(grid).size == 0:
        raise FemError(f"{t.key(name)} = {t.data[name]!r} matches no node of the grid; check the face names "
                       f"and that boxes lie inside the domain {grid.lengths} mm")
    return sel


def _solver_option(t: ConfigTable, name: str, default: str) -> SolverOption:
    value = t.get(name, (str, list), default)
    parsed = parse_option(tuple(value) if isinstance(value, list) else value, t.key(name))
    return parsed if parsed[1] else parsed[0]


# --- the reader -------------------------------------------------------------------


def _memory_inputs(data: dict, h_min: float) -> tuple[str, float]:
    """The elastic solver's name and the filter radius in element sizes, read ahead of validation for the memory
    check (a malformed entry falls back to the defaults here and is reported where the table is read)."""
    elasticity = data.get("elasticity") if isinstance(data.get("elasticity"), dict) else {}
    option = elasticity.get("solver", "direct")
    name = option if isinstance(option, str) else (option[0] if isinstance(option, list) and option else "direct")
    flt = data.get("filter") if isinstance(data.get("filter"), dict) else {}
    radius = flt.get("radius_mm")
    usable = isinstance(radius, (int, float)) and not isinstance(radius, bool) and math.isfinite(radius) and radius > 0
    cells = float(radius) / h_min if usable else 1.5
    return str(name), cells


def load_scene(path: str | Path) -> Scene:
    """Read and validate a scene file."""
    return scene_from_dict(read_toml(path, "scene file"))


def scene_from_dict(data: dict) -> Scene:
    """Validate a scene given as a dictionary (the parsed TOML)."""
    top = ConfigTable(data, "", ranges=RANGES)
    name = top.get("name", str, "scene")
    description = top.get("description", str, "")
    dim = top.get("dimension", int, check=lambda d: d in (2, 3), hint="use 2 or 3")

    g = top.table("grid", required=True)
    shape = g.get("shape", list, hint="elements per axis, e.g. [25, 25, 50]")
    if len(shape) != dim or not all(isinstance(n, int) and not isinstance(n, bool) and n >= 1 for n in shape):
        raise FemError(f"grid.shape must be {dim} positive integers (elements along {COMPONENTS[dim]}), got {shape}")
    h = _floats(g, "element_size_mm", dim)
    if any(not v > 0 for v in h):
        raise FemError(f"grid.element_size_mm must be positive, got {list(h)}")
    g.finish()
    grid = Grid(tuple(shape), h)
    # before any node array is built (the selectors below need them): refuse what cannot fit in memory
    solver, cells = _memory_inputs(data, min(h))
    grid.check_memory(darcy="darcy" in data, where="grid.shape", solver=solver, filter_cells=cells)

    el = top.table("elasticity", required=True)
    formulation = el.get("formulation", str, "solid" if dim == 3 else "plane_stress",
                         check=lambda f: f in FORMULATIONS, hint=f"choose one of {FORMULATIONS}")
    if (dim == 3) != (formulation == "solid"):
        raise FemError(f"elasticity.formulation = {formulation!r} does not fit dimension {dim}: use 'solid' in 3D "
                       "and 'plane_stress' or 'plane_strain' in 2D")
    thickness = el.get("thickness_mm", float, 1.0, check=lambda v: v > 0, hint="must be positive")
    poisson = el.get("poisson", float, check=lambda v: -1 < v < 0.5,
                     hint="displacement elements need -1 < nu < 0.5; elastomers: 0.45-0.49")
    penalty = el.get("penalty", float, 3.0, check=lambda v: 1 <= v <= 10, hint="SIMP exponent, 1 to 10")
    emin_abs = el.get("emin_MPa", float, None, check=lambda v: v > 0, hint="must be positive")
    emin_ratio = el.get("emin_ratio", float, None, check=lambda v: 0 < v < 1,
                        hint="a fraction of the stiffest modulus, in (0, 1)")
    elastic_solver = _solver_option(el, "solver", "direct")
    el.finish()

    mats = []
    for mt in top.tables("materials"):
        mname = mt.get("name", str)
        modulus = mt.get("youngs_modulus_MPa", float, None, check=lambda v: v > 0, hint="must be positive")
        if modulus is None:
            if mname not in LIBRARY:
                raise FemError(f"{mt.key('name')} = {mname!r} is not in the library {sorted(LIBRARY)}; "
                               "give youngs_modulus_MPa for a custom material")
            material = LIBRARY[mname]
        else:
            material = Material(mname, modulus)
        limit = mt.get("limit", float, check=lambda v: 0 < v <= 1, hint="a volume fraction in (0, 1]")
        initial = mt.get("initial", float, limit, check=lambda v: 0 <= v <= 1, hint="must lie in [0, 1]")
        mt.finish()
        mats.append(SceneMaterial(material, limit, initial))
    if not mats:
        raise FemError("materials: add at least one [[materials]] table (name = 'A-30', limit = 0.2)")
    stiffest = max(m.material.youngs_modulus_MPa for m in mats)
    if emin_abs is not None and emin_ratio is not None:
        raise FemError("elasticity: give emin_MPa or emin_ratio, not both")
    if emin_abs is not None:
        emin = emin_abs
    else:
        emin = (1e-6 if emin_ratio is None else emin_ratio) * stiffest

    flt = top.table("filter")
    radius = 1.5 * min(h)
    if flt is not None:
        radius = flt.get("radius_mm", float, radius, check=lambda v: v > 0, hint="must be positive")
        flt.finish()

    darcy, pressure_solver = None, "direct"
    dt = top.table("darcy")
    if dt is not None:
        ds_el = dt.get("ds_elements", float, None, check=lambda v: v > 0, hint="must be positive")
        ds_mm = dt.get("ds_mm", float, None, check=lambda v: v > 0, hint="must be positive")
        if ds_el is not None and ds_mm is not None:
            raise FemError("darcy: give ds_elements or ds_mm, not both")
        ds = ds_mm if ds_mm is not None else (2.0 if ds_el is None else ds_el) * min(h)
        darcy = DarcyParameters(
            kv=dt.get("kv", float, 1.0), eps=dt.get("eps", float, 1e-7), decay=dt.get("decay", float, 0.1),
            ds_mm=ds, eta=dt.get("eta", float, 0.2), beta=dt.get("beta", float, 10.0),
        )
        pressure_solver = _solver_option(dt, "solver", "direct")
        dt.finish()

    pressures = []
    for pt in top.tables("pressure"):
        pressures.append(PressureCondition(_selector(pt, grid), pt.get("value_MPa", float)))
        pt.finish()
    if darcy is not None and not pressures:
        raise FemError("darcy needs at least one [[pressure]] condition (where = 'zmax', value_MPa = ...)")
    if pressures and darcy is None:
        raise FemError("[[pressure]] conditions need a [darcy] table (the pressure field is a Darcy solve)")

    comps = COMPONENTS[dim]
    supports = []
    for st in top.tables("supports"):
        where = _selector(st, grid)
        components = st.get("components", list, list(comps))
        if not components or any(c not in comps for c in components):
            raise FemError(f"{st.key('components')} must list components from {comps}, got {components}")
        st.finish()
        supports.append(Support(where, tuple(components)))
    symmetry = tuple(top.get("symmetry", list, []))
    for s in symmetry:
        if not isinstance(s, str) or len(s) != 4 or s[0] not in comps or s[1:] not in ("min", "max"):
            raise FemError(f"symmetry entries are faces such as 'xmin', got {s!r}")
    if not supports:
        raise FemError("supports: the structure has no supports; add a [[supports]] table "
                       "(where = 'zmax', components = ['x', 'y', 'z'])")

    loads = []
    for lt in top.tables("loads"):
        where = _selector(lt, grid)
        force = _floats(lt, "force_N", dim)
        lt.finish()
        loads.append(NodalLoad(where, force))
    if not loads and not pressures:
        raise FemError("nothing loads the structure: add [[pressure]] conditions with [darcy], or [[loads]]")

    output = None
    ot = top.table("output")
    if ot is not None:
        where = _selector(ot, grid)
        direction = np.array(_floats(ot, "direction", dim))
        if not np.linalg.norm(direction) > 0:
            raise FemError("output.direction must be a non-zero vector")
        closing = ot.get("closing_sign", float, 1.0, check=lambda v: v in (-1.0, 1.0), hint="use 1 or -1")
        spring = ot.get("spring_N_per_mm", float, 0.0, check=lambda v: v >= 0, hint="a stiffness >= 0")
        cost_term = ot.get("cost_term", str, "mean", check=lambda v: v in COST_TERMS,
                           hint="'mean' (the cost uses D, the output nodes' mean) or 'sum' (the paper's L u, "
                                "their sum)")
        ot.finish()
        output = OutputEdge(where, tuple(direction / np.linalg.norm(direction)), closing, spring, cost_term)
    top.finish()

    scene = Scene(
        name=name, description=description, grid=grid, formulation=formulation, thickness_mm=thickness,
        poisson=poisson, penalty=penalty, emin_MPa=emin, materials=tuple(mats), filter_radius_mm=radius,
        darcy=darcy, pressures=tuple(pressures), supports=tuple(supports), symmetry=symmetry, loads=tuple(loads),
        output=output, elastic_solver=elastic_solver, pressure_solver=pressure_solver, raw=data,
    )
    scene.interpolation  # noqa: B018 - validates emin against the moduli
    return scene
