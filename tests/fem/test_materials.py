"""The material library and the cascading multi-material SIMP law (fem.physics.materials, docs/method.md, section 2)."""

from __future__ import annotations

import itertools

import numpy as np
import pytest

from fem.errors import FemError
from fem.physics.materials import LIBRARY, SimpInterpolation, material

EMIN = 1e-6
THREE = ("A-30", "A-85", "A-95")


def _cascade(r: np.ndarray, moduli: tuple[float, ...], emin: float, p: float) -> np.ndarray:
    """The cascade of docs/method.md, section 2, written out recursively from the outside in."""

    def m(k: int) -> np.ndarray:  # M_k for k = 1..m+1, with M_1 = E(r) and E_0 = emin
        if k == len(moduli) + 1:
            return np.full(r.shape[1], moduli[-1])
        lower = emin if k == 1 else moduli[k - 2]
        return (1 - r[k - 1] ** p) * lower + r[k - 1] ** p * m(k + 1)

    return m(1)


def _interp(names: tuple[str, ...], penalty: float = 3.0) -> SimpInterpolation:
    return SimpInterpolation(tuple(LIBRARY[n].youngs_modulus_MPa for n in names), EMIN, penalty)


def test_library_holds_the_papers_table_2() -> None:
    assert LIBRARY["A-30"].youngs_modulus_MPa == 0.46
    assert LIBRARY["A-85"].youngs_modulus_MPa == 11.51
    assert LIBRARY["A-95"].youngs_modulus_MPa == 39.98
    assert (LIBRARY["A-30"].tensile_strength_MPa, LIBRARY["A-30"].elongation_at_break_percent) == (1.42, 304.0)
    assert (LIBRARY["A-95"].tensile_strength_MPa, LIBRARY["A-95"].elongation_at_break_percent) == (9.76, 86.0)
    moduli = [LIBRARY[n].youngs_modulus_MPa for n in ("A-30", "A-40", "A-50", "A-60", "A-70", "A-85", "A-95")]
    assert moduli == sorted(moduli)  # harder blends are stiffer
    assert material("A-85") is LIBRARY["A-85"]
    with pytest.raises(FemError, match=r"unknown material 'A-99'.*A-30"):
        material("A-99")


def test_cascade_corners_are_void_and_the_three_pure_materials() -> None:
    interp = _interp(THREE)
    e1, e2, e3 = (LIBRARY[n].youngs_modulus_MPa for n in THREE)
    corners = np.array(list(itertools.product((0.0, 1.0), repeat=3))).T  # (3, 8)
    expected = []
    for r1, r2, r3 in corners.T:
        if r1 == 0:
            expected.append(EMIN)  # void, whatever r2 and r3 say
        elif r2 == 0:
            expected.append(e1)  # A-30 alone
        elif r3 == 0:
            expected.append(e2)
        else:
            expected.append(e3)
    np.testing.assert_allclose(interp.modulus(corners), expected, rtol=1e-15)
    e, de = interp.modulus_and_gradient(corners)
    np.testing.assert_allclose(e, expected, rtol=1e-15)
    assert de.shape == (3, 8)


@pytest.mark.parametrize("m", [1, 2, 3])
@pytest.mark.parametrize("penalty", [1.0, 3.0, 4.5])
def test_cascade_value_equals_the_recursive_definition(m: int, penalty: float) -> None:
    rng = np.random.default_rng(m)
    interp = _interp(THREE[:m], penalty)
    r = rng.random((m, 50))
    np.testing.assert_allclose(interp.modulus(r), _cascade(r, interp.moduli, EMIN, penalty), rtol=1e-14)
    # the cascade stays between void and the stiffest material
    e = interp.modulus(r)
    assert np.all((e >= EMIN) & (e <= max(interp.moduli)))


@pytest.mark.parametrize("m", [1, 2, 3])
@pytest.mark.parametrize("penalty", [1.0, 3.0])
def test_cascade_gradient_equals_central_differences(m: int, penalty: float) -> None:
    rng = np.random.default_rng(10 + m)
    interp = _interp(THREE[:m], penalty)
    r = 0.05 + 0.9 * rng.random((m, 20))  # interior points
    _, de = interp.modulus_and_gradient(r)
    assert de.shape == (m, 20)
    step = 1e-6
    for k in range(m):
        rp, rm = r.copy(), r.copy()
        rp[k] += step
        rm[k] -= step
        fd = (interp.modulus(rp) - interp.modulus(rm)) / (2 * step)
        np.testing.assert_allclose(de[k], fd, rtol=1e-7, atol=1e-7 * np.abs(fd).max())
    assert interp.modulus_and_gradient(r, gradient=False)[1] is None


@pytest.mark.parametrize("penalty", [1.0, 3.0, 5.0])
def test_one_material_path_is_plain_simp(penalty: float) -> None:
    e1 = LIBRARY["A-85"].youngs_modulus_MPa
    interp = SimpInterpolation((e1,), EMIN, penalty)
    r = np.linspace(0.0, 1.0, 11)[None, :]
    e, de = interp.modulus_and_gradient(r)
    np.testing.assert_allclose(e, EMIN + r[0] ** penalty * (e1 - EMIN), rtol=1e-15)
    np.testing.assert_allclose(de[0], penalty * r[0] ** (penalty - 1) * (e1 - EMIN), rtol=1e-15)
    assert e[0] == EMIN and e[-1] == pytest.approx(e1, rel=1e-15)


def test_material_variables_switch_only_solid_elements() -> None:
    # the second variable has no effect (value or slope) on void, r1 = 0
    interp = _interp(THREE[:2])
    r = np.array([[0.0, 0.0, 1.0], [0.2, 0.9, 0.5]])
    e, de = interp.modulus_and_gradient(r)
    np.testing.assert_allclose(e[:2], EMIN)
    np.testing.assert_allclose(de[1, :2], 0.0)
    assert de[1, 2] > 0  # on solid, raising r2 stiffens towards A-85


@pytest.mark.parametrize(
    ("kwargs", "pattern"),
    [
        ({"moduli": (0.46, -1.0), "emin": 1e-6}, r"materials: moduli must be positive"),
        ({"moduli": (0.0,), "emin": 1e-6}, r"materials: moduli must be positive"),
        ({"moduli": (np.inf,), "emin": 1e-6}, r"materials: moduli must be positive"),
        ({"moduli": (), "emin": 1e-6}, r"materials: at least one material"),
        ({"moduli": (0.46, 11.51), "emin": 0.46}, r"elasticity\.emin = 0\.46 MPa must be below the softest"),
        ({"moduli": (11.51, 0.46), "emin": 1.0}, r"elasticity\.emin .* softest modulus 0\.46"),
        ({"moduli": (0.46,), "emin": 0.0}, r"elasticity\.emin must be positive"),
        ({"moduli": (0.46,), "emin": -1e-9}, r"elasticity\.emin must be positive"),
        ({"moduli": (0.46,), "emin": 1e-6, "penalty": 0.9}, r"elasticity\.penalty must be >= 1"),
        ({"moduli": (0.46,), "emin": 1e-6, "penalty": np.nan}, r"elasticity\.penalty must be >= 1"),
    ],
)
def test_bad_interpolation_settings_raise_fem_error_naming_the_field(kwargs: dict, pattern: str) -> None:
    with pytest.raises(FemError, match=pattern):
        SimpInterpolation(**kwargs)


def test_wrong_design_shape_raises_fem_error() -> None:
    interp = _interp(THREE)
    with pytest.raises(FemError, match=r"design needs 3 variable field\(s\)"):
        interp.modulus(np.zeros((2, 5)))
    with pytest.raises(FemError, match=r"design needs 3"):
        interp.modulus(np.zeros(5))
