"""Small scenes for tests, written as the dictionaries a TOML file parses to."""

from __future__ import annotations

import copy

_MATERIALS_3 = [
    {"name": "A-30", "limit": 0.3},
    {"name": "A-85", "limit": 0.2},
    {"name": "A-95", "limit": 0.1},
]


DOUBLE = {"precision": "double"}


def small_gripper(dim: int = 3, n_materials: int = 3, shape=None, darcy: bool = True) -> dict:
    """A coarse gripper-like scene: vacuum on top, atmosphere elsewhere, symmetry at x = 0."""
    if shape is None:
        shape = [4, 3, 6] if dim == 3 else [6, 8]
    faces = "xmax | ymin | ymax | zmin" if dim == 3 else "xmax | zmin"
    scene = {
        "name": "small_gripper",
        "dimension": dim,
        "symmetry": ["xmin"],
        "grid": {"shape": list(shape), "element_size_mm": 2.0},
        # exact (double-precision) factors: finite-difference checks need solves far below their step
        "elasticity": {"poisson": 0.45, "penalty": 3.0, "emin_ratio": 1e-4, "solver": ["direct", DOUBLE]},
        "materials": copy.deepcopy(_MATERIALS_3[:n_materials]),
        "filter": {"radius_mm": 3.0},
        "supports": [{"where": "zmax"}],
        "output": {"where": "zmin & xmax", "direction": [1.0] + [0.0] * (dim - 1), "closing_sign": -1.0},
    }
    if dim == 2:
        scene["elasticity"]["formulation"] = "plane_strain"
        scene["elasticity"]["thickness_mm"] = 50.0
    if darcy:
        scene["darcy"] = {"eta": 0.3, "beta": 8.0, "solver": ["direct", DOUBLE]}
        scene["pressure"] = [{"where": faces, "value_MPa": 0.0}, {"where": "zmax", "value_MPa": -1.5e-4}]
    else:
        scene["loads"] = [{"where": "zmin & xmax", "force_N": [-1e-3] + [0.0] * (dim - 1)}]
    return scene
