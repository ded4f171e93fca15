"""Grasp datasets: the log store joined with the design archive.

A :class:`GraspDataset` holds, per grasp row, the index of its design, the
scene features (object, pose, cycle count, vacuum) and the retention force;
per design (stored once, however many grasps it has) the simulated scalars
(SE, D, EL, volumes, sealing) and the voxel channels on the canonical grid.
Rows are kept in a canonical order (sorted by design, object, plan, time,
pose, ...), so the same grasps give the same dataset whichever files they
were split into, and :attr:`GraspDataset.fingerprint` (SHA-256 of the feature
spec, every row column but the source file, and the design ids with their
content digests) identifies the data a model was trained on.
"""

from __future__ import annotations

import hashlib
import json
from collections.abc import Mapping, Sequence
from dataclasses import dataclass, field, replace
from pathlib import Path

import numpy as np

from surrogate.archive import DesignRecord, read_design, read_designs
from surrogate.contact import contact_features, grasp_key, transformed_contact_features
from surrogate.errors import SurrogateError
from surrogate.features import POSE_COLUMNS, FeatureSpec, scene_features
from surrogate.resample import CANONICAL_SHAPE
from surrogate.response import RESPONSE_SCALARS
from surrogate.schema import LOG_COLUMNS, OBJECTS, read_log_store

__all__ = ["CENTRE_POSE", "ROW_COLUMNS", "GraspDataset", "assemble", "build_dataset", "query_dataset",
           "read_query_design"]

#: ``(dx_mm, dy_mm, tx_deg, ty_deg)`` of the centre pose, where predictions are made.
CENTRE_POSE: tuple[float, float, float, float] = (0.0, 0.0, 0.0, 0.0)

#: Row columns a dataset keeps: the log schema plus the campaign round and the source file digest.
ROW_COLUMNS: tuple[str, ...] = (*LOG_COLUMNS, "round", "source")
_SORT_KEYS = ("design_id", "object", "plan_id", "timestamp", "repeat", "cycle", *POSE_COLUMNS, "vacuum_kPa",
              "force_N")


@dataclass(frozen=True, eq=False)
class GraspDataset:
    """Grasps with their designs' features, ready for :meth:`fit` and :meth:`predict`.

    Attributes
    ----------
    spec : FeatureSpec
        Materials, canonical grid and channel definition.
    design_ids, design_digests : tuple of str
        The designs (sorted) and the SHA-256 of each one's data.
    design_scalars : ndarray, shape (n_designs, len(spec.scalar_names))
        Simulated scalars per design.
    voxels : ndarray of float32, shape (n_designs, n_channels, nx, ny, nz)
        Channels per design on the canonical grid.
    design_index : ndarray of int64, shape (n,)
        Row -> design.
    scene : ndarray, shape (n, len(spec.scene_names))
        Scene features per row.
    y : ndarray, shape (n,)
        Retention force (N); NaN in a query dataset.
    rows : dict of str to ndarray
        The row columns :data:`ROW_COLUMNS`.
    fingerprint : str
        SHA-256 of the data (module docstring).
    log_files : tuple of dict
        ``{"path", "sha256", "rows"}`` of the logs read (empty when built in memory).
    """

    spec: FeatureSpec
    design_ids: tuple[str, ...]
    design_digests: tuple[str, ...]
    design_scalars: np.ndarray
    voxels: np.ndarray
    design_index: np.ndarray
    scene: np.ndarray
    y: np.ndarray
    rows: dict[str, np.ndarray]
    fingerprint: str
    log_files: tuple[dict, ...] = field(default=())

    def __len__(self) -> int:
        return int(self.design_index.shape[0])

    @property
    def n_designs(self) -> int:
        return len(self.design_ids)

    @property
    def groups(self) -> np.ndarray:
        """Design id of every row (the grouping of design-level splits)."""
        return self.rows["design_id"]

    @property
    def rounds(self) -> np.ndarray:
        """Campaign round of every row."""
        return self.rows["round"]

    @property
    def objects(self) -> np.ndarray:
        return self.rows["object"]

    @property
    def has_target(self) -> bool:
        return bool(len(self) and np.all(np.isfinite(self.y)))

    def tabular(self) -> np.ndarray:
        """Design scalars and scene features per row, ``(n, len(spec.tabular_names))`` float64."""
        return np.concatenate([self.design_scalars[self.design_index], self.scene], axis=1)

    def centre_mask(self, tol: float = 1e-9) -> np.ndarray:
        """Rows at the centre pose (:math:`|dx|, |dy|, |t_x|, |t_y| \\le` ``tol``)."""
        return np.all(np.stack([np.abs(self.rows[c]) <= tol for c in POSE_COLUMNS]), axis=0)

    def subset(self, idx: np.ndarray | Sequence[int]) -> GraspDataset:
        """The rows ``idx`` (in that order) with only the designs they use."""
        idx = np.asarray(idx, dtype=np.int64)
        if idx.ndim != 1 or (idx.size and (idx.min() < 0 or idx.max() >= len(self))):
            raise SurrogateError(f"subset indices must be 1-D row numbers in [0, {len(self)})")
        used, inverse = np.unique(self.design_index[idx], return_inverse=True)
        rows = {k: v[idx] for k, v in self.rows.items()}
        ids = tuple(self.design_ids[i] for i in used)
        digests = tuple(self.design_digests[i] for i in used)
        return GraspDataset(self.spec, ids, digests, self.design_scalars[used], self.voxels[used],
                            inverse.astype(np.int64), self.scene[idx], self.y[idx], rows,
                            _fingerprint(self.spec, rows, ids, digests), self.log_files)

    def summary(self) -> dict:
        """Counts for reports: rows, designs, rows per object, rounds, fingerprint."""
        obj, n = np.unique(self.objects, return_counts=True)
        return {"rows": len(self), "designs": self.n_designs,
                "rows_per_object": {str(o): int(c) for o, c in zip(obj, n, strict=True)},
                "rounds": sorted(set(self.rounds.tolist())), "fingerprint": self.fingerprint}


def _column_bytes(a: np.ndarray) -> bytes:
    if a.dtype.kind == "U":
        return "\x1f".join(a.tolist()).encode("utf-8")
    if a.dtype.kind == "b":
        return a.astype("|b1").tobytes()
    if a.dtype.kind in "iu":
        return a.astype("<i8").tobytes()
    return a.astype("<f8").tobytes()


def _fingerprint(spec: FeatureSpec, rows: Mapping[str, np.ndarray], ids: Sequence[str],
                 digests: Sequence[str]) -> str:
    h = hashlib.sha256()
    h.update(json.dumps(spec.to_dict(), sort_keys=True).encode())
    n = len(rows["design_id"])
    h.update(f"rows={n}".encode())
    for name in ROW_COLUMNS:
        if name == "source":  # which file a row came from does not change the data
            continue
        h.update(name.encode() + b"\0" + _column_bytes(np.asarray(rows[name])) + b"\0")
    for i, d in zip(ids, digests, strict=True):
        h.update(f"{i}\0{d}\0".encode())
    return h.hexdigest()


def _infer_spec(records: Mapping[str, DesignRecord]) -> FeatureSpec:
    if not records:
        raise SurrogateError("no designs to build a dataset from")
    mats: list[str] = []
    for i in sorted(records):
        mats += [m for m in records[i].materials if m not in mats]
    first = records[sorted(records)[0]]
    res = tuple(first.fields.shape[1:])
    for r in records.values():
        if tuple(r.fields.shape[1:]) != res or r.channels != first.channels:
            raise SurrogateError("designs were read at different resolutions or channel modes; read them with one spec")
    response = all(r.surface is not None and all(k in r.scalars for k in RESPONSE_SCALARS)
                   for r in records.values())
    return FeatureSpec(tuple(mats), res, first.channels, OBJECTS, response)


def assemble(rows: Mapping[str, np.ndarray], records: Mapping[str, DesignRecord], spec: FeatureSpec | None = None,
             log_files: Sequence[dict] = (), contact: Mapping[tuple, np.ndarray] | None = None) -> GraspDataset:
    """Join grasp rows with design records.

    Parameters
    ----------
    rows : mapping of str to ndarray
        The columns :data:`ROW_COLUMNS` (as :func:`surrogate.schema.rows_from_table` returns them).
    records : mapping of str to DesignRecord
        At least every design the rows name.
    spec : FeatureSpec, optional
        Default: the union of the records' materials (sorted design ids,
        first appearance), their resolution and channel mode, all objects.
    log_files : sequence of dict, optional
        The log files the rows came from.
    contact : mapping, optional
        Contact features already computed, by :func:`surrogate.contact.grasp_key` (the records of those
        grasps' designs need no surface).
    """
    missing_cols = [c for c in ROW_COLUMNS if c not in rows]
    if missing_cols:
        raise SurrogateError(f"grasp rows lack column(s) {missing_cols}")
    n = len(rows["design_id"])
    if n == 0:
        raise SurrogateError("the logs hold no grasp rows; a dataset needs at least one")
    used = sorted(set(np.asarray(rows["design_id"]).tolist()))
    absent = [i for i in used if i not in records]
    if absent:
        raise SurrogateError(f"no design record for design_id {absent[:5]}")
    records = {i: records[i] for i in used}
    spec = _infer_spec(records) if spec is None else spec
    order = np.lexsort(tuple(np.asarray(rows[k]) for k in reversed(_SORT_KEYS)))
    cols = {k: np.asarray(rows[k])[order] for k in ROW_COLUMNS}
    ids = tuple(used)
    lookup = {d: k for k, d in enumerate(ids)}
    design_index = np.fromiter((lookup[d] for d in cols["design_id"].tolist()), dtype=np.int64, count=n)
    scalars = np.stack([records[i].scalar_vector(spec) for i in ids])
    voxels = np.stack([records[i].voxels(spec) for i in ids])
    digests = tuple(records[i].digest for i in ids)
    scene = scene_features(cols, spec)
    if spec.response:
        surfaces = {i: records[i].surface for i in ids if records[i].surface is not None}
        scene = np.concatenate([scene, contact_features(cols, surfaces, contact)], axis=1)
    y = np.asarray(cols["force_N"], dtype=np.float64)
    return GraspDataset(spec, ids, digests, scalars, voxels, design_index, scene, y, cols,
                        _fingerprint(spec, cols, ids, digests), tuple(log_files))


def build_dataset(log_dirs: Sequence[str | Path], designs_dir: str | Path, spec: FeatureSpec | None = None, *,
                  resolution: tuple[int, int, int] = CANONICAL_SHAPE, channels: str = "occupancy",
                  on_missing_design: str = "error", response: bool = False) -> GraspDataset:
    """Read the log store(s) and the designs they name, and join them.

    Parameters
    ----------
    log_dirs : sequence of path
        Log-store folders (every ``*.parquet`` under them).
    designs_dir : path
        The design archive: ``designs_dir / design_id`` is a run folder.
    spec : FeatureSpec, optional
        A model's spec (to predict with it); by default inferred from the designs.
    resolution, channels, response : optional
        Canonical grid, channel mode and whether to use the designs' actuated response
        (``response.json``, :mod:`surrogate.response`) when ``spec`` is not given.
    on_missing_design : {'error', 'drop'}
        Grasps of designs absent from the archive: fail, or drop those rows.

    Raises
    ------
    SurrogateError
        For any unreadable or inconsistent log or run folder (message names it).
    """
    logs = read_log_store(log_dirs)
    if spec is not None:
        resolution, channels, response = spec.resolution, spec.channels, spec.response
    records = read_designs(designs_dir, logs.columns["design_id"].tolist(), resolution, channels, on_missing_design,
                           response)
    cols = logs.columns
    keep = np.isin(cols["design_id"], list(records))
    if not keep.all():
        cols = {k: v[keep] for k, v in cols.items()}
    return assemble(cols, records, spec, logs.files)


def query_dataset(records: Sequence[DesignRecord], spec: FeatureSpec, objects: Sequence[str] = OBJECTS, *,
                  cycle: int = 0, vacuum_kPa: float = -60.0, pose: Sequence[float] = CENTRE_POSE,
                  contact: Mapping[tuple, np.ndarray] | None = None) -> GraspDataset:
    """Rows to predict: every design with every object at one pose (default the centre), no force.

    Parameters
    ----------
    records : sequence of DesignRecord
        The designs, read with ``spec``'s resolution and channels.
    spec : FeatureSpec
        The model's spec.
    objects : sequence of str
        Objects to grasp.
    cycle : int
        Cycle count of the gripper (0: fresh).
    vacuum_kPa : float
        Gauge vacuum (negative).
    pose : sequence of float
        ``(dx_mm, dy_mm, tx_deg, ty_deg)``.
    contact : mapping, optional
        Contact features already computed (:func:`read_query_design`), as :func:`assemble` takes them.
    """
    if not records:
        raise SurrogateError("no designs to predict; give at least one run folder")
    if len(pose) != 4:
        raise SurrogateError(f"pose needs (dx_mm, dy_mm, tx_deg, ty_deg), got {list(pose)}")
    if not vacuum_kPa < 0 or cycle < 0:
        raise SurrogateError(f"vacuum_kPa must be negative and cycle >= 0, got {vacuum_kPa}, {cycle}")
    ids = [r.design_id for r in records]
    if len(set(ids)) != len(ids):
        raise SurrogateError(f"two run folders have the same name (design_id): {sorted(ids)}")
    objects = list(objects)
    n = len(ids) * len(objects)
    rows: dict[str, np.ndarray] = {
        "design_id": np.repeat(np.asarray(ids, dtype=str), len(objects)),
        "object": np.tile(np.asarray(objects, dtype=str), len(ids)),
        "repeat": np.zeros(n, dtype=np.int64), "cycle": np.full(n, int(cycle), dtype=np.int64),
        "vacuum_kPa": np.full(n, float(vacuum_kPa)), "force_N": np.full(n, np.nan),
        "failed": np.zeros(n, dtype=bool),
    }
    for c, v in zip(POSE_COLUMNS, pose, strict=True):
        rows[c] = np.full(n, float(v))
    for c in ("failure_mode", "rig_id", "timestamp", "plan_id", "round", "source"):
        rows[c] = np.full(n, "query" if c in ("rig_id", "plan_id", "round") else "", dtype="<U8")
    return assemble(rows, {r.design_id: r for r in records}, spec, contact=contact)


def read_query_design(run_dir: str | Path, spec: FeatureSpec, objects: Sequence[str] = OBJECTS,
                      pose: Sequence[float] = CENTRE_POSE) -> tuple[DesignRecord, dict[tuple, np.ndarray]]:
    """Read a run folder for :func:`query_dataset` and compute its grasps' contact features at once.

    Returns the record, without its actuated surface (which only the contact features need), and the
    features by :func:`surrogate.contact.grasp_key` (empty when ``spec`` has no response features). What
    one design needs, in a form cheap to send back from a worker process (:mod:`surrogate.parallel`).
    """
    record = read_design(run_dir, spec.resolution, spec.channels, spec.response)
    if record.surface is None:
        return record, {}
    features = {grasp_key(record.design_id, o, pose): transformed_contact_features(record.surface, o, pose)
                for o in objects}
    return replace(record, surface=None), features
