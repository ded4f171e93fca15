"""What a benchmark records about the machine it ran on, and how it hands its result over."""

from __future__ import annotations

import json
import os
import platform
from pathlib import Path


def cpu_model() -> str:
    """The CPU's model name (``/proc/cpuinfo``), or the platform's processor string."""
    info = Path("/proc/cpuinfo")
    if info.is_file():
        for line in info.read_text().splitlines():
            if line.startswith("model name"):
                return line.split(":", 1)[1].strip()
    return platform.processor() or "unknown CPU"


def machine() -> dict:
    """CPU model and the cores this process may use."""
    try:
        cores = len(os.sched_getaffinity(0))
    except AttributeError:  # pragma: no cover - not Linux
        cores = os.cpu_count() or 1
    return {"cpu": cpu_model(), "cores": cores}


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
    root = Path(__file__).resolve().parents[2]
    p = Path(path).resolve()
    return str(p.relative_to(root)) if p.is_relative_to(root) else p.name
