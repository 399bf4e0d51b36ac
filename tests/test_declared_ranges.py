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
    elif table == "fleet":
        raw[table] = {key: [value, value]}
    elif table == "followers":
        raw["followers"][0][key] = value
    elif table == "faults":
        kind = {"loss_fraction": "radio_loss", "latency_s": "latency_spike", "rate_hz": "leader_spoof",
                "jitter_s": "tick_jitter"}.get(key, "loop_stall")          # a kind the key applies to
        raw["faults"] = [{"kind": kind, "target": "f1", "start_s": 1.0, key: value}]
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
    where = {"top": f"s.toml {key}", "followers": f"[[followers]] 'f1' {key}",
             "faults": f"[[faults]] #1 {key}"}.get(table, f"[{table}] {key}")
    assert where in str(e.value) and "out of range" in str(e.value), str(e.value)


def test_a_fleet_range_outside_its_declared_range_is_refused_naming_the_key():
    from firmware_py.hil import scenario
    from firmware_py.hil.world.bodies import FleetSpread
    for f in dataclasses.fields(FleetSpread):
        rng = field_range(f)
        bad = rng.low - 1.0 if rng.low is not None else rng.high + 1.0
        with pytest.raises(scenario.ScenarioError, match=rf"s.toml \[fleet\] {f.name} = .*out of range"):
            scenario.from_dict({"name": "x", "followers": [{"name": "f1"}], "fleet": {f.name: [bad, bad]}}, "s.toml")


# -- the rules that tie keys together: one case that breaks each declared rule -----------------

def _all_rules() -> set[tuple[str, str]]:
    """(class, rule text) of every rule a configuration or scenario table declares (nested too)."""
    from firmware_py.hil.scenario import TABLES as SCENARIO_TABLES
    from firmware_py.kernel.tables import rules
    seen, out = set(), set()

    def walk(cls):
        if cls in seen or not dataclasses.is_dataclass(cls):
            return
        seen.add(cls)
        out.update((cls.__name__, r.text) for r in rules(cls))
        for f in dataclasses.fields(cls):
            if isinstance(f.default, object) and dataclasses.is_dataclass(f.default):
                walk(type(f.default))
        for base in cls.__mro__[1:]:
            walk(base)

    for cls in [*config_mod.TABLES.values(), *SCENARIO_TABLES.values()]:
        walk(cls)
    return out


FAULT = {"kind": "loop_stall", "start_s": 10.0, "target": "f1"}
RULE_CASES = [   # (door, the document, the key the error names, the class and text of the rule it breaks)
    ("config", {"failsafe": {"leader_stale_s": 5.0, "leader_timeout_s": 2.0}}, "[failsafe] leader_timeout_s = 2.0"),
    ("config", {"leader": {"trajectory": "waypoints"}}, "[leader] waypoints = ()"),
    ("config", {"link": {"telemetry_budget_bytes_per_s": 100.0}}, "[link] telemetry_budget_bytes_per_s = 100.0"),
    ("scenario", {"leader": {"trajectory": "waypoints"}}, "[leader] waypoints = ()"),
    ("scenario", {"fleet": {"mass_scale": [1.2, 0.9]}}, "[fleet] mass_scale = (1.2, 0.9)"),
    ("scenario", {"fleet": {"actuation_delay_s": [0.01]}}, "[fleet] actuation_delay_s = (0.01,)"),
    ("scenario", {"faults": [{"kind": "latency_spike", "start_s": 1.0, "latency_s": 0.0}]}, "latency_s = 0.0"),
    ("scenario", {"faults": [{"kind": "tick_jitter", "start_s": 1.0, "jitter_s": 0.0}]}, "jitter_s = 0.0"),
    ("scenario", {"faults": [{"kind": "sensor_latency", "start_s": 1.0, "latency_s": 0.0}]}, "latency_s = 0.0"),
    ("scenario", {"faults": [{**FAULT, "period_s": 0.5}]}, "period_s = 0.5"),
    ("scenario", {"faults": [{**FAULT, "until_s": 20.0}]}, "until_s = 20.0"),
    ("scenario", {"faults": [{**FAULT, "period_s": 2.0, "until_s": 5.0}]}, "until_s = 5.0"),
]


def _refusal(door: str, doc: dict) -> str:
    from firmware_py.hil import scenario
    if door == "config":
        raw = {k: dict(v) for k, v in BASE.items()}
        raw.update(doc)
        with pytest.raises(config_mod.ConfigError) as e:
            config_mod.from_dict(raw, "robot.toml")
    else:
        with pytest.raises(scenario.ScenarioError) as e:
            scenario.from_dict({"name": "x", "followers": [{"name": "f1"}], **doc}, "s.toml")
    return str(e.value)


def test_every_declared_rule_is_enforced_naming_the_key_and_its_value():
    texts = {text for _, text in _all_rules()}
    broken = set()
    for door, doc, where in RULE_CASES:
        message = _refusal(door, doc)
        assert where in message, (doc, message)
        hit = [t for t in texts if t in message]
        assert len(hit) == 1, (doc, message)
        broken |= set(hit)
    assert broken == texts, texts - broken          # a new rule needs its case here


def test_the_references_list_every_rule_under_its_table():
    from firmware_py.tools import reference
    text = reference.robot_config() + reference.scenario_format()
    for _, rule in _all_rules():
        assert rule in text, rule


# -- gains: the parameter table's range on the files' doors -----------------------------------

def _scalar_gains() -> list[tuple[str, str, float]]:
    """(controller, gain, the top of its declared range) of every float gain at a table's top level."""
    from firmware_py.controllers import FORMATION_CONTROLLERS
    from firmware_py.onboard.params import gains_params
    out = []
    for name, module in FORMATION_CONTROLLERS.items():
        hints = {f.name: f.type for f in dataclasses.fields(module.Gains)}
        for spec in gains_params("X_", module.Gains()):
            key = spec.description.split(":")[0].split(" (")[0]
            if hints.get(key) in (float, "float"):
                out.append((name, key, spec.max))
    return out


GAINS = _scalar_gains()


@pytest.mark.parametrize("controller, key, top", GAINS[::3], ids=[f"{c}.{k}" for c, k, _ in GAINS[::3]])
@settings(max_examples=4, deadline=None)
@given(excess=st.floats(min_value=1e-6, max_value=1e6, allow_nan=False))
def test_a_gain_above_its_declared_range_is_refused_by_the_config_and_the_scenario(controller, key, top, excess):
    from firmware_py.hil import scenario
    value = top * (1.0 + excess) + excess
    raw = {k: dict(v) for k, v in BASE.items()}
    raw["controller"] = {"name": controller, "gains": {key: value}}
    with pytest.raises(config_mod.ConfigError, match=rf"robot.toml \[controller.gains\] {key} = .*out of range"):
        config_mod.from_dict(raw, "robot.toml")
    with pytest.raises(scenario.ScenarioError, match=rf"\[followers.gains\] {key} = .*out of range"):
        scenario.from_dict({"name": "x", "followers": [{"name": "f1", "controller": controller,
                                                         "gains": {key: value}}]}, "s.toml")


def test_the_tuners_search_spaces_lie_inside_the_declared_ranges():
    from firmware_py.controllers import FORMATION_CONTROLLERS
    from firmware_py.hil.studies.tune import SPACES
    from firmware_py.onboard.params import gains_params
    for controller, space in SPACES.items():
        specs = {s.description.split(":")[0].split(" (")[0]: s for s in gains_params("X_", FORMATION_CONTROLLERS[controller].Gains())}
        for p in space:
            assert specs[p.name].min <= p.lo and p.hi <= specs[p.name].max, (controller, p, specs[p.name])


def test_a_gain_the_law_cannot_run_with_is_refused_over_mavlink_with_the_rule_and_the_value_in_force():
    """PARAM_SET of a gain inside its range that the law refuses on this robot (backstepping's
    K4 must exceed 1/tau_s): PARAM_VALUE of the value in force and a STATUSTEXT of the rule."""
    import numpy as np
    from firmware_py.controllers import PARAM_PREFIXES
    from firmware_py.controllers.vehicle import VehicleModel
    from firmware_py.drivers.radio.mavlink import MAV, MavCodec
    from firmware_py.hil.world.radio import RadioNetwork, RadioSpec
    from firmware_py.kernel.messages import VehicleState
    from firmware_py.onboard.robot import Robot, RobotSpec
    net = RadioNetwork(RadioSpec(), np.random.default_rng(0))
    robot = Robot(RobotSpec("f1", 2, "follower", VehicleModel(), follows_system_id=1, controller="backstepping_nn"),
                  {"radio": net.port("f1")})
    gcs, codec = net.port("gcs"), MavCodec(255, 190)
    name = PARAM_PREFIXES["backstepping_nn"] + "K4"
    before = robot.params.get(name)
    assert robot.params.spec(name).min <= 1.0 <= robot.params.spec(name).max        # inside its range
    gcs.write(codec.encode(MAV.MAVLink_param_set_message(2, 1, name.encode(), 1.0, MAV.MAV_PARAM_TYPE_REAL32)))
    net.advance(0)
    robot.observe(VehicleState(0, 0.0, 0.0, 0.0, 1.0, 0.0, 0.0))
    robot.receive(0, 0)
    robot.control(0)
    robot.report(0, 0)
    net.advance(50_000)
    heard = codec.feed(gcs.read())
    values = [m.param_value for m in heard if m.get_type() == "PARAM_VALUE" and m.param_id == name]
    texts = [m.text for m in heard if m.get_type() == "STATUSTEXT"]
    assert values == [before] and robot.params.get(name) == before and robot._follower_params.gains.k4 == before
    assert any(t.startswith(f"PARAM_SET {name} refused: k4 = 1.0 must exceed") for t in texts), texts


# -- whatever it is given, the robot never commands a NaN or an unbounded actuator value -------

ANY_FLOAT = st.one_of(st.floats(allow_nan=True, allow_infinity=True),
                      st.floats(min_value=-1e3, max_value=1e3, allow_nan=False))


@pytest.mark.parametrize("controller", ["backstepping_nn", "sdre", "sdre_nn", "lyapunov_nn", "offset_p", "mpc"])
@settings(max_examples=15, deadline=None)
@given(states=st.lists(st.tuples(*(ANY_FLOAT,) * 6), min_size=1, max_size=4),
       leaders=st.lists(st.tuples(*(ANY_FLOAT,) * 6), min_size=1, max_size=4))
def test_the_robot_commands_finite_bounded_values_and_pulses_whatever_it_observes(controller, states, leaders):
    """Own states and followed-robot states of any float (NaN, infinities, 1e308) through the
    robot core and the PWM map: every command finite and within the body's limits, every
    pulse within the channel's calibration."""
    from firmware_py.controllers.vehicle import VehicleModel
    from firmware_py.drivers.pwm.actuator import ActuatorMap, ChannelCalibration
    from firmware_py.kernel.messages import LeaderState, VehicleState
    from firmware_py.onboard.robot import Robot, RobotSpec
    model = VehicleModel()
    robot = Robot(RobotSpec("f1", 2, "follower", model, follows_system_id=1, controller=controller, start_armed=True))
    drive, steer = ChannelCalibration(0, 1500.0, 1000.0, 2000.0, 1, 25.0), ChannelCalibration(1, 1500.0, 1100.0, 1900.0, 1, 0.0)
    amap = ActuatorMap.for_vehicle(model, drive, steer)
    for i, (own, lead) in enumerate(zip(states * 2, leaders * 2)):
        t_us = 20_000 * (i + 1)
        robot.hear_direct(LeaderState(t_us, *lead))
        robot.observe(VehicleState(t_us, *own))
        command = robot.control(t_us)
        assert math.isfinite(command.tau_drive_n_m) and math.isfinite(command.steer_cmd_rad), command
        assert abs(command.tau_drive_n_m) <= model.drive_torque_limit_n_m, command
        assert abs(command.steer_cmd_rad) <= model.steer_limit_rad, command
        for channel, width in amap.to_pulses(command).pulses_us:
            cal = drive if channel == drive.channel else steer
            assert math.isfinite(width) and cal.min_us <= width <= cal.max_us, (channel, width)


@pytest.mark.parametrize("separation_m, bearing_deg", [(0.2, 30.0), (150.0, 30.0), (5.0, 190.0), (math.nan, 0.0)])
def test_a_formation_command_outside_the_setpoints_range_is_denied_and_changes_nothing(separation_m, bearing_deg):
    """MAV_CMD_USER_1 over MAVLink meets FORM_SEP_M's and FORM_BEAR_DEG's ranges: DENIED, a
    STATUSTEXT that says why, the setpoint as it was."""
    import numpy as np
    from firmware_py.controllers.vehicle import VehicleModel
    from firmware_py.drivers.radio.mavlink import MAV, MavCodec
    from firmware_py.hil.world.radio import RadioNetwork, RadioSpec
    from firmware_py.onboard.link.commands import CMD_SET_FORMATION
    from firmware_py.onboard.robot import Robot, RobotSpec
    net = RadioNetwork(RadioSpec(), np.random.default_rng(0))
    robot = Robot(RobotSpec("f1", 2, "follower", VehicleModel(), follows_system_id=1), {"radio": net.port("f1")})
    gcs, codec = net.port("gcs"), MavCodec(255, 190)
    before = robot.params.get("FORM_SEP_M"), robot.params.get("FORM_BEAR_DEG")
    gcs.write(codec.encode(MAV.MAVLink_command_long_message(2, 1, CMD_SET_FORMATION, 0, separation_m, bearing_deg,
                                                            0, 0, 0, 0, 0)))
    net.advance(0)
    robot.receive(0, 0)
    robot.report(0, 0)
    net.advance(50_000)
    heard = codec.feed(gcs.read())
    assert [m.result for m in heard if m.get_type() == "COMMAND_ACK"] == [MAV.MAV_RESULT_DENIED]
    assert any("out of range" in m.text for m in heard if m.get_type() == "STATUSTEXT"), heard
    assert (robot.params.get("FORM_SEP_M"), robot.params.get("FORM_BEAR_DEG")) == before


# -- the MAVLink, --param and gcs doors: every parameter, generated values outside its range ---

def _robot_params():
    from firmware_py.controllers.vehicle import VehicleModel
    from firmware_py.onboard.robot import Robot, RobotSpec
    return Robot(RobotSpec("f1", 2, "follower", VehicleModel(), follows_system_id=1)).params


PARAM_NAMES = list(_robot_params().names())


@settings(max_examples=200, deadline=None)
@given(data=st.data())
def test_a_parameter_outside_its_range_is_refused_over_mavlink_and_on_replays_param(data):
    """PARAM_SET of any of the robot's parameters (its own registry, with the robot's rules)
    at a value outside its declared range: PARAM_VALUE of the value in force and a STATUSTEXT
    naming the parameter, nothing stored; the registry ``replay --param`` sets refuses the same
    value naming it."""
    from pymavlink.dialects.v20 import ardupilotmega as mav2
    from firmware_py.onboard.link.params import ParamProtocol
    from firmware_py.onboard.params import ParamError
    params = _robot_params()
    name = data.draw(st.sampled_from(PARAM_NAMES))
    spec = params.spec(name)
    value = data.draw(st.one_of(st.floats(max_value=spec.min - max(1.0, abs(spec.min) * 1e-3), min_value=-3e38),
                                st.floats(min_value=spec.max + max(1.0, abs(spec.max) * 1e-3), max_value=3e38)))
    before = params.get(name)
    reply = ParamProtocol(params, system_id=2).handle(
        mav2.MAVLink_param_set_message(2, 1, name.encode(), value, mav2.MAV_PARAM_TYPE_REAL32))
    assert [m.get_type() for m in reply] == ["PARAM_VALUE", "STATUSTEXT"], reply
    assert reply[0].param_value == pytest.approx(before, rel=1e-6, abs=1e-30) and params.get(name) == before
    assert reply[1].text.startswith(f"PARAM_SET {name} refused"[:50]), reply[1].text
    with pytest.raises(ParamError, match=name):
        params.set(name, value)


@settings(max_examples=50, deadline=None)
@given(separation=st.floats(allow_nan=True), bearing=st.floats(allow_nan=True))
def test_gcs_formation_outside_the_setpoints_range_is_refused_naming_it(separation, bearing):
    from firmware_py.kernel.messages import FormationSetpoint
    from firmware_py.tools.basestation import actions
    (s_lo, s_hi), (b_lo, b_hi) = FormationSetpoint.SEPARATION_RANGE_M, FormationSetpoint.BEARING_RANGE_DEG
    text = f"2:{separation!r},{bearing!r}"
    if s_lo <= separation <= s_hi and b_lo <= bearing <= b_hi:
        assert actions.parse_action("--formation", text).params[:2] == (separation, bearing)
        return
    with pytest.raises(actions.ActionSyntaxError, match=r"--formation"):
        actions.parse_action("--formation", text)
