"""The output of the surrogate benchmarks (``bench_train.py``, ``bench_response.py``).

Each prints one JSON object of its timings and writes it to ``--out``, with
the machine it ran on after its own entries: the CPU model, the core count, the
1-minute load average (the timings are only as good as the machine was
quiet), Python, the commit and :func:`surrogate.registry.code_version`.
"""

from __future__ import annotations

import json
import os
import sys
from pathlib import Path
from typing import Any

from surrogate.registry import code_version

sys.path.insert(0, str(Path(__file__).resolve().parents[2]))
from experiments.bench.machine import machine as bench_machine  # noqa: E402


def machine() -> dict[str, Any]:
    """The machine of :func:`experiments.bench.machine.machine` (CPU model, cores, load, Python, commit) and
    :func:`surrogate.registry.code_version`."""
    return {**bench_machine(), "code_version": code_version()}


def report(result: dict[str, Any], out: str | os.PathLike[str]) -> None:
    """Write ``result`` followed by :func:`machine` to ``out`` as indented JSON, and print it."""
    text = json.dumps({**result, **machine()}, indent=2)
    Path(out).write_text(text + "\n")
    print(text)
