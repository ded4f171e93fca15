"""Where the commands write when the user names no folder: one root, ``runs/`` under the current folder.

Every command that writes (``optimize``, ``baseline``, ``campaign``, ``lab``,
``surrogate``) puts its output below :data:`RUNS_ROOT` unless an option names
another place, and the read-only commands (``campaign status``/``report``)
look there first, so that what one command wrote the next one finds.
"""

from __future__ import annotations

from pathlib import Path

#: The one default output root, relative to the current folder.
RUNS_ROOT = Path("runs")


def under_runs(*parts: str) -> Path:
    """A default output path below :data:`RUNS_ROOT` (``runs/<parts...>``)."""
    return RUNS_ROOT.joinpath(*parts)
