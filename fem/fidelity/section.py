"""The plane-strain section of a 3D scene: its (x, z) counterpart, valid for designs extruded along y.

A CPPN pattern is a function of (x, z) repeated along the depth axis y, so far
from the ends its gripper deforms in the (x, z) plane with ``eps_yy = 0``:
plane strain. The section stands for the whole depth ``L_y``: the 2D element
matrices carry the thickness ``t = L_y`` (``dV = t dx dz``), so strain energy,
forces, spring stiffness and Darcy flow power are those of the extruded body,
comparable with the 3D scene's.

What the section does not model: the end faces ``y = 0`` and ``y = L_y``.
Atmosphere there (the 3D gripper scene's ``ymin | ymax``) lets air into any
cavity that reaches them; the section assumes end caps that seal, and its
ends carry no load or support. A 3D design is judged airtight including its
ends; a 2D one only in its section.

The scene's parts map as follows (``y_0 = L_y / 2``, the mid-plane):

* ``grid.shape (nx, ny, nz)`` -> ``(nx, nz)``, element sizes ``(h_x, h_z)``;
* ``formulation = 'solid'`` -> ``'plane_strain'`` with ``thickness_mm = L_y``;
* faces ``ymin`` / ``ymax`` -> nothing (the section has no y boundary);
  other faces, ``all`` and x / z planes -> themselves;
* ``box(x0:x1, y0:y1, z0:z1)`` -> ``box(x0:x1, z0:z1)`` when ``y_0`` lies in
  ``[y0, y1]``, else nothing; ``plane(y=v)`` -> an error (no counterpart);
* ``a | b``, ``a & b``, ``~a`` -> the same on the mapped parts (nothing is the
  empty set: ``a | nothing = a``, ``a & nothing = nothing``, ``~nothing = all``);
* support components -> without ``'y'``; symmetry ``ymin`` / ``ymax`` -> dropped;
* output direction -> without its y component, renormalised;
* ``[[loads]]`` ``force_N`` -> without its y component, times ``N_3D / N_2D``
  (the nodes the selector picks in 3D and in 2D), so the resultant is kept.

A pressure condition or support whose selector maps to nothing is dropped
(a pressure on ``ymin`` alone); an output or load lost that way is an error
naming the key, as is a scene left without supports.
"""

from __future__ import annotations

import copy

import numpy as np

from fem.errors import FemError
from fem.fidelity.regrid import scene_grid
from fem.mesh import selectors as sel
from fem.mesh.grid import Grid

__all__ = ["section_scene_dict", "section_selector"]


def _map(node: sel.Selector, y0: float, where: str) -> sel.Selector | None:
    """The 2D counterpart of a 3D selector tree (None: it selects nothing in the section)."""
    if isinstance(node, sel.Face):
        return None if node.name.startswith("y") else node
    if isinstance(node, sel.Everywhere):
        return node
    if isinstance(node, sel.Plane):
        if node.axis == "y":
            raise FemError(f"{where}: {node} has no counterpart in the (x, z) section; select with faces or boxes")
        return node
    if isinstance(node, sel.Box):
        if len(node.lo) != 3:
            raise FemError(f"{where}: box{node} needs 3 ranges in a 3D scene")
        if not node.lo[1] - 1e-9 <= y0 <= node.hi[1] + 1e-9:
            return None
        return sel.Box((node.lo[0], node.lo[2]), (node.hi[0], node.hi[2]))
    if isinstance(node, sel._Combined):
        left, right = _map(node.left, y0, where), _map(node.right, y0, where)
        if node.op == "|":
            return left if right is None else right if left is None else left | right
        return None if left is None or right is None else left & right
    if isinstance(node, sel._Not):
        inner = _map(node.inner, y0, where)
        return sel.Everywhere() if inner is None else ~inner
    raise FemError(f"{where}: cannot map selector {node} to the (x, z) section")


def _num(v: float) -> str:
    return repr(float(v)).removesuffix(".0") if float(v).is_integer() else repr(float(v))


def _text(node: sel.Selector) -> str:
    """A selector tree written back in the scene's selector syntax (numbers at full precision)."""
    if isinstance(node, sel.Box):
        return "box(" + ", ".join(f"{_num(a)}:{_num(b)}" for a, b in zip(node.lo, node.hi, strict=True)) + ")"
    if isinstance(node, sel.Plane):
        return f"plane({node.axis}={_num(node.value_mm)})"
    if isinstance(node, sel._Combined):
        return f"({_text(node.left)} {node.op} {_text(node.right)})"
    if isinstance(node, sel._Not):
        return f"~{_text(node.inner)}"
    return str(node)  # faces and 'all'


def section_selector(text: str, y0_mm: float, where: str = "selector") -> str | None:
    """The (x, z) counterpart of a 3D selector expression at depth ``y0_mm``; None where it selects nothing."""
    mapped = _map(sel.parse_selector(text, where), y0_mm, where)
    return None if mapped is None else _text(mapped)


def _drop_y(vector: list, where: str) -> list[float]:
    if len(vector) != 3:
        raise FemError(f"{where} needs 3 components (x, y, z) in a 3D scene, got {vector!r}")
    return [float(vector[0]), float(vector[2])]


def section_scene_dict(data: dict) -> dict:
    """The plane-strain (x, z) section of a 3D scene dictionary (see the module docstring).

    Returns a new dictionary that :func:`fem.scene.scene_from_dict` reads as a 2D scene
    on the base grid's ``(nx, nz)`` elements.
    """
    if data.get("dimension") != 3:
        raise FemError(f"section: the scene must be 3D (dimension = 3), got dimension = {data.get('dimension')!r}")
    g3 = scene_grid(data)
    nx, ny, nz = g3.shape
    hx, hy, hz = g3.h
    depth = ny * hy
    y0 = 0.5 * depth
    g2 = Grid((nx, nz), (hx, hz))
    out = copy.deepcopy(data)
    out["dimension"] = 2
    out["grid"] = {**out["grid"], "shape": [nx, nz], "element_size_mm": hx if hx == hz else [hx, hz]}
    el = dict(out.get("elasticity", {}))
    if el.get("formulation", "solid") != "solid":
        raise FemError(f"section: elasticity.formulation = {el['formulation']!r} is not a 3D formulation")
    el["formulation"] = "plane_strain"
    el["thickness_mm"] = depth
    out["elasticity"] = el

    if "symmetry" in out:
        out["symmetry"] = [s for s in out["symmetry"] if not str(s).startswith("y")]
    pressures = []
    for i, pt in enumerate(out.get("pressure", [])):
        where = section_selector(pt["where"], y0, f"pressure[{i}].where")
        if where is not None:
            pressures.append({**pt, "where": where})
    if "pressure" in out:
        out["pressure"] = pressures

    supports = []
    for i, st in enumerate(out.get("supports", [])):
        where = section_selector(st["where"], y0, f"supports[{i}].where")
        comps = [c for c in st.get("components", ["x", "y", "z"]) if c != "y"]
        if where is None or not comps:
            continue
        supports.append({**st, "where": where, "components": comps})
    if not supports:
        raise FemError("section: no support of the scene has a counterpart in the (x, z) section (supports on "
                       "ymin/ymax or in y only); support a face the section keeps, e.g. zmax")
    out["supports"] = supports

    if "output" in out:
        ot = dict(out["output"])
        where = section_selector(ot["where"], y0, "output.where")
        if where is None:
            raise FemError(f"section: output.where = {ot['where']!r} has no counterpart in the (x, z) section")
        d = np.array(_drop_y(ot.get("direction", [1.0, 0.0, 0.0]), "output.direction"))
        if not np.linalg.norm(d) > 0:
            raise FemError("section: output.direction points along y only; the (x, z) section cannot measure it")
        ot["where"], ot["direction"] = where, [float(v) for v in d / np.linalg.norm(d)]
        out["output"] = ot

    loads = []
    for i, lt in enumerate(out.get("loads", [])):
        where = section_selector(lt["where"], y0, f"loads[{i}].where")
        if where is None:
            raise FemError(f"section: loads[{i}].where = {lt['where']!r} has no counterpart in the (x, z) section")
        n3 = sel.parse_selector(lt["where"]).nodes(g3).size
        n2 = sel.parse_selector(where).nodes(g2).size
        if n2 == 0:
            raise FemError(f"section: loads[{i}].where = {lt['where']!r} selects no node of the (x, z) section")
        force = _drop_y(lt["force_N"], f"loads[{i}].force_N")
        loads.append({**lt, "where": where, "force_N": [f * n3 / n2 for f in force]})
    if "loads" in out:
        out["loads"] = loads
    return out
