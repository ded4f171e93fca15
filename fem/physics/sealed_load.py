"""A fixed pressure load: the vacuum face's pressure on a sealed membrane, in place of the Darcy model.

The Darcy model finds, for every design, where the pressure drops from the
vacuum port to the atmosphere, and loads the structure with ``F = -T p``. Its
simplest design-independent stand-in is the load of a membrane that seals the
port itself: the whole pressure difference acts on the vacuum face, as a
surface traction (gauge pressure ``p`` on a face with outward normal ``n``)

.. math::

    \\mathbf{t} = -p\\,\\mathbf{n},\\qquad
    \\mathbf{f}_a = \\mathbf{t} \\int_{\\Gamma} N_a \\, dA
                 = -p\\,\\mathbf{n}\\, w_a \\prod_{b \\in \\text{face}} h_b

(``t`` in 2D multiplies the area too), with the consistent nodal weights of
bilinear faces ``w_a = prod_b (1/2 at the face's ends along b, else 1)``: a
quarter of an element face at a corner, a half on an edge. A vacuum
(``p < 0``) on the top face pulls it up, towards the port.

The resultant equals the Darcy load's exactly along the face normal for every
design: the consistent coupling gives ``sum_a (T p)_{a,z} = int dp/dz dV =
oint p n_z dA``, and with atmosphere (0) on the opposite face only the vacuum
face remains. The distribution does not: the Darcy load sits wherever the
design's walls hold the pressure, the fixed load on the vacuum face only. So
this load suits scenes whose designs seal at the port (a lid), and screening
where the load's path matters less than its size; it makes no energy-loss
``EL`` (no flow), so the ``'lin'`` and ``'exp'`` costs, which penalise ``EL``,
cannot be used with it (``'unpen'`` and ``'compliance'`` can), and the run folder
checks no sealing.
"""

from __future__ import annotations

import copy
import itertools

import numpy as np

from fem.errors import FemError
from fem.fidelity.regrid import scene_grid
from fem.mesh.grid import Grid
from fem.mesh.selectors import Face, parse_selector

__all__ = ["sealed_membrane_loads", "sealed_scene_dict", "vacuum_face"]


def vacuum_face(data: dict) -> tuple[str, float]:
    """The face and gauge pressure (MPa) of the scene's vacuum condition (the largest ``|value_MPa|``).

    The condition's selector must be one face (``'zmax'``): the fixed load needs its normal.
    """
    conditions = data.get("pressure") or []
    if not conditions:
        raise FemError("fixed pressure: the scene has no [[pressure]] condition to take the vacuum from")
    source = max(conditions, key=lambda c: abs(float(c.get("value_MPa", 0.0))))
    where, value = str(source.get("where", "")).strip(), float(source.get("value_MPa", 0.0))
    if not isinstance(parse_selector(where, "pressure.where"), Face):
        raise FemError(f"fixed pressure: the vacuum condition's where = {where!r} is not one face; the fixed load "
                       "needs the vacuum on one face (e.g. 'zmax'), or keep the Darcy model (pressure = 'darcy')")
    if value == 0.0:
        raise FemError("fixed pressure: every [[pressure]] value is 0, so there is no load")
    return where, value


def sealed_membrane_loads(grid: Grid, face: str, pressure_MPa: float, thickness_mm: float = 1.0) -> list[dict]:
    """``[[loads]]`` tables (per-node forces in N) of the pressure ``pressure_MPa`` on ``face``.

    One table per class of face node (interior, edge, corner), so that each
    node gets its consistent weight (module docstring).
    """
    axis = grid.axis_index(face[0])
    sign = 1.0 if face.endswith("max") else -1.0
    in_face = [a for a in range(grid.dim) if a != axis]
    area = float(np.prod([grid.h[a] for a in in_face])) * (thickness_mm if grid.dim == 2 else 1.0)
    loads = []
    for ends in itertools.product((False, True), repeat=len(in_face)):
        parts = [face]
        weight = 1.0
        for a, at_end in zip(in_face, ends, strict=True):
            name = grid.axes[a]
            parts.append(f"({name}min | {name}max)" if at_end else f"~({name}min | {name}max)")
            weight *= 0.5 if at_end else 1.0
        where = " & ".join(parts)
        if parse_selector(where).nodes(grid).size == 0:
            continue
        force = [0.0] * grid.dim
        force[axis] = -pressure_MPa * sign * weight * area
        loads.append({"where": where, "force_N": force})
    return loads


def sealed_scene_dict(data: dict) -> dict:
    """The scene without its Darcy model, loaded by the sealed-membrane pressure of its vacuum face."""
    if "darcy" not in data:
        raise FemError("fixed pressure: the scene has no [darcy] model to replace; it is loaded already")
    face, value = vacuum_face(data)
    grid = scene_grid(data)
    thickness = float(data.get("elasticity", {}).get("thickness_mm", 1.0))
    out = copy.deepcopy(data)
    out.pop("darcy")
    out.pop("pressure", None)
    out["loads"] = list(out.get("loads", [])) + sealed_membrane_loads(grid, face, value, thickness)
    return out
