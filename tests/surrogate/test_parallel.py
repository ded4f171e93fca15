"""Worker processes: the same results, in the same order, as the caller would get; errors come back."""

from __future__ import annotations

import os

import pytest

import surrogate.parallel as parallel
from surrogate.errors import SurrogateError
from surrogate.parallel import background_map


def _square_and_pid(k: int) -> tuple[int, int]:
    return k * k, os.getpid()


def _fail_on_seven(k: int) -> int:
    if k == 7:
        raise SurrogateError("design 7: no such run folder")
    return k


@pytest.mark.skipif("fork" not in __import__("multiprocessing").get_all_start_methods(), reason="needs fork")
def test_workers_return_the_callers_results_in_order(monkeypatch):
    monkeypatch.setattr(parallel, "MIN_ITEMS_PER_WORKER", 4)
    items = list(range(40))
    with background_map(_square_and_pid, items, workers=2) as results:
        got = results()
    assert [v for v, _ in got] == [k * k for k in items]
    assert os.getpid() not in {pid for _, pid in got}  # computed by the workers


def test_one_worker_or_little_work_runs_in_the_caller():
    for workers, n in ((1, 200), (2, 2 * parallel.MIN_ITEMS_PER_WORKER - 1)):
        with background_map(_square_and_pid, list(range(n)), workers=workers) as results:
            got = results()
        assert [v for v, _ in got] == [k * k for k in range(n)] and {pid for _, pid in got} == {os.getpid()}


@pytest.mark.parametrize("workers", [1, 2])
def test_an_error_in_a_worker_reaches_the_caller(monkeypatch, workers):
    monkeypatch.setattr(parallel, "MIN_ITEMS_PER_WORKER", 4)
    with pytest.raises(SurrogateError, match="design 7: no such run folder"):
        with background_map(_fail_on_seven, list(range(20)), workers=workers) as results:
            results()
