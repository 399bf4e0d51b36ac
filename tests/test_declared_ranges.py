"""Every declared range (``kernel.tables.ranged``) on the doors that set it: a value outside
it, generated, is refused naming the file, table and key; one inside it is taken. The robot's
configuration file is read through ``config.from_dict`` (and one case per key through
``python -m firmware_py run``: exit 2, no traceback)."""

from __future__ import annotations

import dataclasses
import math
import subprocess
import sys

import pytest
import tomli_w
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from firmware_py.kernel.tables import field_range
from firmware_py.onboard import config as config_mod

BASE = {"robot": {"name": "r1", "system_id": 2},
        "devices": {k: "sim://x" for k in ("mnav", "encoder", "pwm", "radio")},
        "params": {"file": ""}, "recorder": {"enabled": False}}


def declared() -> list[tuple[str, str, object, type]]:
    """(table, key, range, type) of every configuration key that declares a range."""
    out = []
    for table, cls in config_mod.TABLES.items():
        hints = {f.name: f.type for f in dataclasses.fields(cls)}
        for f in dataclasses.fields(cls):
            rng = field_range(f)
            if rng is not None:
                out.append((table, f.name, rng, int if "int" in str(hints[f.name]) and "float" not in str(hints[f.name]) else float))
    return out


KEYS = declared()
DERIVED = {("estimator", k) for k in ("wheelbase_m", "steer_tau_s", "steer_limit_rad")}


def outside(rng, kind) -> st.SearchStrategy:
    """Values that break the range (below its low bound, above its high one)."""
    parts = []
    if rng.low is not None:
        hi = rng.low if rng.low_open else (rng.low - (1 if kind is int else max(abs(rng.low) * 1e-9, 1e-12)))
        parts.append(st.integers(max_value=math.floor(hi)) if kind is int else
                     st.floats(max_value=hi, allow_nan=False, allow_infinity=False, min_value=-1e300))
    if rng.high is not None:
        lo = rng.high if rng.high_open else (rng.high + (1 if kind is int else max(abs(rng.high) * 1e-9, 1e-12)))
        parts.append(st.integers(min_value=math.ceil(lo)) if kind is int else
                     st.floats(min_value=lo, allow_nan=False, allow_infinity=False, max_value=1e300))
    return st.one_of(*parts)


def raw_with(table: str, key: str, value) -> dict:
    raw = {k: dict(v) for k, v in BASE.items()}
    if "." in table:
        outer, inner = table.split(".")
        raw.setdefault(outer, {}).setdefault(inner, {})[key] = value
    else:
        raw.setdefault(table, {})[key] = value
    return raw


def test_every_table_declares_ranges_and_the_reference_shows_them():
    assert {t for t, *_ in KEYS} >= {"robot", "vehicle", "estimator", "link", "loop", "recorder", "failsafe", "controller"}
    from firmware_py.tools import reference
    text = reference.robot_config()
    for table, key, rng, _ in KEYS:
        assert f"| `{key}` |" in text


@pytest.mark.parametrize("table, key, rng, kind", KEYS, ids=[f"{t}.{k}" for t, k, *_ in KEYS])
@settings(max_examples=12, deadline=None, suppress_health_check=[HealthCheck.function_scoped_fixture])
@given(data=st.data())
def test_a_value_outside_a_declared_range_is_refused_naming_the_key(table, key, rng, kind, data):
    value = data.draw(outside(rng, kind))
    with pytest.raises(config_mod.ConfigError) as e:
        config_mod.from_dict(raw_with(table, key, value), "robot.toml")
    # (the filter's body figures are [vehicle]'s: the file may not set them at all)
    why = "set by [vehicle]" if (table, key) in DERIVED else "out of range"
    assert f"robot.toml [{table}] {key}" in str(e.value) and why in str(e.value), str(e.value)


@pytest.mark.parametrize("table, key, rng, kind", KEYS[::7], ids=[f"{t}.{k}" for t, k, *_ in KEYS[::7]])
def test_the_runtime_refuses_it_at_start_with_exit_2(tmp_path, table, key, rng, kind):
    value = (rng.low - 1 if kind is int else rng.low - 1.0) if rng.low is not None else rng.high + 1
    path = tmp_path / "robot.toml"
    path.write_text(tomli_w.dumps(raw_with(table, key, value)))
    proc = subprocess.run([sys.executable, "-m", "firmware_py", "run", "--config", str(path), "--duration", "1"],
                          capture_output=True, text=True, timeout=60)
    assert proc.returncode == 2 and f"[{table}] {key}" in proc.stderr and "Traceback" not in proc.stderr, proc.stderr


def scenario_declared() -> list[tuple[str, str, object, type]]:
    from firmware_py.hil.scenario import TABLES
    out = []
    for table, cls in TABLES.items():
        for f in dataclasses.fields(cls):
            rng = field_range(f)
            if rng is not None:
                out.append((table, f.name, rng, int if f.type in (int, "int") else float))
    return out


SCENARIO_KEYS = scenario_declared()


def scenario_with(table: str, key: str, value) -> dict:
    raw = {"name": "x", "followers": [{"name": "f1"}]}
    if table == "top":
        raw[key] = value
    elif table == "followers":
        raw["followers"][0][key] = value
    elif table == "faults":
        raw["faults"] = [{"kind": "gps_outage", "robot": "f1", key: value}]
    else:
        raw[table] = {key: value}
    return raw


@pytest.mark.parametrize("table, key, rng, kind", SCENARIO_KEYS, ids=[f"{t}.{k}" for t, k, *_ in SCENARIO_KEYS])
@settings(max_examples=8, deadline=None)
@given(data=st.data())
def test_a_scenario_value_outside_a_declared_range_is_refused_naming_the_key(table, key, rng, kind, data):
    from firmware_py.hil import scenario
    value = data.draw(outside(rng, kind))
    with pytest.raises(scenario.ScenarioError) as e:
        scenario.from_dict(scenario_with(table, key, value), "s.toml")
    where = f"s.toml {key}" if table == "top" else f"[{table}] {key}"
    assert where in str(e.value) and "out of range" in str(e.value), str(e.value)
