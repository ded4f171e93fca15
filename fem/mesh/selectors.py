"""Named, composable selectors of grid nodes and elements.

A selector is a predicate on coordinates (mm). The building blocks:

* ``Face("zmax")``: the points on a face of the domain (``xmin``, ``xmax``,
  ``ymin``, ``ymax``, ``zmin``, ``zmax``; ``y`` only in 3D);
* ``Box(lo, hi)``: the points inside an axis-aligned box (inclusive);
* ``Plane("x", 12.0)``: the points on a coordinate plane;
* ``Everywhere()``;
* ``Predicate(fn, name)``: any vectorised function of the coordinates.

They compose with ``&`` (intersection), ``|`` (union) and ``~`` (complement),
so an edge is ``Face("zmin") & Face("xmax")``. In a scene file a selector is
written as the same expression: ``"zmin & xmax"``, ``"box(0:10, 0:50, 0:2)"``,
``"plane(x=12)"``, ``"all"``, with parentheses for grouping.
A tolerance of a thousandth of the smallest element size absorbs round-off.
"""

from __future__ import annotations

import re
from collections.abc import Callable
from dataclasses import dataclass

import numpy as np

from fem.errors import FemError
from fem.mesh.grid import Grid


class Selector:
    """Base of all selectors: ``mask(grid, points)`` returns a boolean array."""

    def mask(self, grid: Grid, points: np.ndarray) -> np.ndarray:
        raise NotImplementedError

    def nodes(self, grid: Grid) -> np.ndarray:
        """Indices of the grid nodes selected."""
        return np.nonzero(self.mask(grid, grid.node_coords))[0]

    def elements(self, grid: Grid) -> np.ndarray:
        """Indices of the elements whose centre is selected."""
        return np.nonzero(self.mask(grid, grid.element_centres))[0]

    def __and__(self, other: Selector) -> Selector:
        return _Combined("&", self, other)

    def __or__(self, other: Selector) -> Selector:
        return _Combined("|", self, other)

    def __invert__(self) -> Selector:
        return _Not(self)


def _tol(grid: Grid) -> float:
    return 1e-3 * min(grid.h)


@dataclass(frozen=True)
class Face(Selector):
    """A face of the domain, e.g. ``"xmin"`` or ``"zmax"``."""

    name: str

    def mask(self, grid: Grid, points: np.ndarray) -> np.ndarray:
        m = re.fullmatch(r"([xyz])(min|max)", self.name)
        if not m or m.group(1) not in grid.axes:
            faces = [f"{a}{s}" for a in grid.axes for s in ("min", "max")]
            raise FemError(f"unknown face {self.name!r} for a {grid.dim}D grid; faces are {faces}")
        ax = grid.axis_index(m.group(1))
        lo = grid.origin[ax]
        value = lo if m.group(2) == "min" else lo + grid.lengths[ax]
        return np.abs(points[:, ax] - value) <= _tol(grid)

    def __str__(self) -> str:
        return self.name


@dataclass(frozen=True)
class Plane(Selector):
    """The points with coordinate ``axis`` equal to ``value_mm``."""

    axis: str
    value_mm: float

    def mask(self, grid: Grid, points: np.ndarray) -> np.ndarray:
        return np.abs(points[:, grid.axis_index(self.axis)] - self.value_mm) <= _tol(grid)

    def __str__(self) -> str:
        return f"plane({self.axis}={self.value_mm:g})"


@dataclass(frozen=True)
class Box(Selector):
    """The points inside ``[lo, hi]`` per axis (mm, inclusive)."""

    lo: tuple[float, ...]
    hi: tuple[float, ...]

    def mask(self, grid: Grid, points: np.ndarray) -> np.ndarray:
        if len(self.lo) != grid.dim or len(self.hi) != grid.dim:
            raise FemError(f"box{self} needs {grid.dim} ranges for a {grid.dim}D grid")
        t = _tol(grid)
        lo, hi = np.asarray(self.lo), np.asarray(self.hi)
        return np.all((points >= lo - t) & (points <= hi + t), axis=1)

    def __str__(self) -> str:
        return "box(" + ", ".join(f"{a:g}:{b:g}" for a, b in zip(self.lo, self.hi, strict=True)) + ")"


@dataclass(frozen=True)
class Everywhere(Selector):
    """Every point."""

    def mask(self, grid: Grid, points: np.ndarray) -> np.ndarray:
        return np.ones(points.shape[0], dtype=bool)

    def __str__(self) -> str:
        return "all"


@dataclass(frozen=True)
class Predicate(Selector):
    """Any vectorised predicate ``fn(points) -> bool array`` on coordinates in mm."""

    fn: Callable[[np.ndarray], np.ndarray]
    name: str = "predicate"

    def mask(self, grid: Grid, points: np.ndarray) -> np.ndarray:
        return np.asarray(self.fn(points), dtype=bool)

    def __str__(self) -> str:
        return self.name


@dataclass(frozen=True)
class _Combined(Selector):
    op: str
    left: Selector
    right: Selector

    def mask(self, grid: Grid, points: np.ndarray) -> np.ndarray:
        a, b = self.left.mask(grid, points), self.right.mask(grid, points)
        return (a & b) if self.op == "&" else (a | b)

    def __str__(self) -> str:
        return f"({self.left} {self.op} {self.right})"


@dataclass(frozen=True)
class _Not(Selector):
    inner: Selector

    def mask(self, grid: Grid, points: np.ndarray) -> np.ndarray:
        return ~self.inner.mask(grid, points)

    def __str__(self) -> str:
        return f"~{self.inner}"


_TOKEN = re.compile(r"\s*(box\([^)]*\)|plane\([^)]*\)|[xyz](?:min|max)|all|[&|~()])")


def parse_selector(text: str, field: str = "selector") -> Selector:
    """Parse a selector expression such as ``"zmin & (xmax | box(0:10, 0:2))"``.

    Grammar: ``expr := term ('|' term)*``, ``term := factor ('&' factor)*``,
    ``factor := '~' factor | '(' expr ')' | face | 'all' | box(...) | plane(...)``.
    """
    if not isinstance(text, str) or not text.strip():
        raise FemError(f"{field} must be a selector expression such as 'zmin & xmax', got {text!r}")
    tokens, pos = [], 0
    stripped = text.rstrip()
    while pos < len(stripped):
        m = _TOKEN.match(stripped, pos)
        if not m:
            raise FemError(f"{field}: cannot read {stripped[pos:].strip()!r} in selector {text!r}; use faces "
                           "(xmin..zmax), all, box(a:b, ...), plane(x=v), &, |, ~ and parentheses")
        tokens.append(m.group(1))
        pos = m.end()
    sel, rest = _parse_expr(tokens, text, field)
    if rest:
        raise FemError(f"{field}: unexpected {' '.join(rest)!r} in selector {text!r}")
    return sel


def _parse_expr(tokens: list[str], text: str, field: str) -> tuple[Selector, list[str]]:
    left, tokens = _parse_term(tokens, text, field)
    while tokens and tokens[0] == "|":
        right, tokens = _parse_term(tokens[1:], text, field)
        left = left | right
    return left, tokens


def _parse_term(tokens: list[str], text: str, field: str) -> tuple[Selector, list[str]]:
    left, tokens = _parse_factor(tokens, text, field)
    while tokens and tokens[0] == "&":
        right, tokens = _parse_factor(tokens[1:], text, field)
        left = left & right
    return left, tokens


def _parse_factor(tokens: list[str], text: str, field: str) -> tuple[Selector, list[str]]:
    if not tokens:
        raise FemError(f"{field}: selector {text!r} ends too early")
    tok, rest = tokens[0], tokens[1:]
    if tok == "~":
        inner, rest = _parse_factor(rest, text, field)
        return ~inner, rest
    if tok == "(":
        inner, rest = _parse_expr(rest, text, field)
        if not rest or rest[0] != ")":
            raise FemError(f"{field}: missing ')' in selector {text!r}")
        return inner, rest[1:]
    if tok == "all":
        return Everywhere(), rest
    if tok.startswith("box("):
        return _parse_box(tok, text, field), rest
    if tok.startswith("plane("):
        m = re.fullmatch(r"plane\(\s*([xyz])\s*=\s*([-+0-9.eE]+)\s*\)", tok)
        try:
            value = float(m.group(2)) if m else None
        except ValueError:
            value = None
        if value is None:
            raise FemError(f"{field}: write a plane as plane(x=12.5) with a number in mm, got {tok!r}")
        return Plane(m.group(1), value), rest
    if re.fullmatch(r"[xyz](min|max)", tok):
        return Face(tok), rest
    raise FemError(f"{field}: unexpected {tok!r} in selector {text!r}")


def _parse_box(tok: str, text: str, field: str) -> Box:
    body = tok[4:-1]
    lo, hi = [], []
    for part in body.split(","):
        bounds = part.split(":")
        try:
            a, b = (float(v) for v in bounds)
        except ValueError:
            raise FemError(f"{field}: write a box as box(x0:x1, y0:y1, z0:z1) in mm, got {tok!r}") from None
        lo.append(min(a, b))
        hi.append(max(a, b))
    return Box(tuple(lo), tuple(hi))
