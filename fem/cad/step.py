"""STEP export of cuboid covers through OpenCASCADE (optional extra ``step``).

Each material's boxes (:func:`fem.cad.cuboids.cuboid_cover`, voxel index
units) become OpenCASCADE boxes ``origin + h * [lo, hi]`` in mm, fused by one
general Boolean fuse, and the coplanar faces left between fused boxes are
merged (``ShapeUpgrade_UnifySameDomain``). Every material is one named,
coloured body of an XCAF document, written as one multi-body STEP file in mm,
as in the paper (section 5).

OpenCASCADE comes from the package ``cadquery-ocp`` (module ``OCP``), not a
core dependency: without it :func:`write_step` raises
:class:`StepUnavailableError` saying how to install it.
"""

from __future__ import annotations

import os
from collections.abc import Iterator, Mapping, Sequence
from contextlib import contextmanager
from pathlib import Path
from typing import Any

import numpy as np

from fem.cad.cuboids import mirror_boxes_x
from fem.cad.meshes import PALETTE, check_material_name, check_placement
from fem.errors import FemError
from fem.output.io import atomic_write_with

__all__ = ["StepUnavailableError", "step_available", "write_step"]

INSTALL_HINT = "install the optional extra: pip install 'gripforge[step]'"


class StepUnavailableError(FemError, ImportError):
    """OpenCASCADE (module ``OCP``) is not installed."""


def step_available() -> bool:
    """Whether the optional OpenCASCADE bindings can be imported."""
    try:
        import OCP  # noqa: F401
    except ImportError:
        return False
    return True


def _require_ocp() -> None:
    try:
        import OCP  # noqa: F401
    except ImportError as exc:
        raise StepUnavailableError(f"STEP export needs OpenCASCADE (module OCP); {INSTALL_HINT}") from exc


def _shape_list() -> Any:
    """An empty list of shapes (``TopTools_ListOfShape``; OCP 8 names it ``List_TopoDS_Shape``)."""
    try:
        from OCP.TopTools import TopTools_ListOfShape
    except ImportError:
        from OCP.collections import List_TopoDS_Shape

        return List_TopoDS_Shape()
    return TopTools_ListOfShape()


def _solid(boxes: np.ndarray, hh: np.ndarray, org: np.ndarray) -> Any:
    """Fused, face-merged OpenCASCADE shape of the boxes (mm)."""
    from OCP.BRepAlgoAPI import BRepAlgoAPI_Fuse
    from OCP.BRepPrimAPI import BRepPrimAPI_MakeBox
    from OCP.gp import gp_Pnt
    from OCP.ShapeUpgrade import ShapeUpgrade_UnifySameDomain

    lo = org + boxes[:, :3] * hh
    hi = org + boxes[:, 3:] * hh
    shapes = [
        BRepPrimAPI_MakeBox(gp_Pnt(*map(float, a)), gp_Pnt(*map(float, b))).Shape()
        for a, b in zip(lo, hi, strict=True)
    ]
    if len(shapes) == 1:
        return shapes[0]
    args, tools = _shape_list(), _shape_list()
    args.Append(shapes[0])
    for s in shapes[1:]:
        tools.Append(s)
    fuse = BRepAlgoAPI_Fuse()
    fuse.SetArguments(args)
    fuse.SetTools(tools)
    fuse.SetRunParallel(True)
    fuse.Build()
    if not fuse.IsDone():
        raise RuntimeError("OpenCASCADE could not fuse the cuboids")
    unify = ShapeUpgrade_UnifySameDomain(fuse.Shape(), True, True, False)
    unify.Build()
    return unify.Shape()


@contextmanager
def _quiet_occ() -> Iterator[None]:
    """Silence OpenCASCADE's console messages below ``Message_Fail`` for a while."""
    try:
        from OCP.Message import Message, Message_Gravity

        seq = Message.DefaultMessenger_s().Printers()
        printers = [seq.Value(i) for i in range(1, seq.Length() + 1)]
        levels = [p.GetTraceLevel() for p in printers]
        for p in printers:
            p.SetTraceLevel(Message_Gravity.Message_Fail)
    except (ImportError, AttributeError):  # other OCP builds: stay verbose rather than fail
        printers, levels = [], []
    try:
        yield
    finally:
        for p, level in zip(printers, levels, strict=True):
            p.SetTraceLevel(level)


def _rgb(hex_rgba: str) -> tuple[float, float, float]:
    s = hex_rgba.lstrip("#")
    return tuple(int(s[i : i + 2], 16) / 255.0 for i in (0, 2, 4))  # type: ignore[return-value]


def write_step(
    boxes_by_material: Mapping[str, np.ndarray],
    path: str | os.PathLike[str],
    h: float | Sequence[float],
    origin: Sequence[float] = (0.0, 0.0, 0.0),
    mirror_x: bool = False,
    colors: Sequence[str] = PALETTE,
) -> Path:
    """Write one multi-body STEP file (mm), one named body per material.

    Parameters
    ----------
    boxes_by_material : mapping of str to ndarray (n, 6)
        Cuboid covers ``[i0, j0, k0, i1, j1, k1)`` per material; materials
        without boxes are left out.
    path : path-like
        Target ``.step`` file, written atomically.
    h, origin, mirror_x :
        The placement, as for the meshes (:func:`fem.cad.meshes.check_placement`): element edge
        lengths (mm), the coordinates (mm) of voxel corner ``(0, 0, 0)``, and whether to add the
        mirror image at ``x = 0``.
    colors : sequence of str
        ``#RRGGBB[AA]`` display colours, one per material in order.

    Raises
    ------
    StepUnavailableError
        If OpenCASCADE (``OCP``) is not installed.
    """
    _require_ocp()
    from OCP.IFSelect import IFSelect_ReturnStatus
    from OCP.Quantity import Quantity_Color, Quantity_TypeOfColor
    from OCP.STEPCAFControl import STEPCAFControl_Writer
    from OCP.STEPControl import STEPControl_StepModelType
    from OCP.TCollection import TCollection_ExtendedString
    from OCP.TDataStd import TDataStd_Name
    from OCP.TDocStd import TDocStd_Document
    from OCP.XCAFDoc import XCAFDoc_ColorType, XCAFDoc_DocumentTool

    hh, org = check_placement(h, origin, mirror_x)
    doc = TDocStd_Document(TCollection_ExtendedString("MDTV-XCAF"))
    shape_tool = XCAFDoc_DocumentTool.ShapeTool_s(doc.Main())
    color_tool = XCAFDoc_DocumentTool.ColorTool_s(doc.Main())
    n_bodies = 0
    for m, (name, boxes) in enumerate(boxes_by_material.items()):
        check_material_name(name)
        boxes = np.asarray(boxes, dtype=np.int64).reshape(-1, 6)
        if len(boxes) == 0:
            continue
        if np.any(boxes[:, 3:] <= boxes[:, :3]):
            raise FemError(f"boxes of material {name!r}: every box needs lo < hi on each axis")
        if mirror_x:
            boxes = mirror_boxes_x(boxes)
        label = shape_tool.AddShape(_solid(boxes, hh, org), False)
        TDataStd_Name.Set_s(label, TCollection_ExtendedString(name))
        r, g, b = _rgb(colors[m % len(colors)])
        color_tool.SetColor(
            label,
            Quantity_Color(r, g, b, Quantity_TypeOfColor.Quantity_TOC_RGB),
            XCAFDoc_ColorType.XCAFDoc_ColorGen,
        )
        n_bodies += 1
    if n_bodies == 0:
        raise FemError("no material has any box; there is nothing to write to STEP")

    def write(tmp: Path) -> None:
        with _quiet_occ():
            _write(tmp)

    def _write(tmp: Path) -> None:
        writer = STEPCAFControl_Writer()
        writer.SetNameMode(True)
        writer.SetColorMode(True)
        if not writer.Transfer(doc, STEPControl_StepModelType.STEPControl_AsIs):
            raise RuntimeError("OpenCASCADE could not transfer the bodies to STEP")
        if writer.Write(str(tmp)) != IFSelect_ReturnStatus.IFSelect_RetDone:
            raise RuntimeError(f"OpenCASCADE could not write {tmp}")

    Path(path).parent.mkdir(parents=True, exist_ok=True)
    return atomic_write_with(path, write)
