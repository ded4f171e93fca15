"""Shared synthetic data: a small design archive (mixed 2D/3D grids) and two rounds of grasp logs."""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

import pytest

from surrogate.archive import read_designs
from surrogate.synthetic import write_synthetic_archive, write_synthetic_logs

N_DESIGNS = 24
FIRST_ROUND = 16


@dataclass(frozen=True)
class Archive:
    designs: Path
    logs_r1: Path
    logs_r2: Path
    ids: list[str]


@pytest.fixture(scope="session")
def archive(tmp_path_factory) -> Archive:
    """24 designs; round r01 grasps the first 16 (2 files), round r02 the other 8 (1 file); easy force law."""
    root = tmp_path_factory.mktemp("archive")
    ids = write_synthetic_archive(root / "designs", N_DESIGNS, seed=7)
    recs = read_designs(root / "designs", ids)
    write_synthetic_logs(root / "logs_r1", [recs[i] for i in ids[:FIRST_ROUND]], seed=1, law="easy", rounds=("r01",))
    write_synthetic_logs(root / "logs_r2", [recs[i] for i in ids[FIRST_ROUND:]], seed=2, law="easy",
                         rounds=("r02",), n_files=1)
    return Archive(root / "designs", root / "logs_r1", root / "logs_r2", ids)
