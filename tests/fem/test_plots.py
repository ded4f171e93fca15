"""Convergence and design-slice plots (fem.output.plots)."""

from __future__ import annotations

import sys
from pathlib import Path

import numpy as np
import pytest
from matplotlib.image import imread

from fem.errors import FemError
from fem.output.io import append_csv_row, read_csv_rows
from fem.output.plots import material_map, plot_convergence, plot_design_slices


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


def _png(path: Path) -> np.ndarray:
    assert path.is_file() and path.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    assert path.stat().st_size > 5_000
    img = imread(path)
    assert img.std() > 0.05  # not a blank canvas
    return img


def test_convergence_from_columns(tmp_path: Path) -> None:
    path = plot_convergence(_history(), tmp_path / "convergence.png", dpi=80)
    img = _png(path)
    # 7 in wide; five panels of 1.6 in plus 0.8 in
    assert img.shape[:2] == (round(80 * (1.6 * 5 + 0.8)), 80 * 7)
    assert not list(tmp_path.glob("*.tmp"))


def test_convergence_from_csv_rows_with_gaps_and_fewer_metrics(tmp_path: Path) -> None:
    csv = tmp_path / "history.csv"
    for i in range(1, 11):
        append_csv_row(csv, ["iteration", "cost", "change"], [i, 1.0 / i, None if i == 1 else 0.1 / i])
    rows = read_csv_rows(csv)
    img = _png(plot_convergence(rows, tmp_path / "c.png", dpi=50))
    assert img.shape[:2] == (round(50 * (1.6 * 2 + 0.8)), 50 * 7)


def test_convergence_case_insensitive_keys(tmp_path: Path) -> None:
    hist = {"Cost": [3.0, 2.0, 1.0], "se": [1.0, 2.0, 3.0]}
    img = _png(plot_convergence(hist, tmp_path / "c.png", dpi=60))
    assert img.shape[0] == round(60 * (1.6 * 2 + 0.8))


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


def test_material_map_follows_the_cascade() -> None:
    r1 = np.array([[0.9, 0.9], [0.2, 0.9]])  # topology: solid, solid / void, solid
    r2 = np.array([[0.1, 0.8], [0.9, 0.7]])  # switches solid elements to material 2
    np.testing.assert_array_equal(material_map([r1, r2]), [[1, 2], [0, 2]])


def _yellow(panel: np.ndarray) -> np.ndarray:
    """Pixels of viridis at 1.0."""
    return (panel[..., 0] > 0.8) & (panel[..., 1] > 0.8) & (panel[..., 2] < 0.3)


def _purple(panel: np.ndarray) -> np.ndarray:
    """Pixels of viridis at 0.0."""
    return (panel[..., 0] > 0.2) & (panel[..., 0] < 0.4) & (panel[..., 2] > 0.3) & (panel[..., 1] < 0.1)


def _near(panel: np.ndarray, rgb: tuple[float, float, float]) -> np.ndarray:
    return np.all(np.abs(panel - np.array(rgb)) < 0.03, axis=-1)


def test_design_slices_3d_shows_mid_y_slice_with_z_up(tmp_path: Path) -> None:
    nx, ny, nz = 20, 5, 20
    soft = np.zeros((nx, ny, nz))
    stiff = np.zeros((nx, ny, nz))
    soft[:, ny // 2, nz // 2 :] = 1.0  # top half of the mid slice only
    stiff[:, 0, :] = 1.0  # off the mid slice: must not show
    path = plot_design_slices({"soft": soft, "stiff": stiff}, tmp_path / "design.png", dpi=60)
    img = _png(path)[..., :3]
    w = img.shape[1]
    assert w == round(60 * 3.2 * 3)
    soft_panel, stiff_panel, map_panel = img[:, : w // 3], img[:, w // 3 : 2 * w // 3], img[:, 2 * w // 3 :]
    rows_y = np.flatnonzero(_yellow(soft_panel).sum(axis=1) > 10)
    rows_p = np.flatnonzero(_purple(soft_panel).sum(axis=1) > 10)
    assert rows_y.size and rows_p.size and rows_y.mean() < rows_p.mean()  # z up
    assert _yellow(stiff_panel).sum() < 200  # only the colour bar's tip, not the off-slice layer
    assert _purple(stiff_panel).sum() > 5000
    c0, c1 = (0x1F / 255, 0x77 / 255, 0xB4 / 255), (0xFF / 255, 0x7F / 255, 0x0E / 255)
    map_no_bar = map_panel[:, : map_panel.shape[1] * 2 // 3]
    assert _near(map_no_bar, c0).sum() > 2000  # soft in the map
    assert _near(map_no_bar, c1).sum() == 0  # stiff absent from the mid slice


def test_design_slices_2d_orientation(tmp_path: Path) -> None:
    """In 2D a field solid in the top half draws dark-over-bright: z up, origin lower."""
    nx, nz = 30, 30
    field = np.zeros((nx, nz))
    field[:, nz // 2 :] = 1.0
    path = plot_design_slices({"rho": field}, tmp_path / "d2.png", dpi=60, title="")
    img = imread(path)
    h, w = img.shape[:2]
    panel = img[:, : w // 2, :3]
    rows_y = np.flatnonzero(_yellow(panel).sum(axis=1) > 10)
    rows_p = np.flatnonzero(_purple(panel).sum(axis=1) > 10)
    assert rows_y.size and rows_p.size
    assert rows_y.mean() < rows_p.mean()  # image rows grow downwards: yellow (z high) is above
    assert abs(rows_y.size - rows_p.size) <= 3  # equal halves


def test_design_slices_2d_in_mm(tmp_path: Path) -> None:
    field = np.random.default_rng(1).random((10, 4))
    img = _png(plot_design_slices({"rho": field}, tmp_path / "d.png", spacing_mm=(1.0, 2.5), dpi=50))
    assert img.shape[1] == round(50 * 3.2 * 2)


def test_design_slices_errors(tmp_path: Path) -> None:
    with pytest.raises(FemError, match="share one shape"):
        plot_design_slices({"a": np.zeros((3, 3)), "b": np.zeros((3, 4))}, tmp_path / "d.png")
    with pytest.raises(FemError, match="not among the fields"):
        plot_design_slices({"a": np.zeros((3, 3))}, tmp_path / "d.png", materials=["b"])
    with pytest.raises(FemError, match="2D"):
        plot_design_slices({"a": np.zeros(3)}, tmp_path / "d.png")
    with pytest.raises(FemError, match="spacing_mm needs 3"):
        plot_design_slices({"a": np.zeros((3, 3, 3))}, tmp_path / "d.png", spacing_mm=(1.0, 1.0))


def test_no_pyplot_state_left() -> None:
    assert "matplotlib.pyplot" not in sys.modules or not __import__("matplotlib.pyplot").pyplot.get_fignums()
