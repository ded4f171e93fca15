"""Map a function over many items in worker processes while the caller goes on.

Reading a thousand run folders (and computing their contact features) is
independent per design and CPU-bound in small numpy calls, so threads do not
help; forked workers do. :func:`background_map` starts the work and hands back
a function that waits for the results, so that the caller can do something
else meanwhile (the prediction command loads the model, and imports torch,
while the workers read). The workers are forked (they inherit the caller's
modules and need nothing pickled but the items and results); where fork is
not available, or the work is small, everything runs in the caller, in order.
"""

from __future__ import annotations

import contextlib
import multiprocessing
import os
from collections.abc import Callable, Iterator, Sequence
from typing import Any

__all__ = ["MIN_ITEMS_PER_WORKER", "available_workers", "background_map"]

#: Fewer items than this per worker run in the caller (a worker's start costs more than it saves).
MIN_ITEMS_PER_WORKER = 32


def available_workers() -> int:
    """The CPUs this process may run on."""
    try:
        return max(1, len(os.sched_getaffinity(0)))
    except AttributeError:  # pragma: no cover - not Linux
        return max(1, os.cpu_count() or 1)


@contextlib.contextmanager
def background_map(func: Callable[[Any], Any], items: Sequence[Any], workers: int | None = None
                   ) -> Iterator[Callable[[], list]]:
    """Start ``func`` on every item; yield a function that returns the results, in the order of ``items``.

    Parameters
    ----------
    func : callable
        A module-level function (or a :func:`functools.partial` of one) of one item.
    items : sequence
        Its arguments.
    workers : int, optional
        Worker processes; default :func:`available_workers`. With 1, with fewer than
        :data:`MIN_ITEMS_PER_WORKER` items per worker, or where processes cannot be forked, ``func``
        runs in the caller when the results are asked for.

    An exception raised by ``func`` is raised again by the results function (the first, in item order).
    Leaving the block stops the workers.
    """
    workers = available_workers() if workers is None else int(workers)
    workers = min(workers, len(items) // MIN_ITEMS_PER_WORKER)
    if workers <= 1 or "fork" not in multiprocessing.get_all_start_methods():
        yield lambda: [func(item) for item in items]
        return
    pool = multiprocessing.get_context("fork").Pool(workers)
    try:
        # a few chunks per worker: even load, little traffic
        pending = pool.map_async(func, items, chunksize=max(1, len(items) // (4 * workers)))
        yield pending.get
    finally:
        pool.terminate()
        pool.join()
