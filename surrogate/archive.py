"""The design archive: a folder of run folders, one per design, named by ``design_id``.

From each run folder the surrogate reads

* ``result.json``: ``strain_energy_mJ`` (SE), ``output_displacement_mm`` (D),
  ``energy_loss`` (EL), ``volume_fractions`` (mean of each variable),
  ``threshold_volumes`` (``{material: {fraction, volume_mm3}}``) and
  ``sealing`` (``{checked, sealed, ...}``);
* ``design.npz``: ``r``, the filtered variables ``(m, *grid shape)``, and
  ``materials``, their names in cascade order (without it, the names of
  ``config.json``'s ``scene.materials``);
* ``response.json`` and ``response.npz`` (only when asked for,
  ``response=True``): the actuated response and surface (:mod:`surrogate.response`).

The fields go onto the canonical grid (:func:`surrogate.resample.to_canonical`)
as channels of :func:`surrogate.features.cascade_occupancy` (or the raw
variables), so designs from any fidelity level, 2D or 3D, sit side by side.
"""

from __future__ import annotations

import hashlib
import json
import math
import zipfile
from collections.abc import Iterable
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from fem.output.io import read_json_object
from surrogate.errors import SurrogateError
from surrogate.features import CHANNEL_MODES, FeatureSpec, cascade_occupancy
from surrogate.resample import CANONICAL_SHAPE, to_canonical
from surrogate.response import ActuatedSurface, read_response, read_surface, response_scalars
from surrogate.schema import check_design_id

__all__ = ["DesignRecord", "design_materials", "design_record", "read_design", "read_designs"]


@dataclass(frozen=True, eq=False)
class DesignRecord:
    """One design as the surrogate sees it.

    Attributes
    ----------
    design_id : str
        The run folder's name.
    materials : tuple of str
        The design's own materials, in cascade order (channel order of ``fields``).
    scalars : dict of str to float
        :data:`surrogate.features.DESIGN_SCALARS`, and :data:`surrogate.response.RESPONSE_SCALARS`
        when the design was read with its response.
    volume_fraction, volume_mm3 : dict of str to float
        Per material: mean of its variable, and volume after the 0.5 threshold.
    fields : ndarray of float32
        ``(len(materials), *resolution)`` channels on the canonical grid.
    source_shape : tuple of int
        The design's own grid.
    channels : str
        What ``fields`` holds (``'occupancy'`` or ``'variables'``).
    digest : str
        SHA-256 of the scalars, fields and surface: changes whenever the design's data does.
    surface : ActuatedSurface or None
        The actuated surface (read with ``response=True``).
    """

    design_id: str
    materials: tuple[str, ...]
    scalars: dict[str, float]
    volume_fraction: dict[str, float]
    volume_mm3: dict[str, float]
    fields: np.ndarray
    source_shape: tuple[int, ...]
    channels: str
    digest: str
    surface: ActuatedSurface | None = None

    def scalar_vector(self, spec: FeatureSpec) -> np.ndarray:
        """The design's scalars in ``spec.scalar_names`` order (absent materials: 0)."""
        extra = [m for m in self.materials if m not in spec.materials]
        if extra:
            raise SurrogateError(f"design {self.design_id}: material(s) {extra} are not among the model's "
                                 f"materials {list(spec.materials)}; retrain with designs that use them")
        absent = [k for k in spec.design_scalar_names if k not in self.scalars]
        if absent:
            raise SurrogateError(f"design {self.design_id} was read without {absent}; the model uses the actuated "
                                 "response: read the design with response=True")
        vals = [self.scalars[k] for k in spec.design_scalar_names]
        vals += [self.volume_fraction.get(m, 0.0) for m in spec.materials]
        vals += [self.volume_mm3.get(m, 0.0) for m in spec.materials]
        return np.asarray(vals, dtype=np.float64)

    def voxels(self, spec: FeatureSpec) -> np.ndarray:
        """Channels in ``spec.materials`` order (absent materials: zeros), ``(n_channels, *resolution)`` float32."""
        if tuple(self.fields.shape[1:]) != spec.resolution or self.channels != spec.channels:
            raise SurrogateError(f"design {self.design_id} was read at {self.fields.shape[1:]} ({self.channels}), "
                                 f"the spec needs {spec.resolution} ({spec.channels}); read it with that spec")
        out = np.zeros((spec.n_channels, *spec.resolution), dtype=np.float32)
        for k, m in enumerate(self.materials):
            out[spec.materials.index(m)] = self.fields[k]
        return out


def _number(result: dict, key: str, where: str) -> float:
    value = result.get(key)
    if isinstance(value, bool) or not isinstance(value, int | float) or not math.isfinite(value):
        raise SurrogateError(f"{where}/result.json: {key!r} is {value!r}; the surrogate needs a finite number "
                             "(re-run the design, or a scene with an output edge for D)")
    return float(value)


def _read_json(path: Path, where: str) -> dict:
    if not path.is_file():
        raise SurrogateError(f"{where}: no {path.name}; is this a run folder written by gripforge optimize?")
    return read_json_object(path, f"{where}/{path.name}", SurrogateError)


def design_materials(run_dir: Path, npz_names: list[str] | None, n: int, where: str) -> tuple[str, ...]:
    """Material names of a design: ``design.npz['materials']`` or ``config.json``'s ``scene.materials``."""
    if npz_names is None:
        cfg = _read_json(run_dir / "config.json", where)
        try:
            npz_names = [str(m["name"]) for m in cfg["scene"]["materials"]]
        except (KeyError, TypeError):
            raise SurrogateError(f"{where}: design.npz has no 'materials' and config.json no scene.materials "
                                 "names") from None
    if len(npz_names) != n:
        raise SurrogateError(f"{where}: {len(npz_names)} material name(s) for {n} field(s) in design.npz 'r'")
    return tuple(npz_names)


def read_design(run_dir: str | Path, resolution: tuple[int, int, int] = CANONICAL_SHAPE,
                channels: str = "occupancy", response: bool = False) -> DesignRecord:
    """Read one run folder.

    Parameters
    ----------
    run_dir : path
        The run folder (its name is the ``design_id``).
    resolution : tuple of int
        Canonical grid of the channels.
    channels : {'occupancy', 'variables'}
        Channel definition (:mod:`surrogate.features`).
    response : bool
        Also read ``response.json`` and ``response.npz`` (the actuated response's scalars join the
        design's; its surface gives the contact features).

    Raises
    ------
    SurrogateError
        For a missing folder or file, a missing or non-finite result field, or
        fields whose shape does not fit the materials.
    """
    run_dir = Path(run_dir)
    where = f"design {run_dir.name} ({run_dir})"
    if not run_dir.is_dir():
        raise SurrogateError(f"{where}: no such run folder")
    if channels not in CHANNEL_MODES:
        raise SurrogateError(f"channels = {channels!r}; choose one of {CHANNEL_MODES}")
    result = _read_json(run_dir / "result.json", where)
    npz = run_dir / "design.npz"
    if not npz.is_file():
        raise SurrogateError(f"{where}: no design.npz; is this a run folder written by gripforge optimize?")
    try:
        with np.load(npz, allow_pickle=False) as data:
            if "r" not in data:
                raise SurrogateError(f"{where}/design.npz: no array 'r' (filtered fields); keys {sorted(data.files)}")
            r = np.array(data["r"], dtype=np.float64)
            names = [str(s) for s in data["materials"].tolist()] if "materials" in data else None
    except (OSError, ValueError, zipfile.BadZipFile) as exc:
        if isinstance(exc, SurrogateError):
            raise
        raise SurrogateError(f"{where}/design.npz: not a readable .npz file ({exc})") from None
    if r.ndim not in (3, 4) or not np.all(np.isfinite(r)):
        raise SurrogateError(f"{where}/design.npz: 'r' must be finite with shape (m, nx, nz) or (m, nx, ny, nz), "
                             f"got {r.shape}")
    materials = design_materials(run_dir, names, r.shape[0], where)
    extra = response_scalars(read_response(run_dir)) if response else None
    surface = read_surface(run_dir) if response else None
    return design_record(run_dir.name, r, materials, result, resolution, channels, where, extra, surface)


def design_record(design_id: str, r: np.ndarray, materials: tuple[str, ...], result: dict,
                  resolution: tuple[int, int, int] = CANONICAL_SHAPE, channels: str = "occupancy",
                  where: str | None = None, response: dict[str, float] | None = None,
                  surface: ActuatedSurface | None = None) -> DesignRecord:
    """Build a :class:`DesignRecord` from a design's filtered fields ``r`` and its ``result.json`` contents.

    Parameters
    ----------
    design_id : str
        The design's name.
    r : ndarray
        Filtered variables ``(m, nx, nz)`` or ``(m, nx, ny, nz)``.
    materials : tuple of str
        Names of the ``m`` materials in cascade order.
    result : dict
        The run's ``result.json`` (the keys of the module docstring).
    resolution, channels :
        Canonical grid and channel mode.
    where : str, optional
        Name of the design in error messages.
    response : dict, optional
        The actuated response's model inputs (:func:`surrogate.response.response_scalars`).
    surface : ActuatedSurface, optional
        The actuated surface (contact features).
    """
    where = where or f"design {design_id}"
    if channels not in CHANNEL_MODES:
        raise SurrogateError(f"channels = {channels!r}; choose one of {CHANNEL_MODES}")
    r = np.asarray(r, dtype=np.float64)
    if r.ndim not in (3, 4) or r.shape[0] != len(materials):
        raise SurrogateError(f"{where}: 'r' has shape {r.shape} for materials {list(materials)}")
    scalars = {k: _number(result, k, where) for k in ("strain_energy_mJ", "output_displacement_mm", "energy_loss")}
    if scalars["strain_energy_mJ"] < 0:
        raise SurrogateError(f"{where}/result.json: strain_energy_mJ = {scalars['strain_energy_mJ']} is negative")
    scalars["log10_strain_energy_mJ"] = float(np.log10(max(scalars["strain_energy_mJ"], 1e-12)))
    sealing = result.get("sealing") or {}
    if not isinstance(sealing, dict):
        raise SurrogateError(f"{where}/result.json: 'sealing' must be an object")
    checked = bool(sealing.get("checked", "sealed" in sealing))
    scalars["sealed"] = float(bool(sealing.get("sealed", False))) if checked else 0.0
    scalars["sealing_checked"] = float(checked)
    scalars.update(response or {})
    vf = result.get("volume_fractions")
    tv = result.get("threshold_volumes")
    if not isinstance(vf, dict) or not isinstance(tv, dict):
        raise SurrogateError(f"{where}/result.json: needs 'volume_fractions' and 'threshold_volumes' objects")
    missing = [m for m in materials if m not in vf or m not in tv]
    if missing:
        raise SurrogateError(f"{where}/result.json: no volume_fractions/threshold_volumes entry for {missing}")
    volume_fraction = {m: _number(vf, m, where) for m in materials}
    if any(not isinstance(tv[m], dict) for m in materials):
        raise SurrogateError(f"{where}/result.json: threshold_volumes entries must be objects with volume_mm3")
    volume_mm3 = {m: _number(tv[m], "volume_mm3", where) for m in materials}
    fields = cascade_occupancy(r) if channels == "occupancy" else np.clip(r, 0.0, 1.0)
    canon = to_canonical(fields, resolution).astype(np.float32)
    h = hashlib.sha256()
    h.update(json.dumps([list(materials), scalars, volume_fraction, volume_mm3, channels], sort_keys=True).encode())
    h.update(np.ascontiguousarray(canon).tobytes())
    if surface is not None:
        h.update(surface.digest_bytes())
    return DesignRecord(design_id, tuple(materials), scalars, volume_fraction, volume_mm3, canon,
                        tuple(r.shape[1:]), channels, h.hexdigest(), surface)


def read_designs(designs_dir: str | Path, design_ids: Iterable[str],
                 resolution: tuple[int, int, int] = CANONICAL_SHAPE,
                 channels: str = "occupancy", on_missing: str = "error", response: bool = False
                 ) -> dict[str, DesignRecord]:
    """Read the run folders ``designs_dir / design_id`` of the given designs.

    Parameters
    ----------
    on_missing : {'error', 'drop'}
        What a design id without a run folder does: raise (naming up to five
        of them), or leave it out of the result.
    response : bool
        Also read each folder's actuated response (:func:`read_design`).
    """
    root = Path(designs_dir)
    if not root.is_dir():
        raise SurrogateError(f"design archive {root}: no such folder; give --designs, the folder of run folders")
    if on_missing not in ("error", "drop"):
        raise SurrogateError(f"on_missing = {on_missing!r}; choose 'error' or 'drop'")
    ids = sorted(set(design_ids))
    for i in ids:
        check_design_id(i, f"design archive {root}")
    absent = [i for i in ids if not (root / i).is_dir()]
    if absent and on_missing == "error":
        more = f" and {len(absent) - 5} more" if len(absent) > 5 else ""
        raise SurrogateError(f"design archive {root}: no run folder for design_id {absent[:5]}{more}; "
                             "give the archive that holds them (--designs)")
    return {i: read_design(root / i, resolution, channels, response) for i in ids if i not in absent}
