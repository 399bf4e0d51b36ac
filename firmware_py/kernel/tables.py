"""Strict, typed reading of TOML tables into frozen dataclasses.

One dataclass declares a table: its fields are the allowed keys, their defaults the
defaults, their type hints the types. Anything else is an error that names the file, the
table and the key -- a typo must never fall back silently to a default.

Supported field types: ``float`` (an integer is accepted), ``int``, ``bool``, ``str``,
``Literal[...]``, ``tuple[float, ...]``, ``tuple[tuple[float, float], ...]``, a nested
dataclass (a sub-table) and ``X | None``.

Written by hand (about 100 lines) rather than taken from pydantic: it needs only tomllib
and dataclasses, which the robot already has, and its errors are in the vocabulary of the
files.
"""

from __future__ import annotations

import dataclasses
import math
import os
import re
import tomllib
import types
import typing
from typing import Any, Callable, Literal, TypeVar, get_args, get_origin, get_type_hints

T = TypeVar("T")


class TableError(ValueError):
    """A configuration or scenario value that cannot be used; the message names where."""


@dataclasses.dataclass(frozen=True)
class Range:
    """The values a number (or each number of an array) may take: ``low <= v <= high``, or
    ``low < v`` / ``v < high`` where open; None: no bound that side."""

    low: float | None = None
    high: float | None = None
    low_open: bool = False
    high_open: bool = False

    def holds(self, v: float) -> bool:
        if self.low is not None and (v <= self.low if self.low_open else v < self.low):
            return False
        if self.high is not None and (v >= self.high if self.high_open else v > self.high):
            return False
        return True

    def text(self) -> str:
        lo = None if self.low is None else f"{'>' if self.low_open else '>='} {self.low:g}"
        hi = None if self.high is None else f"{'<' if self.high_open else '<='} {self.high:g}"
        return " and ".join(b for b in (lo, hi) if b) or "any"


def ranged(default: Any, low: float | None = None, high: float | None = None, *, low_open: bool = False,
           high_open: bool = False) -> Any:
    """A table field with its default and its range, declared once: ``parse`` refuses a value
    outside it naming the file, table, key, value and range; the references show it."""
    return dataclasses.field(default=default, metadata={"range": Range(low, high, low_open, high_open)})


def positive(default: Any, high: float | None = None) -> Any:
    """A field that must be > 0 (and <= ``high``)."""
    return ranged(default, 0.0, high, low_open=True)


NAME_PATTERN = r"[A-Za-z0-9_-][A-Za-z0-9_.-]{0,63}"    # a robot's, a follower's, a scenario's name: a file's too


def name_field(default: Any = dataclasses.MISSING) -> Any:
    """A name field: 1 to 64 letters, digits, ``_``, ``-`` or ``.`` (not first): it names files
    and logs too (the recorder's segment names)."""
    return dataclasses.field(default=default, metadata={"pattern": NAME_PATTERN})


@dataclasses.dataclass(frozen=True)
class Rule:
    """A rule tying a table's keys together (a minimum below its maximum, a stale time below its
    timeout), declared on the table's class in ``RULES``: ``parse`` refuses a table that breaks
    it, naming ``key`` and its value; the references list it under the table."""

    key: str                              # the key the error names
    text: str                             # what must hold, in the file's words
    holds: Callable[[Any], bool]          # of the parsed table


def rules(cls: type) -> tuple[Rule, ...]:
    """The rules a table's class declares (``RULES``; none: ())."""
    return tuple(getattr(cls, "RULES", ()))


def field_range(f: dataclasses.Field) -> Range | None:
    """The declared range of a table field (None: none declared)."""
    return f.metadata.get("range") if f.metadata else None


def _check_range(value: Any, rng: Range, where: str) -> None:
    numbers = value if isinstance(value, tuple) else (value,)
    for v in numbers:
        if isinstance(v, (int, float)) and not isinstance(v, bool) and not rng.holds(v):
            raise TableError(f"{where} = {value!r}: out of range (must be {rng.text()})")


def _describe(value: Any) -> str:
    return f"{value!r} ({type(value).__name__})"


def _convert(value: Any, hint: Any, where: str) -> Any:
    origin = get_origin(hint)
    if origin is typing.Union or origin is types.UnionType:
        args = [a for a in get_args(hint) if a is not type(None)]
        if value is None and len(args) < len(get_args(hint)):
            return None
        return _convert(value, args[0], where)
    if origin is Literal:
        choices = get_args(hint)
        if value not in choices:
            raise TableError(f"{where}: {_describe(value)} is not one of {', '.join(map(repr, choices))}")
        return value
    if origin is tuple:
        args = get_args(hint)
        if not isinstance(value, (list, tuple)):
            raise TableError(f"{where}: expected an array, got {_describe(value)}")
        if len(args) == 2 and args[1] is Ellipsis:
            return tuple(_convert(v, args[0], f"{where}[{i}]") for i, v in enumerate(value))
        if len(value) != len(args):
            raise TableError(f"{where}: expected {len(args)} values, got {len(value)}")
        return tuple(_convert(v, a, f"{where}[{i}]") for i, (v, a) in enumerate(zip(value, args)))
    if dataclasses.is_dataclass(hint):
        if not isinstance(value, dict):
            raise TableError(f"{where}: expected a table, got {_describe(value)}")
        return parse(hint, value, where)
    if hint is float:
        if isinstance(value, bool) or not isinstance(value, (int, float)):
            raise TableError(f"{where}: expected a number, got {_describe(value)}")
        if not math.isfinite(value):
            raise TableError(f"{where}: expected a finite number, got {value!r}")
        return float(value)
    if hint is int:
        if isinstance(value, bool) or not isinstance(value, int):
            raise TableError(f"{where}: expected an integer, got {_describe(value)}")
        return value
    if hint is bool:
        if not isinstance(value, bool):
            raise TableError(f"{where}: expected true or false, got {_describe(value)}")
        return value
    if hint is str:
        if not isinstance(value, str):
            raise TableError(f"{where}: expected a string, got {_describe(value)}")
        return value
    raise TypeError(f"{where}: unsupported field type {hint!r}")  # a programming error


def parse(cls: type[T], table: dict[str, Any], where: str) -> T:
    """Build ``cls`` from ``table``; ``where`` prefixes every error (e.g. 'x.toml [plant]')."""
    hints = get_type_hints(cls)
    fields = {f.name: f for f in dataclasses.fields(cls) if f.init}
    unknown = sorted(set(table) - set(fields))
    if unknown:
        raise TableError(f"{where}: unknown key{'s' if len(unknown) > 1 else ''} "
                         f"{', '.join(map(repr, unknown))}; allowed: {', '.join(sorted(fields))}")
    values = {}
    for name, value in table.items():
        values[name] = _convert(value, hints[name], f"{where} {name}")
        rng = field_range(fields[name])
        if rng is not None and values[name] is not None:
            _check_range(values[name], rng, f"{where} {name}")
        pattern = fields[name].metadata.get("pattern") if fields[name].metadata else None
        if pattern is not None and not re.fullmatch(pattern, values[name]):
            raise TableError(f"{where} {name} = {values[name]!r}: a name is 1 to 64 letters, digits, '_', '-' "
                             f"or '.' (not first)")
    try:
        obj = cls(**values)
    except TypeError as exc:   # a required key is missing
        raise TableError(f"{where}: {exc}") from None
    for rule in rules(cls):
        if not rule.holds(obj):
            raise TableError(f"{where} {rule.key} = {getattr(obj, rule.key)!r}: {rule.text}")
    return obj


def load_toml(path: str | os.PathLike[str], error: type[TableError], what: str) -> dict[str, Any]:
    """The TOML file at ``path`` as a dict; a missing or malformed file is an ``error`` that
    names the file (``what``: 'config', 'scenario', ...)."""
    try:
        with open(path, "rb") as fh:
            return tomllib.load(fh)
    except FileNotFoundError:
        raise error(f"{path}: no such {what} file") from None
    except IsADirectoryError:
        raise error(f"{path}: is a directory, not a {what} file") from None
    except tomllib.TOMLDecodeError as exc:
        raise error(f"{path}: not valid TOML: {exc}") from None
    except UnicodeDecodeError as exc:              # a binary file: TOML is UTF-8 text
        raise error(f"{path}: not a {what} file (not UTF-8 text: byte {exc.start})") from None
    except OSError as exc:
        raise error(f"{path}: cannot read the {what} file: {exc.strerror or exc}") from None


def pop_table(table: dict[str, Any], key: str, where: str) -> dict[str, Any]:
    """Remove and return a sub-table (empty if absent), a copy: popping its own sub-tables
    leaves the caller's document whole; refuse anything that is not a table."""
    value = table.pop(key, {})
    if not isinstance(value, dict):
        raise TableError(f"{where} {key}: expected a table, got {_describe(value)}")
    return dict(value)
