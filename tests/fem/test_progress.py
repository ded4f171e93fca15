"""Iteration progress reporting (fem.output.progress)."""

from __future__ import annotations

import io
import re

import pytest

from fem.errors import FemError
from fem.output.progress import Progress


class FakeClock:
    """Returns 0, then advances by ``step`` seconds per call."""

    def __init__(self, step: float) -> None:
        self.t = -step
        self.step = step

    def __call__(self) -> float:
        self.t += self.step
        return self.t


class TtyStream(io.StringIO):
    def isatty(self) -> bool:
        return True


METRICS = {"change": 0.05, "EL": 0.3, "D": 0.01, "SE": 12.5, "cost": 0.123456, "volume": 0.4}


def test_plain_mode_prints_one_flushed_line_per_iteration() -> None:
    stream = io.StringIO()
    with Progress(100, stream=stream, clock=FakeClock(0.5)) as progress:
        assert not progress.tty
        for it in (1, 2, 3):
            progress.update(it, **METRICS)
            assert stream.getvalue().count("\n") == it  # written at once
    lines = stream.getvalue().splitlines()
    assert len(lines) == 4
    assert lines[0] == "iter 1/100 cost=0.1235 SE=12.5 D=0.01 EL=0.3 change=0.05 volume=0.4 s/it=0.5"
    assert lines[2].startswith("iter 3/100 cost=")
    assert re.fullmatch(r"done 3 iterations in [\d.]+ s \(0\.\d+ s/it\)", lines[3])
    assert "\r" not in stream.getvalue()


def test_plain_mode_every_n_and_unknown_total() -> None:
    stream = io.StringIO()
    progress = Progress(None, stream=stream, every=3, clock=FakeClock(1.0))
    for it in range(7):
        progress.update(it, cost=float(it))
    progress.close()
    progress.close()  # second close is a no-op
    lines = stream.getvalue().splitlines()
    assert [ln.split()[1] for ln in lines[:-1]] == ["0", "3", "6"]
    assert lines[0] == "iter 0 cost=0 s/it=1"
    assert lines[-1].startswith("done 7 iterations")
    assert len(lines) == 4


def test_nan_and_non_numeric_metrics_are_shown() -> None:
    stream = io.StringIO()
    Progress(2, stream=stream, clock=FakeClock(0.25)).update(1, cost=float("nan"), status="ok")
    assert stream.getvalue() == "iter 1/2 cost=nan status=ok s/it=0.25\n"


def test_disabled_writes_nothing() -> None:
    stream = TtyStream()
    progress = Progress(10, enabled=False, stream=stream)
    progress.update(1, cost=1.0)
    progress.write("hello")
    progress.close()
    assert stream.getvalue() == ""


def test_tty_mode_uses_tqdm_with_postfix() -> None:
    stream = TtyStream()
    with Progress(4, stream=stream, clock=FakeClock(0.5)) as progress:
        assert progress.tty
        progress.update(1, cost=0.5, SE=2.0, D=0.1, EL=0.2, change=0.3)
        progress.update(2, cost=0.25, SE=1.5, D=0.1, EL=0.2, change=0.125)
        progress.write("a note")
    out = stream.getvalue()
    assert "\r" in out  # a redrawn bar, not lines
    assert "2/4" in out
    last = out.split("\r")[-1]
    assert "iter=2" in last and "cost=0.25" in last and "change=0.125" in last and "s/it=0.5" in last
    assert last.index("cost=") < last.index("SE=") < last.index("D=") < last.index("EL=") < last.index("change=")
    assert "a note\n" in out
    assert "done" not in out  # the bar itself is the summary


def test_bad_arguments_refused() -> None:
    with pytest.raises(FemError, match="total"):
        Progress(-1, stream=io.StringIO())
    with pytest.raises(FemError, match="every"):
        Progress(5, stream=io.StringIO(), every=0)
