"""The parameter registry: named, ranged values a ground station can read and set at run time.

A parameter is declared once by a ``ParamSpec`` (name, default, range, units); the
``ParamRegistry`` holds the current values, refuses anything outside the declaration with a
``ParamError`` that names the parameter, tells subscribers of every change, and persists the
values that differ from their defaults as a small TOML file of overrides, written so that a
crash or power loss mid-write leaves the previous file intact.

Names follow MAVLink's ``param_id``: at most 16 characters of ``A-Z 0-9 _``, starting with a
letter. Values are float64 here; the MAVLink protocol (``firmware_py.onboard.link.params``) carries
float32 on the wire, and integer parameters as a float holding the integer ("C cast", as
ArduPilot does). Ranges must therefore lie within float32's range.

Controller gains as parameters (``gains_params``, ``gains_from_params``), one parameter per
scalar of a ``Gains`` dataclass instance, whose current values become the parameters'
defaults. A gain's range is declared by its class's default d (not by the value a file
gives it), and the same range is enforced on a configuration's or a scenario's gains
(``parse_gains``) as on PARAM_SET:

* ``float`` -> float parameter; range d > 0: [0, 100 d]; d == 0: [0, 1]; d < 0:
  [100 d, 0] (a law refuses, in its ``check``, a 0 it cannot run with), unless the field
  declares its own (``kernel.tables.ranged``, both bounds). Units are left empty (gains have mixed units); the
  description is the field's path, which carries the unit suffix.
* ``int`` -> integer parameter, range [1, max(10 d, 1)], not live (e.g. the network's neuron
  count sets the shape of the controller's memory, so it takes effect at the next start).
* ``bool`` -> integer parameter 0/1.
* ``Literal[...]`` -> integer parameter, the index of the choice in declared order, range
  [0, n - 1]; the description lists the choices ("0=corrected, 1=printed").
* ``tuple[float, ...]`` -> one float parameter per element, NAME0, NAME1, ... (the length is
  the default value's).
* a nested dataclass -> its fields, flattened under the field's name as a sub-prefix.

A name is prefix + FIELD (upper case). Only a name longer than 16 characters is shortened,
by every entry of ``ABBREVIATIONS`` (whole words between underscores); if it is still too
long ``gains_params`` raises ``ParamError``, so a new gain with a long name fails a test,
not the robot.
"""

from __future__ import annotations

import dataclasses
import math
import os
import re
import tomllib
import typing
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Callable, Iterable, Iterator, Literal

from firmware_py.kernel.files import write_atomic
from firmware_py.kernel.tables import TableError, field_range, parse

NAME_LENGTH = 16                      # MAVLink param_id is char[16]
FLOAT32_MAX = 3.4028234663852886e38
INTEGER_TOLERANCE = 1e-6              # an integer parameter given 3.0000001 stores 3

_NAME = re.compile(r"[A-Z][A-Z0-9_]*")

# (words, replacement), applied in order to a name that does not fit in 16 characters
ABBREVIATIONS: tuple[tuple[str, str], ...] = (
    ("NN_INPUT_SCALE", "NN_INSCALE"),
    ("DISCRETISATION", "DISC"),
    ("LEARNING_LAW", "LEARN"),
    ("LAMBDA_PER_S", "LAMBDA"),
    ("FALLBACK_HOLD", "FB_HOLD"),
    ("RATE_FILTER", "RATE_FILT"),
    ("RICCATI", "RIC"),
    ("THESIS", "TH"),
    ("CONTROL", "CTRL"),
    ("MIN_SPEED_MPS", "MIN_SPEED"),
    ("MAX_SPEED_MPS", "MAX_SPEED"),
    ("HEADING_P_PER_S", "HDG_P"),
    ("YAW_RATE_LIMIT_RADPS", "YAWR_LIM"),
    ("TRACKER", "TRK"),
    ("SPEED_P_PER_S", "SPD_P"),
    ("SPEED_I_PER_S2", "SPD_I"),
    ("STEER_K_PER_S", "STEER_K"),
)


class ParamError(ValueError):
    """A parameter declaration, name or value that cannot be used.

    ``str()`` names where (the parameter, and the file when loading); ``reason`` is the short
    why, small enough for a 50-character MAVLink STATUSTEXT.
    """

    def __init__(self, where: str, reason: str) -> None:
        super().__init__(f"{where}: {reason}")
        self.where = where
        self.reason = reason


@dataclass(frozen=True)
class ParamSpec:
    name: str            # <= 16 chars of A-Z 0-9 _, starting with a letter
    default: float
    min: float
    max: float
    units: str = ""
    description: str = ""
    integer: bool = False   # sent as MAV_PARAM_TYPE_INT32, the value carried as a float
    live: bool = True       # False: stored and persisted now, takes effect at the next start
    excluded: tuple[float, ...] = ()    # values inside the range that are still refused ...
    excluded_why: str = ""              # ... and why (a rule tying it to another value)


def _check_name(name: str) -> None:
    if not isinstance(name, str) or not _NAME.fullmatch(name) or len(name) > NAME_LENGTH:
        raise ParamError(repr(name), f"a name is 1 to {NAME_LENGTH} characters of A-Z 0-9 _, "
                                     "starting with a letter")


def _check_spec(spec: ParamSpec) -> None:
    _check_name(spec.name)
    bounds = (spec.min, spec.default, spec.max)
    if not all(isinstance(v, (int, float)) and abs(v) <= FLOAT32_MAX for v in bounds):
        raise ParamError(spec.name, "min, default and max must be finite float32 numbers")
    if not spec.min <= spec.default <= spec.max:
        raise ParamError(spec.name, f"default {spec.default:g} outside range {spec.min:g}..{spec.max:g}")
    if spec.integer and not all(float(v).is_integer() for v in bounds):
        raise ParamError(spec.name, "an integer parameter needs integer min, default and max")


class ParamRegistry:
    """The current value of every declared parameter, in declaration order (the MAVLink index)."""

    def __init__(self, specs: Iterable[ParamSpec]) -> None:
        self._specs: dict[str, ParamSpec] = {}
        for spec in specs:
            _check_spec(spec)
            if spec.name in self._specs:
                raise ParamError(spec.name, "declared twice")
            self._specs[spec.name] = spec
        self._names = tuple(self._specs)
        self._index = {name: i for i, name in enumerate(self._names)}
        self._values = {name: float(spec.default) for name, spec in self._specs.items()}
        self._subscribers: list[tuple[str, Callable[[str, float], None]]] = []
        self._rules: list[tuple[str, Callable[[str, float], str | None]]] = []
        self.dirty = False   # a value changed since the last save_overrides()

    def __len__(self) -> int:
        return len(self._names)

    def __contains__(self, name: object) -> bool:
        return name in self._specs

    def __iter__(self) -> Iterator[str]:
        return iter(self._names)

    def names(self) -> tuple[str, ...]:
        return self._names

    def spec(self, name: str) -> ParamSpec:
        try:
            return self._specs[name]
        except KeyError:
            raise ParamError(str(name), "unknown parameter") from None

    def index(self, name: str) -> int:
        self.spec(name)
        return self._index[name]

    def name_at(self, index: int) -> str:
        if not 0 <= index < len(self._names):
            raise ParamError(f"index {index}", f"no parameter (there are {len(self._names)})")
        return self._names[index]

    def get(self, name: str) -> float:
        self.spec(name)
        return self._values[name]

    def values(self) -> dict[str, float]:
        return dict(self._values)

    def changed(self) -> dict[str, float]:
        """The values that differ from their defaults, in declaration order."""
        return {n: self._values[n] for n in self._names if self._values[n] != self._specs[n].default}

    def _checked(self, name: str, value: Any) -> float:
        """The value ``set`` would store, or ``ParamError``."""
        spec = self.spec(name)
        where = f"{name} = {value!r} refused"
        if isinstance(value, bool) or not isinstance(value, (int, float)):
            raise ParamError(where, "not a number")
        value = float(value)
        if not math.isfinite(value):
            raise ParamError(where, "not finite")
        if spec.integer:
            if abs(value - round(value)) > INTEGER_TOLERANCE:
                raise ParamError(where, "not an integer")
            value = float(round(value))
        if not spec.min <= value <= spec.max:
            raise ParamError(where, f"range {spec.min:g}..{spec.max:g}")
        if value in spec.excluded:
            raise ParamError(where, spec.excluded_why or f"{value:g} is not allowed")
        for prefix, rule in self._rules:
            why = rule(name, value) if name.startswith(prefix) else None
            if why is not None:
                raise ParamError(where, why)
        return value

    def add_rule(self, prefix: str, rule: Callable[[str, float], str | None]) -> None:
        """A rule ``set`` checks a value of a name starting with ``prefix`` against, after its
        range: ``rule(name, value)`` returns why it is refused (None: accepted), a reason
        short enough for a STATUSTEXT (e.g. a controller's check of its gains)."""
        self._rules.append((prefix, rule))

    def proposed(self, name: str, value: float) -> "ProposedValues":
        """The registry's values as they would be with ``name`` = ``value`` (read-only)."""
        return ProposedValues(self, name, value)

    def set(self, name: str, value: float) -> float:
        """Store ``value`` (an integer parameter's rounded) and return what was stored;
        subscribers hear of it if it changed. ``ParamError`` leaves the value as it was."""
        value = self._checked(name, value)
        if value != self._values[name]:
            self._values[name] = value
            self.dirty = True
            for prefix, callback in self._subscribers:
                if name.startswith(prefix):
                    callback(name, value)
        return value

    def subscribe(self, callback: Callable[[str, float], None], prefix: str = "") -> None:
        """Call ``callback(name, new value)`` after every change of a name starting with
        ``prefix``. A callback's exception propagates out of ``set`` (the value is stored)."""
        self._subscribers.append((prefix, callback))

    def load_overrides(self, path: str | os.PathLike[str]) -> list[str]:
        """Apply a TOML file of ``NAME = value`` lines (a missing file is no overrides) and
        return the names it set. Every entry is checked before any is applied, so a bad file
        changes nothing; subscribers hear of the changes. The values came from the file, so
        ``dirty`` is left as it was."""
        path = Path(path)
        try:
            table = tomllib.loads(path.read_text(encoding="utf-8"))
        except FileNotFoundError:
            return []
        except (tomllib.TOMLDecodeError, UnicodeDecodeError) as exc:
            raise ParamError(str(path), f"not a TOML file: {exc}") from None
        checked = {}
        for name, value in table.items():
            try:
                checked[name] = self._checked(name, value)
            except ParamError as exc:
                raise ParamError(f"{path}: {exc.where}", exc.reason) from None
        dirty = self.dirty
        for name, value in checked.items():
            self.set(name, value)
        self.dirty = dirty
        return list(checked)

    def save_overrides(self, path: str | os.PathLike[str]) -> None:
        """Write every value that differs from its default, crash-safely (``write_atomic``:
        on any failure the previous file is untouched)."""
        path = Path(path)
        lines = ["# Parameter overrides: the values that differ from their defaults.",
                 "# Written by the robot; edit with care, an unknown name stops its start."]
        for name, value in self.changed().items():
            lines.append(f"{name} = {int(value) if self._specs[name].integer else repr(value)}")
        write_atomic(path, "\n".join(lines) + "\n")
        self.dirty = False


class ProposedValues:
    """A registry's values with one changed, for a rule to judge before it is stored."""

    def __init__(self, registry: ParamRegistry, name: str, value: float) -> None:
        self._registry, self._name, self._value = registry, name, value

    def get(self, name: str) -> float:
        return self._value if name == self._name else self._registry.get(name)


# --- controller gains ----------------------------------------------------------------------

def _abbreviate(body: str) -> str:
    for words, short in ABBREVIATIONS:
        body = re.sub(rf"(?<![A-Z0-9]){words}(?![A-Z0-9])", short, body)
    return body


def _name(prefix: str, body: str, longest_suffix: str = "") -> str:
    """prefix + body, the body abbreviated if the longest name of the field would not fit."""
    if len(prefix + body + longest_suffix) > NAME_LENGTH:
        body = _abbreviate(body)
        if len(prefix + body + longest_suffix) > NAME_LENGTH:
            raise ParamError(prefix + body + longest_suffix,
                             f"longer than {NAME_LENGTH} characters; add an abbreviation")
    return prefix + body


def _float_range(d: float) -> tuple[float, float]:
    """[0, 100 d] (mirrored for d < 0; [0, 1] for d = 0), to 12 digits: 28.0, not
    28.000000000000004. 0 is in every range: a gain of 0 is "off" where a law allows it, and
    the law's own check (its ``check``) refuses it where it does not."""
    if d == 0:
        return 0.0, 1.0
    lo, hi = sorted((0.0, d * 100))
    return float(f"{lo:.12g}"), float(f"{hi:.12g}")


def _fields(gains: Any) -> Iterator[tuple[dataclasses.Field, Any, Any]]:
    """(field, resolved type hint, value) of every init field of a Gains instance."""
    hints = typing.get_type_hints(type(gains))
    for f in dataclasses.fields(gains):
        if f.init:
            yield f, hints[f.name], getattr(gains, f.name)


def _specs(prefix: str, sub: str, where: str, gains: Any, defaults: Any) -> Iterator[ParamSpec]:
    """``sub``: the name's sub-prefix of a nested dataclass; ``where``: its dotted path;
    ``defaults``: the class's defaults, which declare each gain's range."""
    for f, hint, value in _fields(gains):
        body, path, d = sub + f.name.upper(), where + f.name, getattr(defaults, f.name)
        if dataclasses.is_dataclass(hint):
            yield from _specs(prefix, body + "_", path + ".", value, d)
        elif typing.get_origin(hint) is tuple:
            name = _name(prefix, body, str(len(value) - 1))
            for i, v in enumerate(value):
                yield ParamSpec(f"{name}{i}", float(v), *_float_range(d[min(i, len(d) - 1)] if d else v),
                                description=f"{path}[{i}]")
        elif typing.get_origin(hint) is Literal:
            choices = typing.get_args(hint)
            listing = ", ".join(f"{i}={c}" for i, c in enumerate(choices))
            yield ParamSpec(_name(prefix, body), float(choices.index(value)), 0.0, len(choices) - 1.0,
                            description=f"{path}: {listing}", integer=True)
        elif hint is bool:
            yield ParamSpec(_name(prefix, body), float(value), 0.0, 1.0,
                            description=f"{path}: 0=false, 1=true", integer=True)
        elif hint is int:
            yield ParamSpec(_name(prefix, body), float(value), 1.0, float(max(10 * d, 1)),
                            description=f"{path} (takes effect at restart)", integer=True, live=False)
        elif hint is float:
            declared = field_range(f)          # a gain whose law needs another range declares it (ranged)
            bounds = (declared.low, declared.high) if declared is not None else _float_range(d)
            yield ParamSpec(_name(prefix, body), float(value), *bounds, description=path)
        else:
            raise TypeError(f"{path}: unsupported gain type {hint!r}")   # a programming error


def gains_range_error(gains: Any) -> str | None:
    """What of a Gains instance lies outside its declared ranges, as a file's key would say it
    (``path = value: out of range (...)``); None: nothing."""
    for spec in _specs("", "", "", gains, type(gains)()):
        if not spec.min <= spec.default <= spec.max:
            return (f"{spec.description.split(':')[0]} = {spec.default:g}: out of range (must be >= {spec.min:g} "
                    f"and <= {spec.max:g})")
    return None


def parse_gains(cls: type, table: dict[str, Any], where: str) -> Any:
    """A Gains table (``kernel.tables.parse``) within its declared ranges; TableError naming
    ``where``, the gain, its value and its range."""
    gains = parse(cls, table, where)
    error = gains_range_error(gains)
    if error is not None:
        raise TableError(f"{where} {error}")
    return gains


def gains_params(prefix: str, gains: Any) -> list[ParamSpec]:
    """One ParamSpec per scalar of the Gains dataclass instance ``gains`` (its values are the
    defaults), named ``prefix + FIELD``; see the module docstring for the mapping."""
    return list(_specs(prefix, "", "", gains, type(gains)()))


def _from_params(registry: ParamRegistry, prefix: str, sub: str, gains: Any) -> Any:
    changes = {}
    for f, hint, value in _fields(gains):
        body = sub + f.name.upper()
        if dataclasses.is_dataclass(hint):
            changes[f.name] = _from_params(registry, prefix, body + "_", value)
        elif typing.get_origin(hint) is tuple:
            name = _name(prefix, body, str(len(value) - 1))
            changes[f.name] = tuple(registry.get(f"{name}{i}") for i in range(len(value)))
        elif typing.get_origin(hint) is Literal:
            changes[f.name] = typing.get_args(hint)[int(registry.get(_name(prefix, body)))]
        else:   # bool, int, float
            changes[f.name] = hint(registry.get(_name(prefix, body)))
    return dataclasses.replace(gains, **changes)


def gains_from_params(registry: ParamRegistry | ProposedValues, prefix: str, gains: Any) -> Any:
    """A new instance of ``gains``'s class (nested dataclasses too) with the registry's
    values of the parameters ``gains_params(prefix, gains)`` declared."""
    return _from_params(registry, prefix, "", gains)
