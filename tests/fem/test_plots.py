"""Convergence and design-slice plots (fem.output.plots): what the figures hold, and one check of the PNG."""

from __future__ import annotations

import sys
from pathlib import Path

import numpy as np
import pytest
from matplotlib.image import imread

from fem.errors import FemError
from fem.output.io import append_csv_row, read_csv_rows
from fem.output.plots import (
    CONVERGENCE_METRICS,
    convergence_figure,
    design_slices_figure,
    material_map,
    plot_convergence,
    plot_design_slices,
)


def _history(n: int = 30) -> dict[str, list[float]]:
    it = np.arange(1, n + 1)
    return {
        "iteration": it.tolist(),
        "cost": (1.0 / it).tolist(),
        "SE": (5.0 + np.sin(it)).tolist(),
        "D": (0.1 * it).tolist(),
        "EL": (np.cos(it) ** 2).tolist(),
        "change": (0.5 * 0.8**it).tolist(),
    }


def _line(ax) -> tuple[np.ndarray, np.ndarray]:
    """The (x, y) data of the one line an axes holds."""
    (line,) = ax.lines
    return np.asarray(line.get_xdata(), dtype=float), np.asarray(line.get_ydata(), dtype=float)


def _panels(fig) -> list:
    """The image axes of a design figure (the colour bars' axes hold no image)."""
    return [ax for ax in fig.axes if ax.images]


# --- convergence ---------------------------------------------------------------------------------------------------
def test_convergence_draws_each_metric_against_iteration_with_its_label_and_unit() -> None:
    hist = _history()
    fig = convergence_figure(hist, title="run 7")
    assert len(fig.axes) == 5 and fig.get_suptitle() == "run 7"
    assert [ax.get_ylabel() for ax in fig.axes] == [label for _, label in CONVERGENCE_METRICS]
    assert [ax.get_ylabel() for ax in fig.axes][1:3] == ["SE (mJ)", "D (mm)"]
    for ax, (key, _) in zip(fig.axes, CONVERGENCE_METRICS, strict=True):
        x, y = _line(ax)
        np.testing.assert_array_equal(x, hist["iteration"])
        np.testing.assert_allclose(y, hist[key], rtol=0, atol=0)
        assert ax.get_title(loc="right") == f"{key}: last {hist[key][-1]:.4g}"
    assert [ax.get_xlabel() for ax in fig.axes] == ["", "", "", "", "iteration"]
    top = fig.axes[0]
    assert all(top.get_shared_x_axes().joined(top, ax) for ax in fig.axes[1:])
    # over two decades, all positive: EL (cos^2 reaches 2e-5 at iteration 11) and change (0.4 .. 6e-4) are log;
    # cost (1 .. 1/30), SE and D are linear
    assert [ax.get_yscale() for ax in fig.axes] == ["linear", "linear", "linear", "log", "log"]


def test_convergence_from_csv_rows_keeps_gaps_and_draws_only_the_metrics_present(tmp_path: Path) -> None:
    csv = tmp_path / "history.csv"
    for i in range(1, 11):
        append_csv_row(csv, ["iteration", "cost", "change"], [2 * i, 1.0 / i, None if i == 1 else 0.1 / i])
    fig = convergence_figure(read_csv_rows(csv))
    assert [ax.get_ylabel() for ax in fig.axes] == ["cost", "max change"] and fig.get_suptitle() == ""
    x, cost = _line(fig.axes[0])
    np.testing.assert_array_equal(x, 2.0 * np.arange(1, 11))  # the iteration column, not 1, 2, ...
    np.testing.assert_allclose(cost, 1.0 / np.arange(1, 11), rtol=1e-12)
    _, change = _line(fig.axes[1])
    assert np.isnan(change[0])  # the empty cell is a gap
    np.testing.assert_allclose(change[1:], 0.1 / np.arange(2, 11), rtol=1e-12)
    assert fig.axes[1].get_title(loc="right") == "change: last 0.01"


def test_convergence_matches_keys_case_insensitively_and_counts_iterations_without_a_column() -> None:
    fig = convergence_figure({"se": [1.0, 2.0, 4.0], "Cost": [3.0, 2.0, 1.0]})
    assert [ax.get_ylabel() for ax in fig.axes] == ["cost", "SE (mJ)"]  # the order of the metrics
    x, cost = _line(fig.axes[0])
    np.testing.assert_array_equal(x, [1.0, 2.0, 3.0])
    np.testing.assert_array_equal(cost, [3.0, 2.0, 1.0])
    np.testing.assert_array_equal(_line(fig.axes[1])[1], [1.0, 2.0, 4.0])


def test_convergence_errors(tmp_path: Path) -> None:
    with pytest.raises(FemError, match="none of"):
        plot_convergence({"volume": [1.0, 2.0]}, tmp_path / "c.png")
    with pytest.raises(FemError, match="empty"):
        plot_convergence([], tmp_path / "c.png")
    with pytest.raises(FemError, match="differ in length"):
        plot_convergence({"cost": [1.0], "SE": [1.0, 2.0]}, tmp_path / "c.png")
    with pytest.raises(FemError, match="'cost' entry 1 is 'x'"):
        plot_convergence({"cost": [1.0, "x"]}, tmp_path / "c.png")
    assert not (tmp_path / "c.png").exists()


# --- design slices -------------------------------------------------------------------------------------------------
def test_material_map_follows_the_cascade() -> None:
    r1 = np.array([[0.9, 0.9], [0.2, 0.9]])  # topology: solid, solid / void, solid
    r2 = np.array([[0.1, 0.8], [0.9, 0.7]])  # switches solid elements to material 2
    np.testing.assert_array_equal(material_map([r1, r2]), [[1, 2], [0, 2]])


def test_design_slices_3d_show_the_mid_y_slice_with_z_up_and_its_material_map() -> None:
    nx, ny, nz = 6, 5, 4
    rng = np.random.default_rng(3)
    soft = rng.random((nx, ny, nz))
    stiff = rng.random((nx, ny, nz))
    stiff[:, 0, :] = 1.0  # off the mid slice (j = 2): must not show
    fig = design_slices_figure({"soft": soft, "stiff": stiff})
    panels = _panels(fig)
    assert [ax.get_title() for ax in panels] == ["soft", "stiff", "material map (> 0.5)"]
    assert fig.get_suptitle() == "mid-y slice j = 2 of 5"
    for ax, field in zip(panels, (soft, stiff), strict=False):
        (im,) = ax.images
        np.testing.assert_array_equal(im.get_array(), field[:, 2, :].T)  # rows are z
        assert im.origin == "lower" and im.get_extent() == [0.0, nx, 0.0, nz]
        assert im.get_clim() == (0.0, 1.0) and im.colorbar is not None
    (im,) = panels[2].images
    expected = material_map([soft[:, 2, :], stiff[:, 2, :]])
    assert {0, 1, 2} <= set(np.unique(expected))  # the data exercise void and both materials
    np.testing.assert_array_equal(im.get_array(), expected.T)
    assert [t.get_text() for t in im.colorbar.ax.get_yticklabels()] == ["void", "soft", "stiff"]
    for ax in panels:
        assert (ax.get_xlabel(), ax.get_ylabel()) == ("x (element)", "z (element)")


def test_design_slices_2d_draw_the_field_itself_with_z_up_in_mm() -> None:
    nx, nz = 10, 4
    field = np.zeros((nx, nz))
    field[:, nz // 2:] = 1.0  # solid in the top half
    field[0, 0] = 0.25  # one marked corner: x = 0, z = 0
    fig = design_slices_figure({"rho": field}, spacing_mm=(1.0, 2.5), materials=["rho"], threshold=0.2)
    rho, mats = _panels(fig)
    (im,) = rho.images
    np.testing.assert_array_equal(im.get_array(), field.T)
    assert im.get_array()[0, 0] == 0.25 and im.origin == "lower"  # row 0 (z = 0) at the bottom
    assert im.get_extent() == [0.0, 10.0, 0.0, 10.0] and rho.get_aspect() == 1.0
    assert (rho.get_xlabel(), rho.get_ylabel()) == ("x (mm)", "z (mm)")
    np.testing.assert_array_equal(mats.images[0].get_array(), (field > 0.2).astype(int).T)
    assert mats.get_title() == "material map (> 0.2)" and fig.get_suptitle() == "2D design"


def test_design_slices_colour_limits_follow_a_field_outside_zero_to_one() -> None:
    wide = np.linspace(-2.0, 3.0, 12).reshape(3, 4)
    flat = np.full((3, 4), 5.0)
    fig = design_slices_figure({"wide": wide, "flat": flat, "unit": np.full((3, 4), 0.5)}, materials=["unit"],
                               title="limits")
    clims = [ax.images[0].get_clim() for ax in _panels(fig)[:3]]
    assert clims == [(-2.0, 3.0), (5.0, 6.0), (0.0, 1.0)] and fig.get_suptitle() == "limits"


def test_design_slices_errors(tmp_path: Path) -> None:
    with pytest.raises(FemError, match="at least one field"):
        plot_design_slices({}, tmp_path / "d.png")
    with pytest.raises(FemError, match="share one shape"):
        plot_design_slices({"a": np.zeros((3, 3)), "b": np.zeros((3, 4))}, tmp_path / "d.png")
    with pytest.raises(FemError, match="not among the fields"):
        plot_design_slices({"a": np.zeros((3, 3))}, tmp_path / "d.png", materials=["b"])
    with pytest.raises(FemError, match="2D"):
        plot_design_slices({"a": np.zeros(3)}, tmp_path / "d.png")
    with pytest.raises(FemError, match="spacing_mm needs 3"):
        plot_design_slices({"a": np.zeros((3, 3, 3))}, tmp_path / "d.png", spacing_mm=(1.0, 1.0))
    with pytest.raises(FemError, match="must be positive"):
        plot_design_slices({"a": np.zeros((3, 3))}, tmp_path / "d.png", spacing_mm=(1.0, 0.0))
    assert not (tmp_path / "d.png").exists()


# --- the files -----------------------------------------------------------------------------------------------------
def test_the_writers_leave_a_png_of_the_figure_size_and_no_temporary_file(tmp_path: Path) -> None:
    conv = plot_convergence(_history(), tmp_path / "convergence.png", dpi=40)
    design = plot_design_slices({"rho": np.eye(8)}, tmp_path / "design.png", dpi=40)
    sizes = {conv: (round(40 * (1.6 * 5 + 0.8)), 40 * 7),  # 7 in wide; five panels of 1.6 in plus 0.8 in
             design: (round(40 * (3.2 + 1.2)), round(40 * 3.2 * 2))}  # two panels 3.2 in wide, square grid
    for path, size in sizes.items():
        assert path.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
        img = imread(path)
        assert img.shape[:2] == size and img.std() > 0  # drawn, not a blank canvas
    assert sorted(p.name for p in tmp_path.iterdir()) == ["convergence.png", "design.png"]


def test_no_pyplot_state_left() -> None:
    assert "matplotlib.pyplot" not in sys.modules or not __import__("matplotlib.pyplot").pyplot.get_fignums()
