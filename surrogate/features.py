"""What the models see: the feature specification and the per-row scene features.

A :class:`FeatureSpec` fixes the materials (channel order), the canonical
voxel grid, the channel definition and therefore the names and order of every
tabular column. A model remembers the spec it was fitted with and refuses a
dataset built with another one, so columns can never be silently permuted.

Design scalars (one row per design)::

    strain_energy_mJ, log10_strain_energy_mJ, output_displacement_mm, energy_loss, sealed, sealing_checked,
    volume_fraction_<material>..., volume_mm3_<material>...

and, with ``response=True``, the actuated response (:data:`surrogate.response.RESPONSE_SCALARS`)::

    leak_ratio, vacuum_magnitude_kPa, log10_stroke_per_kPa_mm, log10_collapsed_stroke_mm

SE spans orders of magnitude between designs (the paper's range is 0.003 to
0.2 mJ), so it also enters as :math:`\\log_{10} \\max(SE, 10^{-12})`.

Scene features (one row per grasp)::

    object_<name>... (one-hot), dx_mm, dy_mm, tx_deg, ty_deg, log1p_cycle, vacuum_kPa

and, with ``response=True``, the contact features of the actuated gripper and
the object at the grasp's pose (:data:`surrogate.contact.CONTACT_FEATURES`).

Channels (``channels``):

* ``"occupancy"`` (default): the soft share of each material in an element
  under the cascade of variables :math:`r_1 .. r_m` (topology, then material
  selectors), :math:`\\phi_k = r_1 \\cdots r_k (1 - r_{k+1})` with
  :math:`r_{m+1} = 0`; the shares sum to the solid fraction :math:`r_1` and
  threshold to :func:`fem.cad.voxels.material_occupancy` at 0.5;
* ``"variables"``: the filtered variables :math:`r_k` themselves.
"""

from __future__ import annotations

from collections.abc import Mapping
from dataclasses import dataclass, field

import numpy as np

from surrogate.contact import CONTACT_FEATURES
from surrogate.errors import SurrogateError
from surrogate.names import OBJECTS
from surrogate.resample import CANONICAL_SHAPE
from surrogate.response import RESPONSE_SCALARS

__all__ = ["CHANNEL_MODES", "DESIGN_SCALARS", "POSE_COLUMNS", "FeatureSpec", "cascade_occupancy",
           "scene_features"]

CHANNEL_MODES = ("occupancy", "variables")
#: Design scalars independent of the materials.
DESIGN_SCALARS = ("strain_energy_mJ", "log10_strain_energy_mJ", "output_displacement_mm", "energy_loss", "sealed",
                  "sealing_checked")
#: Pose columns of a grasp, taken as they are.
POSE_COLUMNS = ("dx_mm", "dy_mm", "tx_deg", "ty_deg")


def cascade_occupancy(r: np.ndarray) -> np.ndarray:
    """Soft material shares :math:`\\phi_k = r_1 \\cdots r_k (1 - r_{k+1})` of cascaded variables ``r`` ``(m, ...)``."""
    r = np.clip(np.asarray(r, dtype=np.float64), 0.0, 1.0)
    prefix = np.cumprod(r, axis=0)
    nxt = np.concatenate([r[1:], np.zeros_like(r[:1])], axis=0)
    return prefix * (1.0 - nxt)


@dataclass(frozen=True)
class FeatureSpec:
    """Materials, canonical grid and channel definition of a dataset.

    Parameters
    ----------
    materials : tuple of str
        Material names, one voxel channel each, in cascade order.
    resolution : tuple of int
        Canonical voxel grid ``(nx, ny, nz)``.
    channels : {'occupancy', 'variables'}
        What a channel holds (module docstring).
    objects : tuple of str
        Object names of the one-hot columns.
    response : bool
        Whether the design scalars include the actuated response and the scene the contact features
        (:mod:`surrogate.response`, :mod:`surrogate.contact`; each run folder's ``response.json`` and
        ``response.npz``).
    """

    materials: tuple[str, ...]
    resolution: tuple[int, int, int] = CANONICAL_SHAPE
    channels: str = "occupancy"
    objects: tuple[str, ...] = field(default=OBJECTS)
    response: bool = False

    def __post_init__(self) -> None:
        mats = tuple(str(m) for m in self.materials)
        if not mats or len(set(mats)) != len(mats):
            raise SurrogateError(f"feature spec: materials must be distinct names, at least one, got {list(mats)}")
        res = tuple(int(n) for n in self.resolution)
        if len(res) != 3 or min(res) < 2:
            raise SurrogateError(f"feature spec: resolution must be 3 cell counts >= 2 (nx, ny, nz), got {list(res)}")
        if self.channels not in CHANNEL_MODES:
            raise SurrogateError(f"feature spec: channels = {self.channels!r}; choose one of {CHANNEL_MODES}")
        objs = tuple(str(o) for o in self.objects)
        if not objs or len(set(objs)) != len(objs):
            raise SurrogateError(f"feature spec: objects must be distinct names, got {list(objs)}")
        object.__setattr__(self, "materials", mats)
        object.__setattr__(self, "resolution", res)
        if not isinstance(self.response, bool):
            raise SurrogateError(f"feature spec: response must be true or false, got {self.response!r}")
        object.__setattr__(self, "objects", objs)

    @property
    def n_channels(self) -> int:
        return len(self.materials)

    @property
    def design_scalar_names(self) -> tuple[str, ...]:
        """The material-independent design scalars: :data:`DESIGN_SCALARS`, then the response's if used."""
        return DESIGN_SCALARS + (RESPONSE_SCALARS if self.response else ())

    @property
    def scalar_names(self) -> tuple[str, ...]:
        return (self.design_scalar_names + tuple(f"volume_fraction_{m}" for m in self.materials)
                + tuple(f"volume_mm3_{m}" for m in self.materials))

    @property
    def scene_names(self) -> tuple[str, ...]:
        return (tuple(f"object_{o}" for o in self.objects) + POSE_COLUMNS + ("log1p_cycle", "vacuum_kPa")
                + (CONTACT_FEATURES if self.response else ()))

    @property
    def tabular_names(self) -> tuple[str, ...]:
        return self.scalar_names + self.scene_names

    def to_dict(self) -> dict:
        out = {"materials": list(self.materials), "resolution": list(self.resolution),
               "channels": self.channels, "objects": list(self.objects)}
        if self.response:  # absent when false: specs (and data fingerprints) of earlier models stay as they were
            out["response"] = True
        return out

    @classmethod
    def from_dict(cls, data: Mapping) -> FeatureSpec:
        extra = sorted(set(data) - {"materials", "resolution", "channels", "objects", "response"})
        if extra or "materials" not in data:
            raise SurrogateError(f"feature spec: unknown key(s) {extra} or no 'materials'; "
                                 "give materials, resolution, channels, objects, response")
        return cls(tuple(data["materials"]), tuple(data.get("resolution", CANONICAL_SHAPE)),
                   str(data.get("channels", "occupancy")), tuple(data.get("objects", OBJECTS)),
                   data.get("response", False))


def scene_features(columns: Mapping[str, np.ndarray], spec: FeatureSpec) -> np.ndarray:
    """Scene matrix of grasp rows without the contact features: object one-hot, pose, cycle, vacuum (float64).

    The cycle count enters as :math:`\\log(1 + c)`: wear is fast early and slow later.
    """
    obj = np.asarray(columns["object"])
    unknown = sorted(set(obj.tolist()) - set(spec.objects))
    if unknown:
        raise SurrogateError(f"objects {unknown} are not among the model's objects {list(spec.objects)}")
    onehot = (obj[:, None] == np.asarray(spec.objects)[None, :]).astype(np.float64)
    pose = np.stack([np.asarray(columns[c], dtype=np.float64) for c in POSE_COLUMNS], axis=1)
    cyc = np.log1p(np.asarray(columns["cycle"], dtype=np.float64))[:, None]
    vac = np.asarray(columns["vacuum_kPa"], dtype=np.float64)[:, None]
    return np.concatenate([onehot, pose, cyc, vac], axis=1)
