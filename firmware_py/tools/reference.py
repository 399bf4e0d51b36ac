"""The references of the two file formats a user writes, generated from the code's own
tables so they cannot drift: ``python -m firmware_py reference [--out docs]`` writes
``robot-config.md`` (a robot's TOML: ``firmware_py.onboard.config.TABLES``) and
``scenario-format.md`` (a scenario: ``firmware_py.hil.scenario.TABLES``).

Each table is its dataclass: every key with its type, its default (or "required") and the
comment its declaration carries in the source, and its range where the table declares one
(``kernel.tables.ranged``: the same declaration ``parse`` enforces); the table's description is
the first paragraph of the class's docstring; below it the rules that tie its keys together
(``kernel.tables.Rule``, the class's ``RULES``: enforced by ``parse`` too). Rules that span
tables (a robot that follows itself) are checked by the loaders and named in their errors.
``tests/test_paramdoc.py`` regenerates both and compares them with the shipped files.
"""

from __future__ import annotations

import dataclasses
import inspect
import re
import types
import typing
from pathlib import Path
from typing import Any

from firmware_py.kernel.tables import field_range, rules

UNITS = ("Units are in the key's name: `_m` metres, `_s` seconds, `_ms` milliseconds, `_hz` hertz, "
         "`_mps` m/s, `_mps2` m/s², `_rad` radians, `_radps` rad/s, `_deg` degrees, `_kg`, `_n_m` "
         "newton metres, `_us` microseconds (pulse widths and clocks), `_ppm` parts per million, "
         "`_mib`/`_mb` mebibytes.")


def _type_text(t: Any) -> str:
    origin, args = typing.get_origin(t), typing.get_args(t)
    if origin is typing.Literal:
        return " \\| ".join(f'"{a}"' if isinstance(a, str) else str(a) for a in args)
    if origin is tuple:
        if len(args) == 2 and args[1] is Ellipsis:
            return f"array of {_type_text(args[0])}"
        return "[" + ", ".join(_type_text(a) for a in args) + "]"
    if origin in (typing.Union, types.UnionType):
        return " or ".join(_type_text(a) for a in args if a is not type(None)) + (" (optional)" if type(None) in args else "")
    if dataclasses.is_dataclass(t):
        return f"table ({t.__name__})"
    return getattr(t, "__name__", str(t))


def _toml(value: Any) -> str:
    if isinstance(value, bool):
        return "true" if value else "false"
    if isinstance(value, str):
        return f'"{value}"'
    if isinstance(value, (tuple, list)):
        return "[" + ", ".join(_toml(v) for v in value) + "]"
    if dataclasses.is_dataclass(value):
        return "{ " + ", ".join(f"{f.name} = {_toml(getattr(value, f.name))}" for f in dataclasses.fields(value)) + " }"
    if isinstance(value, float):
        return repr(value)
    return str(value)


def _comments(cls: type) -> dict[str, str]:
    """Each field's description in the class's source: the comment lines just above its
    declaration, then the comment at its end."""
    try:
        lines = inspect.getsource(cls).splitlines()
    except (OSError, TypeError):
        return {}
    names = {f.name for f in dataclasses.fields(cls)}
    out: dict[str, str] = {}
    above: list[str] = []
    for line in lines:
        c = re.match(r"\s+#\s?(.*)$", line)
        if c:
            above.append(c.group(1).strip())
            continue
        m = re.match(r"\s+(\w+)\s*:[^#]*?(?:#\s?(.*))?$", line)
        if m and m.group(1) in names:
            trailing = re.sub(r"^type: ignore\[[^]]*\]\s*#?\s*", "", (m.group(2) or "").strip())
            out[m.group(1)] = " ".join(above + ([trailing] if trailing else []))
        above = []
    return out


def table(name: str, cls: type, heading: str) -> list[str]:
    hints = typing.get_type_hints(cls)
    doc = inspect.getdoc(cls) or ""
    first = doc.split("\n\n")[0].replace("\n", " ") if doc and not doc.startswith(cls.__name__ + "(") else ""
    lines = [f"## {heading}", ""] + ([first, ""] if first else [])
    lines += ["| key | type | default | range | description |", "|---|---|---|---|---|"]
    comments = _comments(cls)
    for f in dataclasses.fields(cls):
        if not f.init:
            continue
        if f.default is not dataclasses.MISSING:
            default = _toml(f.default)
        elif f.default_factory is not dataclasses.MISSING:       # type: ignore[misc]
            default = _toml(f.default_factory())                  # type: ignore[misc]
        else:
            default = "required"
        text = comments.get(f.name, "").replace("|", "\\|")
        rng = field_range(f)
        allowed = rng.text().replace(">", "&gt;").replace("<", "&lt;") if rng is not None else ""
        if f.metadata.get("pattern"):
            allowed = "a name: 1-64 of `A-Z a-z 0-9 _ - .`, not `.` first"
        lines.append(f"| `{f.name}` | {_type_text(hints[f.name])} | `{default}` | {allowed} | {text} |")
    ties = rules(cls)
    if ties:
        lines += ["", "Rules (a table that breaks one is refused, naming the key):", ""]
        lines += [f"- `{r.key}`: {r.text}" for r in ties]
    return lines + [""]


def robot_config() -> str:
    from firmware_py.onboard.config import TABLES
    lines = ["# Robot configuration", "",
             "A robot's TOML (`python -m firmware_py run --config FILE`; the shipped follower is",
             "`deploy/robot.toml`, the leader `deploy/leader.toml`). Every key is optional unless marked",
             "required; an unknown table or key, a wrong type or a value out of range stops the start",
             "with an error naming the file, table and key. `[controller.gains]` takes the chosen",
             "controller's gains, each within the range its parameter declares (every controller's are",
             "in `docs/parameters.md`, as parameters: the same range a ground station's PARAM_SET meets).",
             "Generated by `python -m firmware_py reference`.", "", UNITS, ""]
    for name, cls in TABLES.items():
        lines += table(name, cls, f"[{name}]")
    return "\n".join(lines).rstrip() + "\n"


def scenario_format() -> str:
    from firmware_py.hil.scenario import ROBOT_TABLES, TABLES
    heading = {"top": "Top-level keys", "followers": "[[followers]] (one per follower)",
               "faults": "[[faults]] (one per fault)"}
    lines = ["# Scenario format", "",
             "A scenario's TOML (`python -m firmware_py sim FILE`; the shipped ones are in",
             "`hil/scenarios/`). Every key is optional unless marked required; an unknown table or key,",
             "a wrong type or a value out of range is an error naming the file, table and key (exit 2).",
             "`[followers.gains]` takes the follower's controller's gains, each within its parameter's",
             "range (`docs/parameters.md`).",
             f"`[robot.TABLE]` for TABLE in {', '.join(ROBOT_TABLES)} sets every robot's configuration",
             "table of that name (`docs/robot-config.md`): what the robots are told; the world's",
             "tables are never copied into a robot. Generated by `python -m firmware_py reference`.", "", UNITS, ""]
    for name, cls in TABLES.items():
        lines += table(name, cls, heading.get(name, f"[{name}]"))
    return "\n".join(lines).rstrip() + "\n"


def write(out_dir: str | Path) -> list[Path]:
    from firmware_py.kernel.files import write_atomic
    out = Path(out_dir)
    paths = [out / "robot-config.md", out / "scenario-format.md"]
    write_atomic(paths[0], robot_config())
    write_atomic(paths[1], scenario_format())
    return paths
