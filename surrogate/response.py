"""The actuated response of a design: simulated scalars of the printed gripper under the test vacuum.

The optimiser's SE and D are those of the grey design on the optimisation's
load case (a spring at the output edge, the Darcy load of the grey field).
What the gripper does on the rig is set by the thresholded design, mirrored
to the whole gripper, under the rig's vacuum, with its chamber collapsing
against the mounting plate. That simulation (:mod:`loop.lab.response`, the
mechanics of the virtual lab without any object) writes ``response.json``
into the run folder; this module reads it and turns it into model inputs.

``response.json`` holds::

    {"version": 1, "vacuum_set_kPa": -74.0, "leak_ratio": ..., "vacuum_at_gripper_kPa": ...,
     "stroke_per_kPa_mm": ..., "collapsed_stroke_mm": ..., "collapse_nodes": ..., "settings": {...}}

* ``leak_ratio`` :math:`\\rho = G / G_\\text{open}`, the design's Darcy
  conductance over the empty domain's; ``vacuum_at_gripper_kPa`` the vacuum
  left at the gripper, :math:`P_\\text{set} / (1 + \\rho / \\rho_{1/2})`;
* ``stroke_per_kPa_mm``: the largest free displacement per kPa (linear, no
  contact);
* ``collapsed_stroke_mm``: the largest surface displacement in the collapsed
  state (the free response at the gripper's vacuum, stopped by the plate).

Model inputs (:data:`RESPONSE_SCALARS`): :math:`\\rho`, :math:`|P|`, and the two
strokes as :math:`\\log_{10} \\max(s, 10^{-6})` (they span orders of magnitude).

``response.npz`` holds the whole gripper's exposed surface nodes
(:class:`ActuatedSurface`): where they are, where the collapsed state moves
them, their tributary areas and normal compliances; :mod:`surrogate.contact` meets them with the
object of each grasp.
"""

from __future__ import annotations

import functools
import math
import zipfile
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from fem.output.io import read_json_object
from surrogate.errors import SurrogateError

__all__ = ["RESPONSE_FILE", "RESPONSE_KEYS", "RESPONSE_SCALARS", "RESPONSE_VERSION", "SURFACE_FILE",
           "ActuatedSurface", "read_response", "read_surface", "response_scalars"]

#: File name of the actuated response in a run folder.
RESPONSE_FILE = "response.json"
#: File name of the actuated surface beside it.
SURFACE_FILE = "response.npz"
#: Version of the file's content (a new one is written when the simulation changes).
RESPONSE_VERSION = 2
#: Numeric keys the file must hold.
RESPONSE_KEYS = ("vacuum_set_kPa", "leak_ratio", "vacuum_at_gripper_kPa", "stroke_per_kPa_mm",
                 "collapsed_stroke_mm")
#: Model inputs derived from the file, in order.
RESPONSE_SCALARS = ("leak_ratio", "vacuum_magnitude_kPa", "log10_stroke_per_kPa_mm", "log10_collapsed_stroke_mm")

_FIX = "run `gripforge lab respond DESIGNS_DIR` to (re)write it"


def read_response(run_dir: str | Path) -> dict:
    """The ``response.json`` of a run folder, checked (numbers finite, current version).

    Raises
    ------
    SurrogateError
        When the file is absent, unreadable, of another version or lacks a key; the message names the fix.
    """
    path = Path(run_dir) / RESPONSE_FILE
    where = f"design {Path(run_dir).name} ({path})"
    if not path.is_file():
        raise SurrogateError(f"{where}: no {RESPONSE_FILE}, which a model with response features needs; {_FIX}")
    data = read_json_object(path, where, SurrogateError, _FIX)
    if data.get("version") != RESPONSE_VERSION:
        got = data.get("version")
        raise SurrogateError(f"{where}: version {got!r}, the surrogate reads version {RESPONSE_VERSION}; {_FIX}")
    bad = [k for k in RESPONSE_KEYS if isinstance(data.get(k), bool) or not isinstance(data.get(k), int | float)
           or not math.isfinite(data[k])]
    if bad:
        raise SurrogateError(f"{where}: key(s) {bad} missing or not finite numbers; {_FIX}")
    return data


def response_scalars(response: dict) -> dict[str, float]:
    """Model inputs :data:`RESPONSE_SCALARS` of a response (as :func:`read_response` returns it)."""
    return {"leak_ratio": float(response["leak_ratio"]),
            "vacuum_magnitude_kPa": abs(float(response["vacuum_at_gripper_kPa"])),
            "log10_stroke_per_kPa_mm": math.log10(max(float(response["stroke_per_kPa_mm"]), 1e-6)),
            "log10_collapsed_stroke_mm": math.log10(max(float(response["collapsed_stroke_mm"]), 1e-6))}


@dataclass(frozen=True, eq=False)
class ActuatedSurface:
    """The whole gripper's exposed surface nodes, undeformed and in the collapsed state (mm, gripper frame).

    Attributes
    ----------
    points : ndarray, shape (n, 3)
    displacement : ndarray, shape (n, 3)
    area : ndarray, shape (n,)
        Tributary area of each node (mm^2).
    compliance : ndarray, shape (n,)
        Normal compliance of the node's surface patch (mm/N).
    axis : ndarray, shape (2,)
        ``(x, y)`` of the gripper's axis (where a centred object sits).
    step : float
        The grid's smallest element size (mm); the approach searches in half steps.
    """

    points: np.ndarray
    displacement: np.ndarray
    area: np.ndarray
    compliance: np.ndarray
    axis: np.ndarray
    step: float

    @functools.cached_property
    def actuated_points(self) -> np.ndarray:
        """:math:`y_i = x_i + u_i`, the collapsed surface (computed once)."""
        return self.points + self.displacement

    @functools.cached_property
    def median_compliance(self) -> float:
        """The median patch compliance of the surface (mm/N; computed once)."""
        return float(np.median(self.compliance)) if self.compliance.size else 0.0

    def digest_bytes(self) -> bytes:
        return b"".join(np.ascontiguousarray(a, dtype=np.float64).tobytes()
                        for a in (self.points, self.displacement, self.area, self.compliance, self.axis,
                                  np.asarray(self.step)))


def read_surface(run_dir: str | Path) -> ActuatedSurface:
    """The ``response.npz`` of a run folder, checked (shapes agree, values finite)."""
    path = Path(run_dir) / SURFACE_FILE
    where = f"design {Path(run_dir).name} ({path})"
    if not path.is_file():
        raise SurrogateError(f"{where}: no {SURFACE_FILE}, which a model with response features needs; {_FIX}")
    keys = ("points_mm", "displacement_mm", "area_mm2", "compliance_mm_per_N", "axis_mm", "step_mm")
    try:
        with np.load(path, allow_pickle=False) as data:
            missing = [k for k in keys if k not in data.files]
            if missing:
                raise SurrogateError(f"{where}: no array(s) {missing}; {_FIX}")
            arrays = {k: np.array(data[k], dtype=np.float64) for k in keys}
    except (OSError, ValueError, zipfile.BadZipFile) as exc:
        if isinstance(exc, SurrogateError):
            raise
        raise SurrogateError(f"{where}: not a readable .npz file ({exc}); {_FIX}") from None
    x, u, a = arrays["points_mm"], arrays["displacement_mm"], arrays["area_mm2"]
    c = arrays["compliance_mm_per_N"]
    ok = (x.ndim == 2 and x.shape[1:] == (3,) and u.shape == x.shape and a.shape == x.shape[:1]
          and c.shape == a.shape and arrays["axis_mm"].shape == (2,) and arrays["step_mm"].size == 1)
    if not ok or not all(np.all(np.isfinite(v)) for v in arrays.values()):
        raise SurrogateError(f"{where}: arrays of the wrong shapes or not finite; {_FIX}")
    return ActuatedSurface(x, u, a, c, arrays["axis_mm"], float(arrays["step_mm"]))
