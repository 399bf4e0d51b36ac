"""Every fault kind's effect is measured where it acts on the robot, and its verdict fails when
the thing it acts on ignores it.

One run of the thesis fleet carries every kind (on f1 or f2, each at its own time, none
watched while another on the same robot changes what its supervisor does); a second run has every device ignore every
fault (a modem that hears through a blackout, a GPS that keeps its fix, a processor that is
never stalled, lines that do not delay, ...): the injector does exactly what it did (its counts
say so), and each kind's effect, measured at the robot, is then not the configured one."""

from __future__ import annotations

import tomllib

import pytest

from firmware_py.hil import scenario
from firmware_py.hil.run import sim
from firmware_py.hil.studies import fault_matrix

FAULTS = [
    # f1: the radio, the lines, the processor
    {"kind": "radio_blackout", "target": "f1", "start_s": 12.0, "duration_s": 1.0},
    {"kind": "latency_spike", "target": "f1", "start_s": 24.0, "duration_s": 0.5, "latency_s": 0.5},
    {"kind": "radio_loss", "target": "f1", "start_s": 36.0, "duration_s": 5.0, "loss_fraction": 0.4},
    {"kind": "leader_spoof", "target": "f1", "start_s": 44.0, "duration_s": 3.0},
    {"kind": "sensor_latency", "target": "f1", "start_s": 48.0, "duration_s": 3.0, "latency_s": 0.05},
    {"kind": "actuation_delay", "target": "f1", "start_s": 53.0, "duration_s": 3.0, "latency_s": 0.05},
    {"kind": "tick_jitter", "target": "f1", "start_s": 58.0, "duration_s": 3.0, "jitter_s": 0.006},
    {"kind": "loop_stall", "target": "f1", "start_s": 63.0, "duration_s": 0.3},
    # f2: the devices
    {"kind": "gps_loss", "target": "f2", "start_s": 12.0, "duration_s": 3.0},
    {"kind": "encoder_glitch", "target": "f2", "start_s": 18.0, "duration_s": 3.0},
    {"kind": "encoder_stuck", "target": "f2", "start_s": 26.0, "duration_s": 3.0},
    {"kind": "mnav_garbage", "target": "f2", "start_s": 32.0, "duration_s": 3.0},
    {"kind": "manual_override", "target": "f2", "start_s": 41.0, "duration_s": 2.0},
    {"kind": "actuator_link_loss", "target": "f2", "start_s": 49.0, "duration_s": 1.0},
    {"kind": "imu_loss", "target": "f2", "start_s": 56.0, "duration_s": 1.0},
]
KINDS = [f["kind"] for f in FAULTS]


def _scenario() -> scenario.Scenario:
    raw = tomllib.loads(fault_matrix.SCENARIO.read_text())
    raw.update(duration_s=66.0, faults=FAULTS)
    raw["radio"]["signing"] = True             # the fleet signs; the spoofer has no key
    for f in raw["followers"]:
        f["controller"] = "sdre"
    return scenario.from_dict(raw, "every fault")


def _reports(run) -> dict[str, dict]:
    return {r["kind"]: r for r in run.result["faults"]}


@pytest.fixture(scope="module")
def acting():
    return _reports(sim.run(_scenario()))


@pytest.fixture(scope="module")
def ignored():
    """The same run with every device, line, modem and processor ignoring what acts on it."""
    from firmware_py.hil.world import devices, faults, radio, wakes
    from firmware_py.hil.world.emulators import maestro, mnav
    mp = pytest.MonkeyPatch()

    def ignoring(value):
        return property(lambda self: value, lambda self, v: None)
    mp.setattr(radio.RadioPort, "impair", lambda self, arrival_us, frame: arrival_us)    # hears through it all
    mp.setattr(radio.RadioNetwork, "inject", lambda self, data, to=None: None)         # carries no attacker
    mp.setattr(mnav.MnavEmulator, "gps_available", ignoring(True), raising=False)
    mp.setattr(mnav.MnavEmulator, "manual_override", ignoring(False), raising=False)
    mp.setattr(devices.MnavDevice, "silent", ignoring(False), raising=False)
    mp.setattr(devices.MnavDevice, "inject", lambda self, data: None)
    mp.setattr(devices.EncoderDevice, "stuck", ignoring(False), raising=False)
    mp.setattr(devices.EncoderDevice, "inject", lambda self, data: None)
    mp.setattr(maestro.MaestroEmulator, "connected", ignoring(True), raising=False)
    mp.setattr(faults.DelayLine, "idle", lambda self, t_us: True)                       # the lines do not delay
    plan = wakes.LoopWakes.plan

    def unhindered(self):                                   # a processor never stalled nor late
        jitters, stalls = self.jitters, self.stalls
        self.jitters, self.stalls = [], []
        plan(self)
        for j in jitters:                                   # the injector's draws, as it made them
            j.samples.append(0)
        self.jitters, self.stalls = jitters, stalls
    mp.setattr(wakes.LoopWakes, "plan", unhindered)
    try:
        return _reports(sim.run(_scenario()))
    finally:
        mp.undo()


@pytest.mark.parametrize("kind", KINDS)
def test_each_fault_acts_as_configured_where_the_robot_sees_it(acting, kind):
    report = acting[kind]
    assert report["effect_problem"] is None, report
    assert report["as_expected"], report


@pytest.mark.parametrize("kind", KINDS)
def test_a_device_that_ignores_the_fault_fails_its_verdict(ignored, kind):
    report = ignored[kind]
    assert report["effect_problem"] is not None, report


def test_the_injector_counts_are_reported_beside_never_judged(acting, ignored):
    """The injector made the same bursts both times (its counts say so) while the robots saw
    them only once: its counts are no verdict."""
    for kind in ("leader_spoof", "encoder_glitch", "mnav_garbage"):
        bursts = acting[kind]["injected"]["bursts"]
        assert bursts == ignored[kind]["injected"]["bursts"] == 3 * 20
        assert acting[kind]["effect_problem"] is None and ignored[kind]["effect_problem"] is not None


@pytest.mark.parametrize("fault, key", [
    ({"kind": "latency_spike", "latency_s": 0.0}, "latency_s"),
    ({"kind": "radio_loss", "loss_fraction": 0.0}, "loss_fraction"),
    ({"kind": "leader_spoof", "rate_hz": 0.0}, "rate_hz"),
    ({"kind": "encoder_glitch", "rate_hz": 0.0}, "rate_hz"),
    ({"kind": "mnav_garbage", "rate_hz": 0.0}, "rate_hz"),
    ({"kind": "gps_loss", "duration_s": 0.0}, "duration_s"),
    ({"kind": "tick_jitter", "jitter_s": 0.0}, "jitter_s"),
    ({"kind": "tick_jitter", "jitter_s": 0.01}, "jitter_s"),          # half a period: a mean no capped draw has
    ({"kind": "sensor_latency", "latency_s": 0.0}, "latency_s"),
    ({"kind": "actuation_delay", "latency_s": 0.0, "jitter_s": 0.0}, "latency_s"),
])
def test_a_fault_that_could_not_act_is_refused_with_its_key(fault, key):
    raw = tomllib.loads(fault_matrix.SCENARIO.read_text())
    raw["faults"] = [{"start_s": 5.0, **fault}]
    with pytest.raises(scenario.ScenarioError, match=key):
        scenario.from_dict(raw, "inert.toml")
