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
import tomllib
import types
import typing
from typing import Any, Literal, TypeVar, get_args, get_origin, get_type_hints

T = TypeVar("T")


class TableError(ValueError):
    """A configuration or scenario value that cannot be used; the message names where."""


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
    try:
        return cls(**values)
    except TypeError as exc:   # a required key is missing
        raise TableError(f"{where}: {exc}") from None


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
    """Remove and return a sub-table (empty if absent); refuse anything that is not a table."""
    value = table.pop(key, {})
    if not isinstance(value, dict):
        raise TableError(f"{where} {key}: expected a table, got {_describe(value)}")
    return value
