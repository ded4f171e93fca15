"""Synthetic design archives and grasp logs with a known force law, for tests and benchmarks.

Nothing here is physics: designs are random smooth multi-material fields
with random simulated scalars, and the "measured" force follows a chosen law
plus Gaussian noise, so a model's error can be judged against the truth.

Laws (:func:`force_law`), with :math:`z_{SE} = (\\log_{10} SE + 1.3) / 0.4`,
:math:`z_D = (|D| - 1.75) / 0.75`, :math:`p` the solid share of the bottom
quarter of the design (a "contact pad" only the voxels show), :math:`o` a
per-object offset and :math:`\\rho^2 = dx^2 + dy^2` (mm):

* ``"exact_linear"``: :math:`F = 1 + 4\\,SE + 0.5 |D|` (what the paper's fit can represent);
* ``"linear"``: :math:`F = 1.5 + 0.5 z_{SE} + 0.4 z_D`;
* ``"easy"``: ``"exact_linear"`` plus :math:`o` (every model beats the mean on it);
* ``"voxel"``: :math:`F = \\operatorname{softplus}(1 + 0.4 z_{SE} + 0.3 z_D
  + 3 (p - \\bar p) + o - \\rho^2 / 150 - 0.15 \\log(1 + c))`;
* ``"hurdle"``: most grasps of some designs hold nothing, as in the lab: :math:`F = 0` unless
  :math:`z_D + 3 (p - 0.5) > 0`, then :math:`F = \\exp(0.3 + 0.4 z_{SE} + o)`.
"""

from __future__ import annotations

from collections.abc import Sequence
from pathlib import Path

import numpy as np
import pyarrow as pa
import pyarrow.parquet as pq

from fem.cad.voxels import material_occupancy
from fem.output.io import atomic_save_npz, atomic_write_bytes, atomic_write_json
from surrogate.archive import DesignRecord, design_record
from surrogate.dataset import GraspDataset, assemble
from surrogate.errors import SurrogateError
from surrogate.resample import CANONICAL_SHAPE, resample_cells
from surrogate.schema import LOG_COLUMNS, OBJECTS, campaign_round

__all__ = ["LAWS", "POSES", "force_law", "random_design", "synthetic_dataset", "synthetic_rows",
           "write_synthetic_archive", "write_synthetic_logs", "write_synthetic_responses"]

LAWS = ("exact_linear", "linear", "easy", "voxel", "hurdle")
MATERIALS = ("A-30", "A-85", "A-95")
#: Test poses ``(dx_mm, dy_mm, tx_deg, ty_deg)``, the centre first.
POSES: tuple[tuple[float, float, float, float], ...] = (
    (0.0, 0.0, 0.0, 0.0), (5.0, 0.0, 0.0, 0.0), (-5.0, 0.0, 0.0, 0.0), (0.0, 5.0, 0.0, 0.0), (0.0, 0.0, 10.0, 0.0),
)
OBJECT_OFFSET = {"sphere": 0.3, "cube": 0.0, "coin": -0.3}
#: Grids of the fake fidelity levels: 3D (nx, ny, nz) and one 2D (nx, nz) extrusion.
SHAPES: tuple[tuple[int, ...], ...] = ((8, 8, 16), (12, 12, 24), (16, 16, 32), (10, 20))


def random_design(rng: np.random.Generator, shape: Sequence[int], n_materials: int = 3) -> tuple[np.ndarray, dict]:
    """Random smooth fields ``r`` (``(m, *shape)``) and a matching ``result.json`` dict."""
    shape = tuple(int(s) for s in shape)
    coarse = rng.uniform(0, 1, size=(n_materials, *([3] * (len(shape) - 1)), 6))
    r = np.clip(resample_cells(coarse, shape) + rng.normal(0, 0.05, size=(n_materials, *shape)), 0, 1)
    domain_mm3 = 50.0 * 50.0 * 100.0
    names = MATERIALS[:n_materials]
    occ = material_occupancy(list(r), 0.5)
    se = float(10 ** rng.normal(-1.3, 0.4))
    result = {
        "status": "converged", "strain_energy_mJ": se, "output_displacement_mm": -float(rng.uniform(0.5, 3.0)),
        "energy_loss": float(rng.uniform(0, 10)),
        "volume_fractions": {n: float(r[k].mean()) for k, n in enumerate(names)},
        "threshold_volumes": {n: {"fraction": float(o.mean()), "volume_mm3": float(o.mean() * domain_mm3)}
                              for n, o in zip(names, occ, strict=True)},
        "sealing": {"checked": True, "sealed": bool(rng.uniform() < 0.7)},
    }
    return r, result


def _pad(record: DesignRecord) -> float:
    """Solid share of the bottom quarter (z) of the design's canonical channels."""
    solid = record.fields.sum(axis=0)
    return float(solid[..., : max(1, solid.shape[-1] // 4)].mean())


def force_law(law: str, record: DesignRecord, objects: np.ndarray, pose: np.ndarray, cycle: np.ndarray) -> np.ndarray:
    """Noise-free force (N) of grasps of one design (module docstring); ``pose`` is ``(n, 4)``."""
    if law not in LAWS:
        raise SurrogateError(f"law = {law!r}; choose one of {LAWS}")
    se, d = record.scalars["strain_energy_mJ"], abs(record.scalars["output_displacement_mm"])
    n = len(objects)
    off = np.array([OBJECT_OFFSET[o] for o in objects])
    if law in ("exact_linear", "easy"):
        return 1.0 + 4.0 * se + 0.5 * d + (off if law == "easy" else 0.0)
    z_se, z_d = (np.log10(se) + 1.3) / 0.4, (d - 1.75) / 0.75
    if law == "linear":
        return np.full(n, 1.5 + 0.5 * z_se + 0.4 * z_d)
    if law == "hurdle":
        holds = z_d + 3.0 * (_pad(record) - 0.5) > 0.0
        return np.exp(0.3 + 0.4 * z_se + off) * float(holds)
    rho2 = pose[:, 0] ** 2 + pose[:, 1] ** 2
    a = 1.0 + 0.4 * z_se + 0.3 * z_d + 3.0 * (_pad(record) - 0.5) + off - rho2 / 150.0 - 0.15 * np.log1p(cycle)
    return np.logaddexp(0.0, a)


def synthetic_rows(records: Sequence[DesignRecord], rng: np.random.Generator, law: str = "easy",
                   noise_N: float = 0.1, objects: Sequence[str] = OBJECTS,
                   poses: Sequence[Sequence[float]] = POSES, repeats: int = 1,
                   rounds: Sequence[str] = ("r01",)) -> dict[str, np.ndarray]:
    """Grasp rows (all :data:`~surrogate.dataset.ROW_COLUMNS`) of every design, object, pose and repeat.

    Designs are dealt to ``rounds`` in order (first share to the first round);
    ``plan_id`` is ``"<round>/plan"``. Forces are clipped at 0.
    """
    cols: dict[str, list] = {c: [] for c in LOG_COLUMNS}
    poses = np.asarray(poses, dtype=float)
    for k, rec in enumerate(records):
        rnd = rounds[k * len(rounds) // len(records)]
        cycle0 = int(rng.integers(0, 300))
        n = len(objects) * len(poses) * repeats
        obj = np.repeat(np.asarray(objects), len(poses) * repeats)
        pose = np.tile(np.repeat(poses, repeats, axis=0), (len(objects), 1))
        cycle = cycle0 + np.arange(n)
        f = force_law(law, rec, obj, pose, cycle) + rng.normal(0, noise_N, n)
        cols["design_id"] += [rec.design_id] * n
        cols["object"] += obj.tolist()
        for j, c in enumerate(("dx_mm", "dy_mm", "tx_deg", "ty_deg")):
            cols[c] += pose[:, j].tolist()
        cols["repeat"] += np.tile(np.arange(repeats), n // repeats).tolist()
        cols["cycle"] += cycle.tolist()
        cols["vacuum_kPa"] += [-60.0] * n
        cols["force_N"] += np.clip(f, 0.0, None).tolist()
        cols["failed"] += (f <= 0.05).tolist()
        cols["failure_mode"] += ["slip" if v <= 0.05 else "" for v in f]
        cols["rig_id"] += ["synthetic"] * n
        cols["timestamp"] += [f"2024-0{1 + rounds.index(rnd)}-01T00:00:{i % 60:02d}" for i in range(n)]
        cols["plan_id"] += [f"{rnd}/plan"] * n
    kinds = {"float": np.float64, "int": np.int64, "bool": bool, "str": str}
    out = {c: np.asarray(v, dtype=kinds[LOG_COLUMNS[c]]) for c, v in cols.items()}
    out["round"] = np.asarray([campaign_round(p) for p in out["plan_id"]], dtype=str)
    out["source"] = np.full(len(out["design_id"]), "memory")
    return out


def synthetic_dataset(n_designs: int = 30, seed: int = 0, law: str = "easy", noise_N: float = 0.1,
                      resolution: tuple[int, int, int] = CANONICAL_SHAPE, repeats: int = 1,
                      poses: Sequence[Sequence[float]] = POSES, rounds: Sequence[str] = ("r01",),
                      shapes: Sequence[Sequence[int]] = SHAPES) -> GraspDataset:
    """An in-memory dataset (no files): random designs of mixed grids, grasps under ``law``."""
    rng = np.random.default_rng(seed)
    records = []
    for k in range(n_designs):
        r, result = random_design(rng, shapes[k % len(shapes)])
        records.append(design_record(f"d{k:04d}", r, MATERIALS, result, resolution))
    rows = synthetic_rows(records, rng, law, noise_N, poses=poses, repeats=repeats, rounds=rounds)
    return assemble(rows, {r.design_id: r for r in records})


def write_synthetic_archive(root: str | Path, n_designs: int = 30, seed: int = 0,
                            shapes: Sequence[Sequence[int]] = SHAPES, prefix: str = "d") -> list[str]:
    """Write fake run folders ``root / <prefix>NNNN`` (config.json, result.json, design.npz); returns their ids."""
    root = Path(root)
    root.mkdir(parents=True, exist_ok=True)
    rng = np.random.default_rng(seed)
    ids = []
    for k in range(n_designs):
        shape = tuple(shapes[k % len(shapes)])
        r, result = random_design(rng, shape)
        did = f"{prefix}{k:04d}"
        run = root / did
        run.mkdir(exist_ok=True)
        scene = {"name": "synthetic", "dimension": len(shape), "grid": {"shape": list(shape)},
                 "materials": [{"name": m, "limit": 0.2} for m in MATERIALS]}
        atomic_write_json(run / "config.json", {"scene": scene, "settings": {"seed": seed}, "cost": {}})
        atomic_write_json(run / "result.json", result)
        mat_map = np.zeros(shape, dtype=np.int32)
        for j, occ in enumerate(material_occupancy(list(r), 0.5), start=1):
            mat_map[occ] = j
        atomic_save_npz(run / "design.npz", x=r, r=r, material_map=mat_map, materials=np.array(MATERIALS))
        ids.append(did)
    return ids


def write_synthetic_responses(run_dirs: Sequence[str | Path], seed: int = 0, spacing_mm: float = 4.0) -> None:
    """Write a fake actuated response (``response.json``, ``response.npz``) into each run folder.

    The surface is the box of the paper's whole gripper, ``[-50, 50] x [0, 50] x [0, 100]`` mm, sampled every
    ``spacing_mm`` on its faces (2,704 nodes at 4 mm, as many as a 4 mm design's surface), moved down by a
    random collapsed stroke; the scalars are random in the ranges the lab's designs span.
    """
    from surrogate.response import RESPONSE_FILE, RESPONSE_VERSION, SURFACE_FILE

    lo, hi = np.array([-50.0, 0.0, 0.0]), np.array([50.0, 50.0, 100.0])
    faces = []
    for axis in range(3):
        others = [a for a in range(3) if a != axis]
        g = [np.arange(lo[a], hi[a] + 1e-9, spacing_mm) for a in others]
        u, v = np.meshgrid(*g, indexing="ij")
        for side in (lo[axis], hi[axis]):
            f = np.empty((u.size, 3))
            f[:, axis], f[:, others[0]], f[:, others[1]] = side, u.ravel(), v.ravel()
            faces.append(f)
    points = np.vstack(faces)
    rng = np.random.default_rng(seed)
    for run in run_dirs:
        run = Path(run)
        stroke = float(rng.uniform(0.5, 60.0))
        shape = np.clip(1.0 - points[:, 2] / 100.0, 0.0, 1.0)[:, None]
        disp = stroke * shape * np.array([0.0, 0.0, -1.0])
        atomic_save_npz(run / SURFACE_FILE, points_mm=points, displacement_mm=disp,
                        area_mm2=np.full(points.shape[0], spacing_mm**2),
                        compliance_mm_per_N=rng.uniform(0.01, 10.0, points.shape[0]), axis_mm=np.array([0.0, 25.0]),
                        step_mm=np.array(4.0))
        atomic_write_json(run / RESPONSE_FILE, {
            "version": RESPONSE_VERSION, "vacuum_set_kPa": -74.0, "leak_ratio": float(rng.uniform(0.0, 1e-3)),
            "vacuum_at_gripper_kPa": float(rng.uniform(-74.0, -30.0)),
            "stroke_per_kPa_mm": float(rng.uniform(0.5, 300)),
            "collapsed_stroke_mm": stroke, "collapse_nodes": 0, "dropped_elements": 0, "settings": {}})


def write_synthetic_logs(log_dir: str | Path, records: Sequence[DesignRecord], seed: int = 0, law: str = "voxel",
                         noise_N: float = 0.1, n_files: int = 2, repeats: int = 1,
                         poses: Sequence[Sequence[float]] = POSES, rounds: Sequence[str] = ("r01",),
                         name: str = "grasps") -> list[Path]:
    """Write the grasps of ``records`` as ``n_files`` Parquet files under ``log_dir``; returns their paths."""
    log_dir = Path(log_dir)
    log_dir.mkdir(parents=True, exist_ok=True)
    rows = synthetic_rows(records, np.random.default_rng(seed), law, noise_N, poses=poses, repeats=repeats,
                          rounds=rounds)
    n = len(rows["design_id"])
    paths = []
    for k, part in enumerate(np.array_split(np.arange(n), n_files)):
        table = pa.table({c: pa.array(rows[c][part].tolist()) for c in LOG_COLUMNS})
        sink = pa.BufferOutputStream()
        pq.write_table(table, sink)
        path = log_dir / f"{name}-{k:02d}.parquet"
        atomic_write_bytes(path, sink.getvalue().to_pybytes())
        paths.append(path)
    return paths
