"""The output of the surrogate benchmarks (``bench_train.py``, ``bench_response.py``).

Each prints one JSON object of its timings and writes it to ``--out``, with
the machine it ran on after its own entries: the CPU, the core count, the
1-minute load average (the timings are only as good as the machine was
quiet) and :func:`surrogate.registry.code_version`.
"""

from __future__ import annotations

import json
import os
import platform
from pathlib import Path
from typing import Any

from surrogate.registry import code_version


def machine() -> dict[str, Any]:
    """``cpu``, ``cpu_count``, ``load_average_1min`` and ``code_version`` of this run."""
    return {"cpu": platform.processor() or platform.machine(), "cpu_count": os.cpu_count(),
            "load_average_1min": os.getloadavg()[0], "code_version": code_version()}


def report(result: dict[str, Any], out: str | os.PathLike[str]) -> None:
    """Write ``result`` followed by :func:`machine` to ``out`` as indented JSON, and print it."""
    text = json.dumps({**result, **machine()}, indent=2)
    Path(out).write_text(text + "\n")
    print(text)
