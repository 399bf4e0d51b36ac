"""The parameter registry, controller gains as parameters, and the MAVLink parameter protocol."""

import dataclasses
import importlib
import math
import os

import numpy as np
import pytest
from hypothesis import given, settings, strategies as st
from pymavlink.dialects.v20 import ardupilotmega as mavlink2

from firmware_py.onboard.link.params import ParamProtocol, from_wire
from firmware_py.controllers import PARAM_PREFIXES
from firmware_py.onboard.params import ParamError, ParamRegistry, ParamSpec, gains_from_params, gains_params

GAINS_CLASS = {"leader": "LeaderGains"}   # every other controller module calls it Gains


def default_gains(module: str):
    return getattr(importlib.import_module(f"controllers.{module}"), GAINS_CLASS.get(module, "Gains"))()


def small_registry() -> ParamRegistry:
    return ParamRegistry([
        ParamSpec("ALPHA", 1.0, 0.01, 100.0, description="a float"),
        ParamSpec("COUNT", 20, 1, 200, integer=True, live=False),
        ParamSpec("MODE", 0, 0, 1, integer=True),
        ParamSpec("X_BOUND", 0.0, -1.0, 12.8),   # 12.8 is no float32
    ])


def error_text(exc_info) -> str:
    return str(exc_info.value)


# --- registry -------------------------------------------------------------------------------

@pytest.mark.parametrize("name", ["lower", "1ABC", "A-B", "", "A" * 17, "_A", "AB C"])
def test_bad_names_are_refused(name):
    with pytest.raises(ParamError) as e:
        ParamRegistry([ParamSpec(name, 0.0, 0.0, 1.0)])
    assert repr(name) in error_text(e)


def test_sixteen_characters_is_the_limit():
    assert ParamRegistry([ParamSpec("A" * 16, 0.0, 0.0, 1.0)]).names() == ("A" * 16,)


@pytest.mark.parametrize("spec, reason", [
    (ParamSpec("P", 2.0, 0.0, 1.0), "outside range 0..1"),
    (ParamSpec("P", -1.0, 0.0, 1.0), "outside range"),
    (ParamSpec("P", math.nan, 0.0, 1.0), "finite"),
    (ParamSpec("P", 0.0, 0.0, math.inf), "finite"),
    (ParamSpec("P", 0.0, 0.0, 1e39), "float32"),
    (ParamSpec("P", 0.5, 0.0, 1.0, integer=True), "integer"),
])
def test_bad_declarations_name_the_parameter(spec, reason):
    with pytest.raises(ParamError) as e:
        ParamRegistry([spec])
    assert error_text(e).startswith("P: ") and reason in error_text(e)


def test_duplicate_names_are_refused():
    with pytest.raises(ParamError, match="^DUP: declared twice"):
        ParamRegistry([ParamSpec("DUP", 0.0, 0.0, 1.0), ParamSpec("DUP", 1.0, 0.0, 1.0)])


def test_lookups_in_declaration_order():
    r = small_registry()
    assert len(r) == 4 and list(r) == list(r.names()) == ["ALPHA", "COUNT", "MODE", "X_BOUND"]
    assert "MODE" in r and "NOPE" not in r
    assert r.index("MODE") == 2 and r.name_at(2) == "MODE"
    assert r.spec("ALPHA").description == "a float"
    assert r.values() == {"ALPHA": 1.0, "COUNT": 20.0, "MODE": 0.0, "X_BOUND": 0.0}
    for call in (lambda: r.get("NOPE"), lambda: r.spec("NOPE"), lambda: r.index("NOPE"), lambda: r.set("NOPE", 1)):
        with pytest.raises(ParamError, match="^NOPE: unknown parameter"):
            call()
    with pytest.raises(ParamError, match="index 4"):
        r.name_at(4)
    with pytest.raises(ParamError):
        r.name_at(-1)


@pytest.mark.parametrize("name, value, reason", [
    ("ALPHA", 100.5, "range 0.01..100"),
    ("ALPHA", 0.0, "range 0.01..100"),
    ("ALPHA", math.nan, "not finite"),
    ("ALPHA", math.inf, "not finite"),
    ("ALPHA", "1.0", "not a number"),
    ("MODE", True, "not a number"),
    ("COUNT", 2.5, "not an integer"),
    ("COUNT", 201, "range 1..200"),
])
def test_set_refusals_name_the_parameter_and_keep_the_value(name, value, reason):
    r = small_registry()
    before = r.values()
    with pytest.raises(ParamError) as e:
        r.set(name, value)
    assert error_text(e).startswith(f"{name} = {value!r} refused") and e.value.reason == reason
    assert r.values() == before and not r.dirty


def test_integer_parameters_round_within_a_millionth():
    r = small_registry()
    assert r.set("COUNT", 30.0000004) == 30.0 and r.get("COUNT") == 30.0
    assert r.set("COUNT", 7) == 7.0
    assert r.set("ALPHA", 2) == 2.0 and type(r.get("ALPHA")) is float


def test_subscribers_hear_each_change_once():
    r = small_registry()
    everything, modes = [], []
    r.subscribe(lambda n, v: everything.append((n, v)))
    r.subscribe(lambda n, v: modes.append((n, v)), prefix="MO")
    r.set("ALPHA", 2.0)
    r.set("ALPHA", 2.0)        # unchanged: no call
    r.set("MODE", 1)
    with pytest.raises(ParamError):
        r.set("MODE", 2)       # refused: no call
    assert everything == [("ALPHA", 2.0), ("MODE", 1.0)]
    assert modes == [("MODE", 1.0)]


@settings(max_examples=200, deadline=None)
@given(st.floats(0.01, 100.0))
def test_any_value_in_range_is_stored_exactly(value):
    r = small_registry()
    assert r.set("ALPHA", value) == value == r.get("ALPHA")


# --- overrides file ---------------------------------------------------------------------------

def test_save_and_load_round_trip(tmp_path):
    path = tmp_path / "params.toml"
    r = small_registry()
    r.set("ALPHA", 0.1 + 0.2)     # not a short decimal: repr keeps every bit
    r.set("COUNT", 42)
    r.set("MODE", 1)
    r.set("MODE", 0)              # back at its default: not written
    assert r.dirty
    r.save_overrides(path)
    assert not r.dirty
    text = path.read_text()
    assert text.startswith("#")
    assert [ln for ln in text.splitlines() if not ln.startswith("#")] == ["ALPHA = 0.30000000000000004", "COUNT = 42"]

    fresh = small_registry()
    heard = []
    fresh.subscribe(lambda n, v: heard.append(n))
    assert fresh.load_overrides(path) == ["ALPHA", "COUNT"]
    assert fresh.values() == r.values()
    assert heard == ["ALPHA", "COUNT"] and not fresh.dirty
    assert sorted(os.listdir(tmp_path)) == ["params.toml"]


def test_missing_overrides_file_is_no_overrides(tmp_path):
    assert small_registry().load_overrides(tmp_path / "none.toml") == []


@pytest.mark.parametrize("content, key", [
    ("ALPHA = 2.0\nALPHX = 1.0\n", "ALPHX"),
    ("ALPHA = 2.0\nCOUNT = 1000\n", "COUNT"),
    ("ALPHA = 2.0\nMODE = 'on'\n", "MODE"),
    ("ALPHA = 2.0\nMODE = true\n", "MODE"),
    ("ALPHA = 2.0\n[COUNT]\nx = 1\n", "COUNT"),
])
def test_bad_overrides_name_file_and_key_and_change_nothing(tmp_path, content, key):
    path = tmp_path / "bad.toml"
    path.write_text(content)
    r = small_registry()
    with pytest.raises(ParamError) as e:
        r.load_overrides(path)
    assert error_text(e).startswith(f"{path}: {key}")
    assert r.values() == small_registry().values()


def test_overrides_that_are_not_toml_name_the_file(tmp_path):
    path = tmp_path / "bad.toml"
    path.write_text("ALPHA = = 2\n")
    with pytest.raises(ParamError, match="not a TOML file") as e:
        small_registry().load_overrides(path)
    assert str(path) in error_text(e)


@pytest.mark.parametrize("failing", ["replace", "fsync"])
def test_a_failed_save_leaves_the_previous_file_intact(tmp_path, monkeypatch, failing):
    path = tmp_path / "params.toml"
    r = small_registry()
    r.set("ALPHA", 3.0)
    r.save_overrides(path)
    before = path.read_bytes()

    def boom(*args):
        raise OSError("disk gone")
    monkeypatch.setattr(os, failing, boom)
    r.set("ALPHA", 4.0)
    with pytest.raises(OSError, match="disk gone"):
        r.save_overrides(path)
    assert path.read_bytes() == before
    assert os.listdir(tmp_path) == ["params.toml"]   # no temporary file left behind
    assert r.dirty                                   # the change is still unsaved


# --- controller gains -------------------------------------------------------------------------

def leaves(value, path=""):
    """{path: scalar} of a (nested) Gains instance, tuples element by element."""
    if dataclasses.is_dataclass(value):
        out = {}
        for f in dataclasses.fields(value):
            out.update(leaves(getattr(value, f.name), f"{path}{f.name}."))
        return out
    if isinstance(value, tuple):
        return {f"{path[:-1]}[{i}]": v for i, v in enumerate(value)}
    return {path[:-1]: value}


def another_value(spec: ParamSpec) -> float:
    if spec.integer:
        return spec.default + 1 if spec.default + 1 <= spec.max else spec.default - 1
    return spec.default * 2 if spec.default * 2 <= spec.max and spec.default != 0 else spec.max


@pytest.mark.parametrize("module", sorted(PARAM_PREFIXES))
def test_every_controller_maps_to_parameters(module):
    gains = default_gains(module)
    prefix = PARAM_PREFIXES[module]
    specs = gains_params(prefix, gains)
    names = [s.name for s in specs]
    assert all(len(n) <= 16 and n.startswith(prefix) for n in names)
    assert len(set(names)) == len(names)
    assert len(specs) == len(leaves(gains))   # one parameter per scalar
    registry = ParamRegistry(specs)           # names, ranges and defaults are valid
    assert gains_from_params(registry, prefix, gains) == gains

    default_leaves = leaves(gains)
    for spec in specs:                        # each parameter moves exactly its own field
        r = ParamRegistry(specs)
        r.set(spec.name, another_value(spec))
        changed = [p for p, v in leaves(gains_from_params(r, prefix, gains)).items() if v != default_leaves[p]]
        assert changed == [spec.description.split(":")[0].split(" (")[0]], spec.name


def test_the_mapping_of_each_kind_of_field():
    from firmware_py.controllers import backstepping_nn, offset_p, sdre, sdre_nn
    g = sdre.Gains()
    specs = {s.name: s for s in gains_params("SDRE_", g)}
    assert specs["SDRE_ALPHA"] == ParamSpec("SDRE_ALPHA", 1.0, 0.0, 100.0, description="alpha")
    # the range is the class default's, whatever value a file gave the gain
    assert \
        {s.name: (s.default, s.min, s.max) for s in gains_params("SDRE_", dataclasses.replace(g, alpha=50.0))}[
            "SDRE_ALPHA"] == (50.0, 0.0, 100.0)
    assert specs["SDRE_A46"] == ParamSpec("SDRE_A46", 0.0, 0.0, 1.0, description="a46: 0=corrected, 1=printed",
                                          integer=True)
    assert (specs["SDRE_Q_DIAG0"].min, specs["SDRE_Q_DIAG0"].max) == (0.0, 140000.0)
    from firmware_py.controllers import lyapunov_nn        # a gain that declares its own range
    lyap = {x.name: x for x in gains_params("LYNN_", lyapunov_nn.Gains())}
    assert (lyap["LYNN_NN_K_NEW1"].min, lyap["LYNN_NN_K_NEW1"].max) == (0.0, 1000.0)
    assert specs["SDRE_LAMBDA"].description == "lambda_per_s"
    r = ParamRegistry(specs.values())
    r.set("SDRE_A46", 1)
    r.set("SDRE_Q_DIAG2", 950.0)
    assert gains_from_params(r, "SDRE_", g) == dataclasses.replace(
        g, a46="printed", q_diag=(1400.0, 900.0, 950.0, 900.0, 1.0, 1.0))

    b = {s.name: s for s in gains_params("BSNN_", backstepping_nn.Gains())}
    assert b["BSNN_NN_NEURONS"].integer and not b["BSNN_NN_NEURONS"].live
    assert (b["BSNN_NN_NEURONS"].min, b["BSNN_NN_NEURONS"].max) == (1.0, 200.0)
    assert b["BSNN_NN_DISC"].description.endswith("0=normalised, 1=euler")

    s = {x.name: x for x in gains_params("SDNN_", sdre_nn.Gains())}
    assert s["SDNN_EXTRA_CTRL"] == ParamSpec("SDNN_EXTRA_CTRL", 1.0, 0.0, 1.0,
                                             description="extra_control: 0=false, 1=true", integer=True)
    r = ParamRegistry(s.values())
    r.set("SDNN_EXTRA_CTRL", 0)
    r.set("SDNN_NN_NEURONS", 30)
    rebuilt = gains_from_params(r, "SDNN_", sdre_nn.Gains())
    assert rebuilt.extra_control is False and rebuilt.nn_neurons == 30 and type(rebuilt.nn_neurons) is int

    o = offset_p.Gains()
    r = ParamRegistry(gains_params("OFFP_", o))
    r.set("OFFP_TRK_SPD_I", 1.5)
    rebuilt = gains_from_params(r, "OFFP_", o)
    assert rebuilt.tracker == dataclasses.replace(o.tracker, speed_i_per_s2=1.5)
    assert r.spec("OFFP_TRK_SPD_I").description == "tracker.speed_i_per_s2"


def test_negative_and_zero_defaults_get_ranges_of_their_sign():
    @dataclasses.dataclass(frozen=True)
    class G:
        bias: float = -2.0
        offset: float = 0.0
    specs = {s.name: s for s in gains_params("T_", G())}
    assert (specs["T_BIAS"].min, specs["T_BIAS"].max) == (-200.0, 0.0)
    assert (specs["T_OFFSET"].min, specs["T_OFFSET"].max) == (0.0, 1.0)


def test_a_gain_name_too_long_for_mavlink_fails_at_build_time():
    @dataclasses.dataclass(frozen=True)
    class G:
        a_rather_long_gain_name: float = 1.0
    with pytest.raises(ParamError, match="longer than 16 characters"):
        gains_params("SDRE_", G())


# --- MAVLink protocol -------------------------------------------------------------------------

SYS = 7


def protocol(persist=None, registry=None) -> ParamProtocol:
    return ParamProtocol(registry or small_registry(), system_id=SYS, persist=persist)


def request_list(target_system=SYS, target_component=1):
    return mavlink2.MAVLink_param_request_list_message(target_system, target_component)


def read(name=b"", index=-1, target_system=SYS):
    return mavlink2.MAVLink_param_request_read_message(target_system, 1, name, index)


def set_msg(name: bytes, value: float, target_system=SYS, target_component=1):
    return mavlink2.MAVLink_param_set_message(target_system, target_component, name, value,
                                              mavlink2.MAV_PARAM_TYPE_REAL32)


def over_the_air(messages):
    """Pack with one MAVLink endpoint, parse with another: what the other side sees."""
    sender = mavlink2.MAVLink(None, srcSystem=2, srcComponent=1)
    receiver = mavlink2.MAVLink(None)
    parsed = receiver.parse_buffer(b"".join(m.pack(sender) for m in messages)) or []
    assert len(parsed) == len(messages)
    return parsed


def values_of(messages):
    return [(m.param_id, m.param_value, m.param_index) for m in messages]


def test_a_list_request_streams_every_parameter_in_chunks():
    p = protocol()
    assert p.pending(10) == []                       # no stream yet
    assert p.handle(request_list()) == []
    first, second, third = p.pending(3), p.pending(3), p.pending(3)
    assert (len(first), len(second), third) == (3, 1, [])
    sent = over_the_air(first + second)
    assert [m.param_id for m in sent] == ["ALPHA", "COUNT", "MODE", "X_BOUND"]
    assert [m.param_index for m in sent] == [0, 1, 2, 3]
    assert {m.param_count for m in sent} == {4}
    assert [m.param_type for m in sent] == [mavlink2.MAV_PARAM_TYPE_REAL32, mavlink2.MAV_PARAM_TYPE_INT32,
                                           mavlink2.MAV_PARAM_TYPE_INT32, mavlink2.MAV_PARAM_TYPE_REAL32]
    assert [m.param_value for m in sent] == [1.0, 20.0, 0.0, 0.0]
    assert all(m.get_srcSystem() == 2 for m in sent)
    assert p.counters.list_requests == 1


def test_a_second_list_request_restarts_the_stream():
    p = protocol()
    p.handle(request_list())
    p.pending(3)
    p.handle(request_list(target_system=0, target_component=0))   # broadcast
    assert [m.param_index for m in p.pending(10)] == [0, 1, 2, 3]
    assert p.counters.list_requests == 2


@pytest.mark.parametrize("msg", [
    request_list(target_system=SYS + 1),
    request_list(target_component=5),
    read(b"ALPHA", target_system=SYS + 1),
    read(b"ALPHA", target_system=0),
    set_msg(b"ALPHA", 2.0, target_system=SYS + 1),
    set_msg(b"ALPHA", 2.0, target_component=5),
    mavlink2.MAVLink_heartbeat_message(6, 8, 0, 0, 0, 3),
])
def test_messages_for_someone_else_are_ignored(msg):
    p = protocol()
    assert p.handle(msg) == [] and p.pending(10) == []
    assert p.registry.get("ALPHA") == 1.0
    assert p.counters.as_dict() == dict.fromkeys(p.counters.as_dict(), 0)


def test_read_by_name_and_by_index():
    p = protocol()
    p.registry.set("ALPHA", 2.5)
    by_name = p.handle(read(b"ALPHA"))
    by_index = p.handle(read(b"", index=2))
    by_padded = read()
    by_padded.param_id = b"COUNT\0\0\0\0\0\0\0\0\0\0\0"     # raw bytes, as a link may hand them over
    assert values_of(over_the_air(by_name + by_index + p.handle(by_padded))) == [
        ("ALPHA", 2.5, 0), ("MODE", 0.0, 2), ("COUNT", 20.0, 1)]
    assert p.counters.read_requests == 3 and p.counters.unknown_names == 0


def test_reads_of_unknown_parameters_get_no_answer():
    p = protocol()
    assert p.handle(read(b"NOPE")) == [] and p.handle(read(index=4)) == []
    assert p.counters.read_requests == 2 and p.counters.unknown_names == 2


def test_an_accepted_set_is_persisted_and_echoed(tmp_path):
    path = tmp_path / "params.toml"
    registry = small_registry()
    calls = []

    def persist():
        calls.append(1)
        registry.save_overrides(path)
    p = protocol(persist, registry)
    reply = over_the_air(p.handle(set_msg(b"ALPHA", 0.3)))
    assert values_of(reply) == [("ALPHA", float(np.float32(0.3)), 0)]
    assert reply[0].param_count == 4
    assert registry.get("ALPHA") == 0.3                  # what was typed, not 0.30000001192092896
    assert calls == [1] and "ALPHA = 0.3" in path.read_text()
    p.handle(set_msg(b"ALPHA", float(np.float32(0.3))))  # the value written back: nothing to save
    assert calls == [1]
    assert p.counters.sets_accepted == 2 and p.counters.sets_rejected == 0


def test_a_refused_set_echoes_the_old_value_and_says_why():
    calls = []
    p = protocol(lambda: calls.append(1), ParamRegistry(gains_params("SDRE_", default_gains("sdre"))))
    reply = over_the_air(p.handle(set_msg(b"SDRE_ALPHA", 1000.0)))
    assert [m.get_type() for m in reply] == ["PARAM_VALUE", "STATUSTEXT"]
    assert (reply[0].param_id, reply[0].param_value) == ("SDRE_ALPHA", 1.0)
    assert reply[1].severity == mavlink2.MAV_SEVERITY_WARNING
    assert reply[1].text == "PARAM_SET SDRE_ALPHA refused: range 0..100"
    assert calls == [] and p.registry.get("SDRE_ALPHA") == 1.0
    assert p.counters.sets_rejected == 1 and p.counters.sets_accepted == 0


def test_a_set_of_an_unknown_name_gets_only_a_statustext():
    p = protocol(lambda: pytest.fail("nothing to persist"))
    reply = over_the_air(p.handle(set_msg(b"NOPE_THIS_IS_16C", 1.0)))
    assert [m.get_type() for m in reply] == ["STATUSTEXT"]
    assert reply[0].text == "PARAM_SET NOPE_THIS_IS_16C refused: unknown"
    assert p.counters.unknown_names == 1 and p.counters.sets_rejected == 1


def test_statustext_fits_in_fifty_characters():
    registry = ParamRegistry([ParamSpec("SIXTEEN_CHARS_AB", 1.0, 0.123456, 123456.0)])
    _, text = over_the_air(protocol(registry=registry).handle(set_msg(b"SIXTEEN_CHARS_AB", 1e-3)))
    assert text.text == "PARAM_SET SIXTEEN_CHARS_AB refused: range 0.123456"   # 50: cut, not lost


def test_a_set_of_a_parameter_that_is_not_live_warns_it_waits_for_the_restart():
    p = protocol()
    reply = over_the_air(p.handle(set_msg(b"COUNT", 30.0)))
    assert values_of(reply[:1]) == [("COUNT", 30.0, 1)] and reply[0].param_type == mavlink2.MAV_PARAM_TYPE_INT32
    assert reply[1].severity == mavlink2.MAV_SEVERITY_NOTICE
    assert reply[1].text == "COUNT takes effect at restart"
    assert p.handle(set_msg(b"COUNT", 30.5))[1].text == "PARAM_SET COUNT refused: not an integer"


def test_a_failed_persist_is_reported_not_raised():
    def persist():
        raise OSError(28, "No space left on device")
    p = protocol(persist)
    reply = over_the_air(p.handle(set_msg(b"ALPHA", 2.0)))
    assert [m.get_type() for m in reply] == ["PARAM_VALUE", "STATUSTEXT"]
    assert reply[1].text == "ALPHA set, not saved: No space left on device"
    assert p.registry.get("ALPHA") == 2.0 and p.counters.persist_failures == 1


def test_a_bound_that_is_no_float32_can_be_set():
    p = protocol()
    assert float(np.float32(12.8)) > 12.8
    p.handle(set_msg(b"X_BOUND", 12.8))
    assert p.registry.get("X_BOUND") == 12.8


@settings(max_examples=300, deadline=None)
@given(st.data())
def test_any_value_in_range_set_over_the_air_reads_back_within_float32(data):
    registry = ParamRegistry(gains_params("LYAP_", default_gains("lyapunov_nn")))
    name = data.draw(st.sampled_from([n for n in registry if not registry.spec(n).integer]))
    spec = registry.spec(name)
    value = data.draw(st.floats(spec.min, spec.max))
    p = protocol(registry=registry)
    p.handle(over_the_air([set_msg(name.encode(), value)])[0])   # the float32 the client sent
    assert np.float32(registry.get(name)) == np.float32(value)
    assert spec.min <= registry.get(name) <= spec.max
    p.handle(request_list())
    echoed = [m for m in over_the_air(p.pending(len(registry))) if m.param_id == name]
    assert [m.param_value for m in echoed] == [float(np.float32(value))]


@given(st.floats(allow_nan=False, width=32), st.floats(-10.0, 10.0))
def test_the_stored_value_of_a_wire_value_rounds_back_to_it(wire, current):
    spec = ParamSpec("P", 0.0, -10.0, 10.0)
    assert np.float32(from_wire(wire, spec, current)) == np.float32(wire)
