"""The one strict reader of configuration tables (scenes, settings, campaigns, baseline sets, the virtual lab).

Every config file of the project is TOML read by :func:`fem.output.io.read_toml`
and then walked with :class:`ConfigTable`, so every config follows the same
rules:

* a key that is not read (or not in the allowed set) is an error naming it and
  the valid keys: a typo never passes silently;
* an integer is accepted where a float is expected (``1`` for ``1.0``), a
  boolean never counts as a number, and a float must be finite with
  :math:`|x| \\le` :data:`MAX_ABS` (larger values are unit slips, not inputs);
* every message names the dotted key (``materials[1].limit``), prefixed by the
  file where the reader knows it, and the error type is the caller's layer's
  (:class:`fem.errors.FemError`, :class:`loop.errors.LoopError`, ...).
"""

from __future__ import annotations

import math
from collections.abc import Mapping
from typing import Any

from fem.errors import FemError, GripforgeError

#: The largest magnitude a float setting may have.
MAX_ABS = 1e12


def check_number(key: str, value: float, error: type[GripforgeError] = FemError, prefix: str = "",
                 ranges: Mapping[str, tuple[float, float, str]] | None = None) -> float:
    """``value`` when finite and in range for ``key``, else ``error`` naming it.

    The range is :data:`MAX_ABS` either side of 0, or ``ranges[field]`` (``(low, high, what)``) for the last
    dotted part of ``key`` (``pressure[1].value_MPa`` -> ``value_MPa``).
    """
    if not math.isfinite(value):
        raise error(f"{prefix}{key} = {value!r} is not a finite number; give a finite value")
    field_name = key.rsplit(".", 1)[-1].split("[", 1)[0]
    low, high, what = (ranges or {}).get(field_name, (-MAX_ABS, MAX_ABS, "a number"))
    if not low <= value <= high:
        raise error(f"{prefix}{key} = {value!r} is out of range: expected {what}, between {low:g} and {high:g}")
    return value


class ConfigTable:
    """A table of a config file, read strictly.

    Parameters
    ----------
    data : mapping
        The table (from :func:`tomllib.loads` or a sub-table of it).
    where : str
        Its dotted key, ``''`` for the top level.
    error : type
        The exception type raised (the caller's layer's user error).
    source : path, optional
        The file the table comes from; messages then start with ``'<source>: '``.
    ranges : mapping, optional
        ``field -> (low, high, what)``: the ranges of named float fields (:func:`check_number`), shared by
        the sub-tables.
    """

    def __init__(self, data: Any, where: str = "", error: type[GripforgeError] = FemError, source: Any = None,
                 ranges: Mapping[str, tuple[float, float, str]] | None = None) -> None:
        self.where, self.error, self.source, self.ranges = where, error, source, ranges
        self.prefix = "" if source is None else f"{source}: "
        if not isinstance(data, Mapping):
            name = f"[{where}]" if where else "the file"
            raise error(f"{self.prefix}{name} must be a table, got {type(data).__name__}")
        self.data = dict(data)
        self.used: set[str] = set()

    def _child(self, data: Any, where: str) -> ConfigTable:
        return ConfigTable(data, where, self.error, self.source, self.ranges)

    def key(self, name: str) -> str:
        """The dotted key of ``name`` in this table."""
        return f"{self.where}.{name}" if self.where else name

    def fail(self, name: str, message: str) -> GripforgeError:
        """The error for key ``name``: ``'<prefix><key> <message>'``."""
        return self.error(f"{self.prefix}{self.key(name)} {message}")

    def get(self, name: str, kind: type | tuple, default: Any = ..., check=None, hint: str = "") -> Any:
        """The value of ``name``, of type ``kind`` (a type or tuple of types).

        Without ``default`` the key is required. ``check(value) -> bool`` adds a
        rule of the caller's, explained by ``hint``.
        """
        self.used.add(name)
        if name not in self.data:
            if default is ...:
                raise self.fail(name, f"is missing{': ' + hint if hint else ''}")
            return default
        value = self.data[name]
        kinds = kind if isinstance(kind, tuple) else (kind,)
        if float in kinds and isinstance(value, int) and not isinstance(value, bool):
            value = float(value)
        if not isinstance(value, kinds) or (isinstance(value, bool) and bool not in kinds):
            names = " or ".join(k.__name__ for k in kinds)
            raise self.fail(name, f"must be {names}, got {value!r}")
        if isinstance(value, float):
            check_number(self.key(name), value, self.error, self.prefix, self.ranges)
        if check is not None and not check(value):
            raise self.fail(name, f"= {value!r} is invalid{': ' + hint if hint else ''}")
        return value

    def positive(self, name: str, default: Any = ...) -> int:
        """An integer >= 1."""
        value = self.get(name, int, default)
        if value < 1:
            raise self.fail(name, f"must be a positive integer, got {value}")
        return value

    def choice(self, name: str, choices: tuple[str, ...], default: Any = ...) -> str:
        """A string out of ``choices``."""
        value = self.get(name, str, default)
        if value not in choices:
            raise self.fail(name, f"= {value!r}; choose one of {list(choices)}")
        return value

    def sub(self, name: str) -> ConfigTable:
        """The sub-table ``name`` (empty when absent)."""
        self.used.add(name)
        return self._child(self.data.get(name, {}), self.key(name))

    def table(self, name: str, required: bool = False) -> ConfigTable | None:
        """The sub-table ``name``; None when absent and not ``required``."""
        self.used.add(name)
        if name not in self.data:
            if required:
                raise self.fail(name, f"is missing: add a [{self.key(name)}] table")
            return None
        return self._child(self.data[name], self.key(name))

    def tables(self, name: str) -> list[ConfigTable]:
        """The array of tables ``[[name]]`` (empty when absent)."""
        self.used.add(name)
        items = self.data.get(name, [])
        if not isinstance(items, list):
            raise self.fail(name, f"must be an array of tables ([[{self.key(name)}]])")
        return [self._child(item, f"{self.key(name)}[{i}]") for i, item in enumerate(items)]

    def check(self, allowed: set[str]) -> None:
        """Refuse keys outside ``allowed``."""
        self._refuse(sorted(set(self.data) - allowed), allowed)

    def finish(self) -> None:
        """Refuse keys that were never read."""
        self._refuse(sorted(set(self.data) - self.used), self.used)

    def _refuse(self, unknown: list[str], valid: set[str]) -> None:
        if unknown:
            where = f"[{self.where}]" if self.where else "the top level"
            raise self.error(f"{self.prefix}unknown key(s) {unknown} at {where}; valid keys are {sorted(valid)} "
                             "(check the spelling)")


def read_table_file(path: Any, table: str, what: str, error: type[GripforgeError] = FemError) -> dict:
    """The one table ``[table]`` of a TOML file that may hold only it (an optimiser settings file, a lab config).

    A missing, non-UTF-8 or malformed file, another table beside it, or ``table`` that is not a table is one
    ``error`` naming ``what`` (the option that named the file) and the fix. An absent table reads as empty.
    """
    from fem.output.io import read_toml

    try:
        data = read_toml(path, what)
    except FemError as exc:
        raise error(str(exc)) from None
    extra = sorted(set(data) - {table})
    if extra:
        raise error(f"{what} {path}: unknown table(s) {extra}; put the settings in [{table}]")
    values = data.get(table, {})
    if not isinstance(values, Mapping):
        raise error(f"{what} {path}: {table} must be a table ([{table}]), got {values!r}")
    return dict(values)
