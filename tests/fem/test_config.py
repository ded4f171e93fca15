"""The one strict config reader (fem.config): the same rules for every config of the project."""

from __future__ import annotations

import math

import pytest

from fem.config import MAX_ABS, ConfigTable
from fem.errors import FemError, GripforgeError
from loop.errors import LoopError
from surrogate.errors import SurrogateError


def test_an_integer_is_a_float_but_a_boolean_is_no_number() -> None:
    t = ConfigTable({"a": 2, "b": True, "c": 1.5})
    assert t.get("a", float) == 2.0 and isinstance(t.get("a", float), float)
    assert t.get("a", int) == 2
    with pytest.raises(FemError, match=r"^b must be float, got True$"):
        t.get("b", float)
    with pytest.raises(FemError, match=r"^c must be int, got 1.5$"):
        t.get("c", int)


@pytest.mark.parametrize("value", [math.nan, math.inf, -math.inf, 1e300, -2 * MAX_ABS])
def test_a_float_must_be_finite_and_sane(value: float) -> None:
    t = ConfigTable({"inner": {"x": value}}, source="cfg.toml", error=LoopError)
    with pytest.raises(LoopError, match=r"^cfg\.toml: inner\.x = .* (not a finite number|out of range)"):
        t.sub("inner").get("x", float)


def test_ranges_of_named_fields_apply_in_sub_tables() -> None:
    ranges = {"value_MPa": (-1.0, 1.0, "a pressure")}
    t = ConfigTable({"p": [{"value_MPa": 2.0}, {"value_MPa": 0.5}]}, ranges=ranges)
    first, second = t.tables("p")
    with pytest.raises(FemError, match=r"p\[0\]\.value_MPa = 2\.0 is out of range: expected a pressure"):
        first.get("value_MPa", float)
    assert second.get("value_MPa", float) == 0.5


def test_unknown_and_unread_keys_are_named_with_the_valid_ones() -> None:
    t = ConfigTable({"name": "x", "colour": "red"})
    with pytest.raises(FemError, match=r"unknown key\(s\) \['colour'\] at the top level; valid keys are \['name'\]"):
        t.check({"name"})
    t.get("name", str)
    with pytest.raises(FemError, match=r"unknown key\(s\) \['colour'\]"):
        t.finish()


def test_missing_keys_defaults_and_choices() -> None:
    t = ConfigTable({"mode": "fast"}, "run")
    assert t.get("n", int, 3) == 3
    with pytest.raises(FemError, match=r"^run\.n is missing$"):
        t.get("n", int)
    with pytest.raises(FemError, match=r"run\.mode = 'fast'; choose one of \['slow'\]"):
        t.choice("mode", ("slow",))
    with pytest.raises(FemError, match=r"\[run\] must be a table"):
        ConfigTable([1, 2], "run")


def test_every_layer_s_error_is_one_gripforge_error() -> None:
    assert all(issubclass(e, GripforgeError) for e in (FemError, SurrogateError, LoopError))
