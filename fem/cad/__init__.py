"""From designs to CAD: occupancy per material, cuboid cover, meshes (STL/3MF), STEP.

Pipeline (paper section 5, docs/method.md, section 14)::

    variables --material_occupancy--> occupancy per material (nx, ny, nz) bool
              --cuboid_cover--> boxes [i0, j0, k0, i1, j1, k1) (voxel indices)
              --boxes_to_mesh--> watertight trimesh in mm (optionally mirrored at x = 0); parts that
                 touch only along an edge or at a corner are taken apart (separate_sheets), so STL
                 and 3MF files are 2-manifold with every vertex at its own position
              --write_stl / write_3mf / export_meshes--> files (atomic writes)
              --write_step--> multi-body STEP (optional extra ``step``)

Names are imported lazily, so ``import fem.cad`` loads neither trimesh nor
OpenCASCADE until they are used.
"""

from __future__ import annotations

import importlib
from typing import Any

_EXPORTS = {
    "CoverReport": "cuboids",
    "cover_counts": "cuboids",
    "cover_report": "cuboids",
    "cuboid_cover": "cuboids",
    "mirror_boxes_x": "cuboids",
    "material_occupancy": "voxels",
    "boxes_to_mesh": "meshes",
    "export_meshes": "meshes",
    "material_meshes": "meshes",
    "occupancy_mesh": "meshes",
    "write_3mf": "meshes",
    "write_stl": "meshes",
    "separate_sheets": "sheets",
    "StepUnavailableError": "step",
    "step_available": "step",
    "write_step": "step",
}

__all__ = sorted(_EXPORTS)


def __getattr__(name: str) -> Any:
    if name in _EXPORTS:
        return getattr(importlib.import_module(f"{__name__}.{_EXPORTS[name]}"), name)
    raise AttributeError(f"module {__name__!r} has no attribute {name!r}")


def __dir__() -> list[str]:
    return sorted(set(globals()) | set(__all__))
