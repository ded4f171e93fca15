"""What every benchmark records about its machine: the CPU model and the code's commit, not the architecture."""

from __future__ import annotations

import re
import shutil
import subprocess
from pathlib import Path

import pytest

from experiments.bench.machine import ROOT, git_commit, machine, repo_relative


def test_machine_names_the_cpu_model_and_the_commit():
    record = machine()
    assert set(record) == {"cpu", "cores", "load_average_1min", "python", "commit"}
    assert record["cpu"] not in ("", "x86_64", "aarch64")  # the model, not the architecture
    assert record["cores"] >= 1 and record["load_average_1min"] >= 0


@pytest.mark.skipif(shutil.which("git") is None or not (ROOT / ".git").exists(), reason="not a git checkout")
def test_the_commit_is_the_checkouts_head_marked_dirty_when_tracked_files_differ():
    head = subprocess.run(["git", "rev-parse", "--short", "HEAD"], cwd=ROOT, capture_output=True, text=True,
                          check=True).stdout.strip()
    dirty = subprocess.run(["git", "status", "--porcelain", "--untracked-files=no"], cwd=ROOT, capture_output=True,
                           text=True, check=True).stdout.strip()
    assert re.fullmatch(r"[0-9a-f]{7,}(-dirty)?", git_commit())
    assert git_commit() == (f"{head}-dirty" if dirty else head)


def test_a_path_outside_the_repository_is_recorded_by_its_name_only(tmp_path: Path):
    assert repo_relative(tmp_path / "result.json") == "result.json"
    assert repo_relative(ROOT / "experiments" / "bench" / "machine.py") == "experiments/bench/machine.py"
