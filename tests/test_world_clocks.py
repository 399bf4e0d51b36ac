"""Each robot's own monotonic clock in the one-process full-stack HIL (``[world]``
``clock_offset_s``, ``clock_drift_ppm``): the clock's arithmetic, the runtimes ticking at
their own local deadlines, the encoder stamping on the reader's clock, the defaults being
the one shared clock, and the refusal where the clocks do not act."""

import dataclasses
import math
import struct
import tomllib
from pathlib import Path

import numpy as np
import pytest

from firmware_py.drivers.encoder.evdev import EV_REL, EVENT_FORMAT, InputEvent
from firmware_py.kernel.clock import SimClock
from firmware_py.hil import scenario
from firmware_py.hil.run import fullstack, sim
from firmware_py.hil.world.clocks import RobotClock, robot_clocks
from firmware_py.hil.world.devices import EncoderDevice

SCENARIOS = Path(__file__).resolve().parents[1] / "hil" / "scenarios"


def fullstack_scenario(duration_s: float, world: dict | None = None, **changes) -> scenario.Scenario:
    raw = tomllib.loads((SCENARIOS / "thesis-fullstack.toml").read_text())
    raw.update(duration_s=duration_s, **changes)
    raw.pop("world", None)                       # the one shared clock unless ``world`` says
    if world is not None:
        raw["world"] = world
    return scenario.from_dict(raw, "thesis-fullstack (clocks)")


def decode_events(data: bytes) -> list[InputEvent]:
    return [InputEvent(*fields) for fields in struct.iter_unpack(EVENT_FORMAT, data)]


# -- the clock --------------------------------------------------------------------------------

def test_robot_clock_is_offset_plus_drifted_world_time():
    world = SimClock(0)
    clock = RobotClock(world, offset_us=5_000_000, drift_ppm=100.0)
    assert clock.now_us() == 5_000_000
    world.set_us(10_000_000)
    assert clock.now_us() == 5_000_000 + 10_000_000 + 1_000          # 100 ppm of 10 s
    slow = RobotClock(world, offset_us=0, drift_ppm=-50.0)
    assert slow.now_us() == 10_000_000 - 500
    assert RobotClock(world).now_us() == world.now_us()                 # no offset, no drift: world time


def test_robot_clock_is_monotonic_and_its_inverse_is_the_first_world_time_reaching_it():
    world = SimClock(0)
    for offset_us, drift_ppm in ((0, 0.0), (1_234_567, 37.5), (3, -999.0), (0, 2000.0), (42, -250_000.0)):
        clock = RobotClock(world, offset_us, drift_ppm)
        ws = np.concatenate([np.arange(0, 5000), np.arange(10**9, 10**9 + 5000)])
        local = np.array([clock.local_us(int(w)) for w in ws])
        assert np.all(np.diff(local[:5000]) >= 0) and np.all(np.diff(local[5000:]) >= 0)
        for target in (offset_us, offset_us + 1, offset_us + 20_000, offset_us + 123_456_789, offset_us + 10**9):
            w = clock.world_us_at(target)
            assert clock.local_us(w) >= target > clock.local_us(w - 1)


def test_robot_clock_refuses_an_impossible_drift():
    with pytest.raises(ValueError, match="drift_ppm"):
        RobotClock(SimClock(0), 0, 1e6)
    with pytest.raises(ValueError, match="drift_ppm"):
        RobotClock(SimClock(0), 0, math.nan)


def test_robot_clocks_are_drawn_from_the_seed_within_the_spreads():
    world = SimClock(0)
    names = ["leader", "f1", "f2", "f3"]
    a = robot_clocks(world, names, 7, 5.0, 50.0)
    b = robot_clocks(world, names, 7, 5.0, 50.0)
    c = robot_clocks(world, names, 8, 5.0, 50.0)
    assert list(a) == names
    assert [(k.offset_us, k.drift_ppm) for k in a.values()] == [(k.offset_us, k.drift_ppm) for k in b.values()]
    assert [k.offset_us for k in a.values()] != [k.offset_us for k in c.values()]
    assert all(0 <= k.offset_us <= 5_000_000 and -50.0 <= k.drift_ppm <= 50.0 for k in a.values())
    assert len({k.offset_us for k in a.values()}) == len(names)
    default = robot_clocks(world, names, 7)
    assert all(k.offset_us == 0 and k.drift_ppm == 0.0 for k in default.values())


# -- the scenario's [world] -------------------------------------------------------------------

def test_world_table_is_parsed_strictly():
    sc = fullstack_scenario(1.0, {"clock_offset_s": 2.5, "clock_drift_ppm": 40.0})
    assert sc.world == scenario.WorldSpec(2.5, 40.0)
    assert fullstack_scenario(1.0).world == scenario.WorldSpec(0.0, 0.0)
    with pytest.raises(scenario.ScenarioError, match=r"x\.toml \[world\]: unknown key 'clock_skew'"):
        scenario.from_dict({"world": {"clock_skew": 1.0}, "followers": [{"name": "f1"}]}, "x.toml")
    with pytest.raises(scenario.ScenarioError, match=r"x\.toml \[world\] clock_offset_s"):
        scenario.from_dict({"world": {"clock_offset_s": -1.0}, "sensors": {"mode": "emulated"},
                            "followers": [{"name": "f1"}]}, "x.toml")
    with pytest.raises(scenario.ScenarioError, match=r"x\.toml \[world\] clock_drift_ppm"):
        scenario.from_dict({"world": {"clock_drift_ppm": -5.0}, "sensors": {"mode": "emulated"},
                            "followers": [{"name": "f1"}]}, "x.toml")
    with pytest.raises(scenario.ScenarioError, match=r"x\.toml world: expected a table"):
        scenario.from_dict({"world": 3, "followers": [{"name": "f1"}]}, "x.toml")


def test_robot_clocks_are_refused_in_truth_mode():
    with pytest.raises(scenario.ScenarioError, match=r"x\.toml \[world\] clock_drift_ppm: .*full-stack runs"):
        scenario.from_dict({"world": {"clock_drift_ppm": 5.0}, "followers": [{"name": "f1"}]}, "x.toml")
    sc = fullstack_scenario(1.0, {"clock_offset_s": 1.0})
    truth = dataclasses.replace(sc, sensors=dataclasses.replace(sc.sensors, mode="truth"), radio=None)
    with pytest.raises(scenario.ScenarioError, match=r"\[world\] clock_offset_s: .*not in truth mode"):
        sim.run(truth)


# -- the encoder's stamps ---------------------------------------------------------------------

def test_encoder_records_are_stamped_on_the_readers_clock():
    world = SimClock(0)
    clock = RobotClock(world, offset_us=3_000_000, drift_ppm=2000.0)
    plain, own = EncoderDevice(0.142875), EncoderDevice(0.142875)
    own.reader_clock = clock
    for k in range(50):
        for dev in (plain, own):
            dev.update(k * 20_000, 2.0)
    a = [e for e in decode_events(plain.device_output()) if e.type == EV_REL]
    b = [e for e in decode_events(own.device_output()) if e.type == EV_REL]
    assert a and [e.value for e in a] == [e.value for e in b]
    assert [e.t_us for e in b] == [clock.local_us(e.t_us) for e in a]     # the same edges, on the robot's clock
    assert b[-1].t_us - a[-1].t_us > 3_000_000


# -- in a full-stack run ----------------------------------------------------------------------

def _clocks_of(chosen: dict[str, tuple[int, float]]):
    def make(world, names, seed, offset_s=0.0, drift_ppm=0.0):
        return {n: RobotClock(world, *chosen.get(n, (0, 0.0))) for n in names}
    return make


def test_each_robot_ticks_at_its_own_local_deadlines(monkeypatch):
    """Over 10 s of world time, a +5000 ppm clock passes 10.05 s: its robot's control task
    runs every 20 ms of that (skipping none), a -5000 ppm robot's every 20 ms of its 9.95 s,
    from its boot in the first period; the encoder's edges reach the runtime on its own clock."""
    chosen = {"leader": (0, 0.0), "f1": (3_000_000, 5000.0), "f2": (1_500_000, -5000.0)}
    monkeypatch.setattr(fullstack, "robot_clocks", _clocks_of(chosen))
    seen = {}

    def inject(t_us, stack):
        seen["stack"] = stack
        seen["world_us"] = t_us
    run = sim.run(fullstack_scenario(10.0), inject=inject)
    assert run.aborted is None
    stack = seen["stack"]
    world_end = seen["world_us"] + 20_000                 # the last control period's end
    runs = {}
    for name, (offset_us, drift_ppm) in chosen.items():
        clock = stack.clocks[name]
        assert (clock.offset_us, clock.drift_ppm) == (offset_us, drift_ppm)
        control = run.robots[name]["runtime"]["loop"]["control"]
        runtime = stack.runtimes[name]
        assert runtime.started_us == clock.local_us(stack.boot_us[name])     # booted in the first period
        elapsed = clock.local_us(world_end) - 1 - runtime.started_us
        assert control["runs"] == elapsed // 20_000 + 1 and control["skipped"] == 0
        runs[name] = control["runs"]
        edge = runtime.encoder.last_edge_t_us
        assert edge is not None and 0 <= clock.local_us(world_end) - edge < 40_000
    assert runs["f1"] - runs["leader"] in (2, 3) and runs["leader"] - runs["f2"] in (2, 3)   # +-0.5 % of 500


def test_default_clocks_are_the_one_shared_clock(monkeypatch):
    """No [world]: every runtime's clock is the world's time, and the run is the one where every
    runtime reads the world's clock itself."""
    sc = fullstack_scenario(4.0)
    own = sim.run(sc)

    class Shared:                       # the world's clock itself, as the encoder's reader
        offset_us, drift_ppm = 0, 0.0

        def __init__(self, world):
            self.world = world

        def now_us(self):
            return self.world.now_us()

        def local_us(self, world_us):
            return world_us

        def world_us_at(self, local_us):
            return local_us

    monkeypatch.setattr(fullstack, "robot_clocks", lambda world, names, *a: {n: Shared(world) for n in names})
    shared = sim.run(sc)
    for name in own.positions:
        assert np.array_equal(own.positions[name], shared.positions[name])
    for a, b in zip(own.result["followers"], shared.result["followers"]):
        assert a["separation_error_rms_last_quarter_m"] == b["separation_error_rms_last_quarter_m"]
        assert a["bearing_error_rms_last_quarter_deg"] == b["bearing_error_rms_last_quarter_deg"]
    for name in own.robots:
        ra, rb = own.robots[name]["runtime"], shared.robots[name]["runtime"]
        assert ra["loop"]["control"]["runs"] == rb["loop"]["control"]["runs"]
        assert ra["loop"]["control"]["late_us_max"] == rb["loop"]["control"]["late_us_max"]
        assert ra["events"] == rb["events"]


def test_the_formation_holds_with_offset_and_drifting_clocks():
    """20 s of the thesis's full stack with clock offsets up to 5 s and drifts up to 50 ppm:
    every follower within the figures of the shared clock's run (separation RMS 18 / 35 mm,
    bearing RMS 0.08 / 3.6 deg; f2's backstepping design settles only after 29 s)."""
    run = sim.run(fullstack_scenario(20.0, {"clock_offset_s": 5.0, "clock_drift_ppm": 50.0}))
    assert run.aborted is None
    for f in run.result["followers"]:
        assert f["nonfinite_commands"] == 0
        assert f["separation_error_rms_last_quarter_m"] < 0.05 and f["separation_error_max_last_quarter_m"] < 0.1
        assert f["bearing_error_rms_last_quarter_deg"] < 5.0
    for name, final in run.robots.items():
        assert final["runtime"]["decision"]["action"] == "run", name
