"""A scene at another resolution: the same domain, physics and conditions on a finer or coarser grid.

Scenes state their conditions in mm (selectors, boxes, the filter radius,
the Darcy drainage length), so most of a scene carries over unchanged. What
depends on the grid is rewritten:

* ``grid``: ``n_a = max(1, floor(L_a / h + 1e-9))`` elements along each axis
  ``a`` of length ``L_a``, of size ``h_a = L_a / n_a`` (the domain is kept
  exactly; elements are at least the asked size ``h``, e.g. 50 mm at 4 mm is 12
  elements of 4.17 mm);
* ``filter.radius_mm``: the base's physical radius ``R``, floored at
  ``1.5 min(h_a)`` (the scenes' default and the smallest cone that reaches the
  face neighbours; below ``min(h_a)`` the filter is the identity and
  checkerboards return):

  .. math:: R' = \\max(R, 1.5 \\min_a h'_a)

* ``darcy.ds``: the drainage length in mm, ``d_s = ds_elements * min(h)``
  (2 elements by default) or ``ds_mm``, is kept in mm, floored at two elements
  of the new mesh (the public codes spread the pressure drop over two
  elements): ``d_s' = max(d_s, 2 min_a h'_a)``, written as ``ds_elements = 2``
  where the floor is what binds;
* ``[[loads]]``: nodal forces are per node, so each load's force is scaled by
  ``N / N'`` (nodes it selects before / after), keeping its resultant.

The output spring (shared by the output nodes), pressures and supports need
nothing: they are totals or mm already.
"""

from __future__ import annotations

import copy
import math

from fem.errors import FemError
from fem.mesh.grid import Grid
from fem.mesh.selectors import parse_selector

__all__ = ["DS_FLOOR_ELEMENTS", "FILTER_FLOOR_ELEMENTS", "drainage_length_mm", "filter_radius_mm", "regrid_shape",
           "regrid_scene_dict", "scene_grid"]

#: The filter radius is at least this many (smallest) element sizes.
FILTER_FLOOR_ELEMENTS = 1.5
#: The Darcy drainage length is at least this many (smallest) element sizes.
DS_FLOOR_ELEMENTS = 2.0


def scene_grid(data: dict) -> Grid:
    """The grid of a scene dictionary (``grid.shape`` and ``grid.element_size_mm``)."""
    try:
        g = data["grid"]
        shape = [int(n) for n in g["shape"]]
        h = g["element_size_mm"]
    except (KeyError, TypeError, ValueError):
        raise FemError("scene: [grid] needs shape = [nx, (ny,) nz] and element_size_mm") from None
    h = [float(h)] * len(shape) if isinstance(h, (int, float)) else [float(v) for v in h]
    return Grid(tuple(shape), tuple(h))


def regrid_shape(lengths: tuple[float, ...], element_size_mm: float) -> tuple[tuple[int, ...], tuple[float, ...]]:
    """Elements per axis and their sizes for a target element size (see the module docstring)."""
    if not (math.isfinite(element_size_mm) and element_size_mm > 0):
        raise FemError(f"element_size_mm must be a positive number, got {element_size_mm!r}")
    shape = tuple(max(1, math.floor(L / element_size_mm + 1e-9)) for L in lengths)
    return shape, tuple(L / n for L, n in zip(lengths, shape, strict=True))


def filter_radius_mm(data: dict, h: tuple[float, ...]) -> float:
    """The base scene's filter radius (its default is ``1.5 min(h)`` of its own grid), floored for grid ``h``."""
    base_h = scene_grid(data).h
    radius = float(data.get("filter", {}).get("radius_mm", FILTER_FLOOR_ELEMENTS * min(base_h)))
    return max(radius, FILTER_FLOOR_ELEMENTS * min(h))


def drainage_length_mm(darcy: dict, base_h: tuple[float, ...]) -> float:
    """The Darcy drainage length ``d_s`` (mm) of a scene's ``[darcy]`` table on its grid."""
    if "ds_mm" in darcy:
        return float(darcy["ds_mm"])
    return float(darcy.get("ds_elements", 2.0)) * min(base_h)


def _rescale_loads(loads: list[dict], old: Grid, new: Grid, drop: tuple[int, ...] = ()) -> list[dict]:
    """Per-node forces scaled by ``N_old / N_new`` (components ``drop`` removed), so each resultant is kept."""
    out = []
    for i, load in enumerate(loads):
        where = load.get("where")
        n_old = parse_selector(where, f"loads[{i}].where").nodes(old).size
        n_new = parse_selector(where, f"loads[{i}].where").nodes(new).size
        if n_new == 0:
            raise FemError(f"loads[{i}].where = {where!r} selects no node of the {new.shape} grid; "
                           "use a face, edge or box that the coarser grid resolves")
        force = [float(f) * n_old / n_new for c, f in enumerate(load["force_N"]) if c not in drop]
        out.append({**load, "force_N": force})
    return out


def regrid_scene_dict(data: dict, element_size_mm: float) -> dict:
    """The scene dictionary ``data`` on a grid of (about) ``element_size_mm`` (see the module docstring).

    Returns a new dictionary; ``data`` is not changed. A grid that is already the
    one asked for returns an equal copy.
    """
    old = scene_grid(data)
    shape, h = regrid_shape(old.lengths, element_size_mm)
    out = copy.deepcopy(data)
    if shape == old.shape:
        return out
    new = Grid(shape, h)
    out["grid"] = {**out["grid"], "shape": list(shape),
                   "element_size_mm": h[0] if len(set(h)) == 1 else list(h)}
    out["filter"] = {**out.get("filter", {}), "radius_mm": filter_radius_mm(data, h)}
    if "darcy" in out:
        dt = dict(out["darcy"])
        ds = drainage_length_mm(dt, old.h)
        floor = DS_FLOOR_ELEMENTS * min(h)
        dt.pop("ds_mm", None)
        dt.pop("ds_elements", None)
        if ds <= floor * (1 + 1e-12):
            dt["ds_elements"] = int(DS_FLOOR_ELEMENTS) if DS_FLOOR_ELEMENTS.is_integer() else DS_FLOOR_ELEMENTS
        else:
            dt["ds_mm"] = ds
        out["darcy"] = dt
    if out.get("loads"):
        out["loads"] = _rescale_loads(out["loads"], old, new)
    return out
