"""Progress reporting for optimisation iterations.

On a terminal a :mod:`tqdm` bar shows the latest metrics as its postfix; on
anything else (a log file, CI, a pipe) one plain line per reported iteration
is printed and flushed, so logs stay readable and nothing is lost on a crash.
"""

from __future__ import annotations

import math
import sys
import time
from collections.abc import Callable
from types import TracebackType
from typing import IO, Any

from fem.errors import FemError

__all__ = ["METRIC_ORDER", "Progress"]

#: Metrics shown first, in this order; any others follow in the order given.
METRIC_ORDER: tuple[str, ...] = ("cost", "SE", "D", "EL", "change")


def _fmt(value: Any) -> str:
    if isinstance(value, bool) or not isinstance(value, int | float):
        try:
            value = float(value)
        except (TypeError, ValueError):
            return str(value)
    if isinstance(value, int):
        return str(value)
    return f"{value:.4g}" if math.isfinite(value) else str(value)


def _is_tty(stream: IO[str]) -> bool:
    try:
        return bool(stream.isatty())
    except (AttributeError, ValueError):
        return False


class Progress:
    """Report optimisation progress: a tqdm bar on a TTY, plain lines elsewhere.

    Parameters
    ----------
    total : int or None
        Expected number of iterations (the iteration limit); None if unknown.
    enabled : bool, optional
        False silences everything (``update`` and ``close`` do nothing).
    stream : text stream, optional
        Where to write; ``sys.stderr`` by default (resolved when the reporter
        is made). A stream whose ``isatty()`` is true gets a tqdm bar.
    every : int, optional
        In plain mode, print every ``every``-th update (the first is always
        printed). The bar is updated every time.
    clock : callable, optional
        Seconds counter used for the time per iteration; ``time.perf_counter``.

    Notes
    -----
    Each :meth:`update` counts one finished iteration. The time per iteration
    ``s/it`` is the time since the previous update (since construction for
    the first). Plain lines look like::

        iter 3/100 cost=0.1234 SE=12.5 D=0.01 EL=0.3 change=0.05 s/it=0.512

    Use as a context manager, or call :meth:`close` at the end.
    """

    def __init__(
        self,
        total: int | None,
        enabled: bool = True,
        stream: IO[str] | None = None,
        *,
        every: int = 1,
        clock: Callable[[], float] = time.perf_counter,
    ) -> None:
        if total is not None and (int(total) != total or total < 0):
            raise FemError(f"progress total must be a non-negative integer or None, got {total!r}")
        if int(every) != every or every < 1:
            raise FemError(f"progress 'every' must be a positive integer, got {every!r}")
        self.total = None if total is None else int(total)
        self.enabled = bool(enabled)
        self.stream = sys.stderr if stream is None else stream
        self.every = int(every)
        self.clock = clock
        self.count = 0
        self.last_metrics: dict[str, Any] = {}
        self._start = self._last = clock()
        self._closed = False
        self._bar: Any = None
        self.tty = self.enabled and _is_tty(self.stream)
        if self.tty:
            from tqdm import tqdm

            self._bar = tqdm(total=self.total, file=self.stream, unit="it", dynamic_ncols=True, leave=True)

    # --- reporting -------------------------------------------------------------
    def _fields(self, iteration: int, metrics: dict[str, Any], seconds: float) -> dict[str, str]:
        ordered = [k for k in METRIC_ORDER if k in metrics] + [k for k in metrics if k not in METRIC_ORDER]
        out = {"iter": str(iteration)}
        out.update({k: _fmt(metrics[k]) for k in ordered})
        out["s/it"] = f"{seconds:.3g}"
        return out

    def update(self, iteration: int, **metrics: Any) -> None:
        """Report a finished iteration and its metrics (cost, SE, D, EL, change, ...)."""
        if not self.enabled or self._closed:
            return
        now = self.clock()
        seconds, self._last = now - self._last, now
        self.count += 1
        self.last_metrics = dict(metrics)
        fields = self._fields(iteration, metrics, seconds)
        if self._bar is not None:
            self._bar.set_postfix(fields, refresh=False)
            self._bar.update(1)
            return
        if (self.count - 1) % self.every == 0:
            head = f"iter {iteration}" + (f"/{self.total}" if self.total is not None else "")
            rest = " ".join(f"{k}={v}" for k, v in fields.items() if k != "iter")
            self._print(f"{head} {rest}")

    def final(self, iterations: int, **metrics: Any) -> None:
        """Report the design the iterations ended with (the last :meth:`update` shows the one its step began from).

        Prints ``final after N iterations cost=... SE=...`` with the formatting of the iteration
        lines, so that the last cost printed is the final summary's.
        """
        if not self.enabled or self._closed:
            return
        fields = {k: _fmt(v) for k, v in metrics.items()}
        self.write(f"final after {iterations} iterations " + " ".join(f"{k}={v}" for k, v in fields.items()))

    def write(self, message: str) -> None:
        """Print a message without breaking the bar."""
        if not self.enabled:
            return
        if self._bar is not None:
            self._bar.write(message, file=self.stream)
        else:
            self._print(message)

    def _print(self, line: str) -> None:
        self.stream.write(line + "\n")
        self.stream.flush()

    def close(self) -> None:
        """Finish the bar, or print a summary line in plain mode. Safe to call twice."""
        if not self.enabled or self._closed:
            return
        self._closed = True
        if self._bar is not None:
            self._bar.close()
            return
        elapsed = self.clock() - self._start
        per = elapsed / self.count if self.count else float("nan")
        self._print(f"done {self.count} iterations in {elapsed:.3g} s ({per:.3g} s/it)")

    def __enter__(self) -> Progress:
        return self

    def __exit__(
        self,
        exc_type: type[BaseException] | None,
        exc: BaseException | None,
        tb: TracebackType | None,
    ) -> None:
        self.close()
