"""The comparison with the paper (experiments/paper/compare.py): its summaries and tables, on rows made by hand."""

from __future__ import annotations

import pytest

from experiments.paper.compare import PAPER_TABLE_1, markdown, paper_rows, summarise


def _row(design: int, status: str = "max_iter", returned: bool = False, first: int | None = None) -> dict:
    return {"design": design, "status": status, "returned_initial": returned, "paper_cost": -100.0 - design,
            "SE_struct_mJ": 0.01 * (design + 1), "D_mm": -0.5 * (design + 1), "EL_W": 10.0, "sealed": True,
            "D_over_SE": 50.0, "source": "re-analysed design.npz", "first_paper_iteration": first,
            "first_paper_SE_mJ": None if first is None else 0.07, "first_paper_D_mm": None if first is None else -0.9}


def test_the_paper_reference_is_table_1_with_its_failures() -> None:
    rows = paper_rows()
    assert len(rows) == len(PAPER_TABLE_1) == 14
    s = summarise(rows)
    assert s["found_a_design"] == 14 and s["airtight"] == 14
    assert s["paper_cost_range"] == [-106.45, -52.96]
    assert s["D_over_SE_range"] == [pytest.approx(2.03 / 0.168), pytest.approx(2.05 / 0.087)]  # designs 19 and 5


def test_a_summary_counts_what_the_paper_counts() -> None:
    rows = [_row(0, first=11), _row(1, first=15), _row(2, returned=True), _row(3, status="failed")]
    s = summarise(rows)
    assert (s["designs"], s["found_a_design"], s["returned_initial"], s["returned_initial_known"]) == (4, 2, 1, 4)
    assert s["passed_paper_range"] == 2 and s["first_paper_iteration_median"] == 13
    assert s["D_mm_range"] == [-1.0, -0.5]  # over the two designs found only


def test_the_markdown_has_a_row_per_set_and_the_regime_table_when_recorded() -> None:
    entry = {"reading": "paper reading", "about": {"level": "2mm", "set": "lin"}, "rows": [_row(0, first=11)],
             "summary": summarise([_row(0, first=11)])}
    paper = {"reading": "paper", "about": {"level": "2mm (printed)", "set": "lin"}, "rows": [{"source": "Table 1"}],
             "summary": summarise(paper_rows())}
    text = markdown({"command": "python experiments/paper/compare.py", "sets": [paper, entry]})
    assert "| paper reading | 2mm | lin | 1 | 0 of 1 | 1 | 1 |" in text
    assert "| paper reading | 2mm | lin | 1 of 1 | 11 | 0.07 | -0.9 | 0.01 | -0.5 |" in text
