"""What a benchmark records about the machine it ran on, and how it hands its result over."""

from __future__ import annotations

import json
import os
import platform
import subprocess
from pathlib import Path

ROOT = Path(__file__).resolve().parents[2]


def cpu_model() -> str:
    """The CPU's model name (``/proc/cpuinfo``), or the platform's processor string."""
    info = Path("/proc/cpuinfo")
    if info.is_file():
        for line in info.read_text().splitlines():
            if line.startswith("model name"):
                return line.split(":", 1)[1].strip()
    return platform.processor() or "unknown CPU"


def git_commit() -> str:
    """The repository's commit (short hash, ``-dirty`` when tracked files differ from it), or ``"unknown"``
    outside a git checkout: a committed result names the code that produced it."""
    try:
        head = subprocess.run(["git", "rev-parse", "--short", "HEAD"], cwd=ROOT, capture_output=True, text=True,
                              timeout=30, check=True).stdout.strip()
        dirty = subprocess.run(["git", "status", "--porcelain", "--untracked-files=no"], cwd=ROOT,
                               capture_output=True, text=True, timeout=30, check=True).stdout.strip()
    except (OSError, subprocess.SubprocessError):
        return "unknown"
    return f"{head}-dirty" if dirty else head


def machine() -> dict:
    """What a timing depends on: the CPU model, the cores this process may use, the 1-minute load average when
    it was recorded (a timing is only as good as the machine was quiet), Python, and the code's commit."""
    try:
        cores = len(os.sched_getaffinity(0))
    except AttributeError:  # pragma: no cover - not Linux
        cores = os.cpu_count() or 1
    return {"cpu": cpu_model(), "cores": cores, "load_average_1min": round(os.getloadavg()[0], 2),
            "python": platform.python_version(), "commit": git_commit()}


def emit(result: dict, path: str | None) -> None:
    """Print ``result`` as JSON, and write it to ``path`` (atomically) when one is given."""
    text = json.dumps(result, indent=2)
    print(text)
    if path:
        from fem.output.io import atomic_write_text

        atomic_write_text(Path(path), text + "\n")


def repo_relative(path: str | Path) -> str:
    """``path`` relative to the repository when inside it, else its name (committed results name no machine's
    paths)."""
    p = Path(path).resolve()
    return str(p.relative_to(ROOT)) if p.is_relative_to(ROOT) else p.name
