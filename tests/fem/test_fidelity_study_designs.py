"""``--designs`` of experiments/fidelity/study.py: which starts one process of a shared study runs."""

from __future__ import annotations

import importlib.util
import sys
from pathlib import Path

import pytest

SCRIPT = Path(__file__).resolve().parents[2] / "experiments" / "fidelity" / "study.py"


def _study():
    sys.path.insert(0, str(SCRIPT.parent))  # the script imports its sibling modules
    try:
        spec = importlib.util.spec_from_file_location("fidelity_study", SCRIPT)
        module = importlib.util.module_from_spec(spec)
        spec.loader.exec_module(module)
    finally:
        sys.path.remove(str(SCRIPT.parent))
    return module


def test_designs_are_indices_and_ranges_sorted_without_repeats():
    subset = _study().design_subset
    assert subset(None, 4) == [0, 1, 2, 3]
    assert subset("7-9, 3,5-6,3", 10) == [3, 5, 6, 7, 8, 9]
    assert subset("0-4", 10) + subset("5-9", 10) == list(range(10))


@pytest.mark.parametrize(("spec", "message"), [("8-12", "outside the 10 starts 0-9"), ("6-4", "outside"),
                                               ("x", "not an index or a range"), ("2-", "not an index")])
def test_a_bad_design_list_names_the_option_and_the_fix(spec: str, message: str):
    with pytest.raises(SystemExit, match=message) as err:
        _study().design_subset(spec, 10)
    assert "--designs" in str(err.value)
