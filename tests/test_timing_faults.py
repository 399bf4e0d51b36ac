"""Timing faults in the one-process full-stack HIL (``[[faults]]`` ``loop_stall``,
``tick_jitter``, ``sensor_latency``, ``actuation_delay``): each acts as configured and reports
what it applied, a run is reproducible for a seed, an idle timing fault changes nothing, and
the bad entries and the real-time runs that cannot have them are refused.

The runs are the thesis's full stack without ``[world]`` and with every robot booted at the
world's start (every robot on the world's clock, so its control deadlines fall on the control
ticks and the lateness its loop records is the fault's); the loops' sensor task reads at its
210 Hz in between."""

import re
import signal
import struct
import tomllib
from pathlib import Path

import numpy as np
import pytest
from firmware_py.drivers.encoder.evdev import EV_REL, EVENT_FORMAT
from firmware_py.hil import scenario
from firmware_py.hil.run import processes, sim
from firmware_py.hil.scenario import FaultSpec

SCENARIOS = Path(__file__).resolve().parents[1] / "hil" / "scenarios"
TICK_US = 20_000


@pytest.fixture(autouse=True)
def booted_together(monkeypatch):
    from firmware_py.hil.run import fullstack as fullstack_mod
    monkeypatch.setattr(fullstack_mod, "boot_phases", lambda seed, names, period_us: dict.fromkeys(names, 0))


def fullstack_raw(duration_s: float, fault_list: list[dict], **changes) -> dict:
    raw = tomllib.loads((SCENARIOS / "thesis-fullstack.toml").read_text())
    raw.pop("world")
    raw.update(duration_s=duration_s, faults=fault_list, **changes)
    return raw


def fullstack(duration_s: float, fault_list: list[dict], **changes) -> scenario.Scenario:
    return scenario.from_dict(fullstack_raw(duration_s, fault_list, **changes), "timing.toml")


def run_with(sc: scenario.Scenario, first=None, every=None):
    """Run ``sc``; ``first(stack)`` at the first tick (before the robots run), ``every(t_us,
    stack)`` at each. The run and the stack."""
    seen = {}

    def inject(t_us, stack):
        if "stack" not in seen:
            seen["stack"] = stack
            if first is not None:
                first(stack)
        if every is not None:
            every(t_us, stack)
    run = sim.run(sc, inject=inject)
    assert run.aborted is None
    return run, seen["stack"]


def only(run, kind: str, target: str) -> dict:
    rows = [f for f in run.result["faults"] if f["kind"] == kind and f["target"] == target]
    assert len(rows) == 1
    return rows[0]


# -- loop_stall -------------------------------------------------------------------------------

def test_a_stalled_loop_runs_nothing_its_devices_buffer_and_it_wakes_once():
    """f1 stalls 0.3 s at 3 s and at 5 s (every 2 s until 7 s): no task runs in a stall, its
    Maestro gets no byte and its radio sends nothing; its MNAV's packets pile up in the device
    and are read at the wake, where each task runs once, 0.3 s late, the 15 periods it missed
    skipped. The other robots run on."""
    sc = fullstack(8.0, [{"kind": "loop_stall", "target": "f1", "start_s": 3.0, "duration_s": 0.3,
                          "period_s": 2.0, "until_s": 7.0}])
    seen = {}

    def every(t_us, stack):
        f1, dev = stack.runtimes["f1"], stack.fleet.devices["f1"]
        seen[t_us] = {"runs": f1.loop.stats["control"].runs, "skipped": f1.loop.stats["control"].skipped,
                      "sensor_runs": f1.loop.stats["sensors"].runs,
                      "late": f1.loop.stats["control"].late_us[-1] if f1.loop.stats["control"].late_us else None,
                      "maestro": dev.maestro.commands, "sent": stack.network.frames_sent["f1"],
                      "buffered": len(dev.mnav._out), "read": f1.mnav.transport.counters.bytes_in,
                      "leader_runs": stack.runtimes["leader"].loop.stats["control"].runs,
                      "f2_runs": stack.runtimes["f2"].loop.stats["control"].runs}
    run, _ = run_with(sc, every=every)
    for begin in (3_000_000, 5_000_000):
        end = begin + 300_000
        held = [seen[t] for t in range(begin, end + 1, TICK_US)]           # before the robots run at t
        assert all(s["runs"] == held[0]["runs"] and s["sensor_runs"] == held[0]["sensor_runs"] for s in held)
        assert all(s["maestro"] == held[0]["maestro"] and s["sent"] == held[0]["sent"] for s in held)
        assert all(s["read"] == held[0]["read"] for s in held)
        packet = seen[begin + TICK_US]["buffered"]                           # the one packet sensed at begin
        assert packet > 0 and [s["buffered"] for s in held[1:]] == [k * packet for k in range(1, 16)]
        woke = seen[end + TICK_US]
        assert woke["runs"] == held[0]["runs"] + 1                          # once, not a catch-up
        assert woke["skipped"] == held[0]["skipped"] + 15
        assert woke["late"] == 300_000
        assert woke["buffered"] == 0 and woke["read"] - held[-1]["read"] == 16 * packet
        assert woke["maestro"] > held[0]["maestro"] and woke["sent"] > held[0]["sent"]
        assert seen[end]["leader_runs"] - held[0]["leader_runs"] == 15      # the others ran on
        assert seen[end]["f2_runs"] - held[0]["f2_runs"] == 15
    f1 = run.robots["f1"]["runtime"]["loop"]["control"]
    assert f1["runs"] == 400 - 30 and f1["skipped"] == 30
    assert run.robots["f2"]["runtime"]["loop"]["control"]["skipped"] == 0
    row = only(run, "loop_stall", "f1")
    assert row["injected"] == {"stalls": 2, "stalled_s": 0.6}
    assert row["effect"] == {"control_periods_skipped": 30.0, "periods_stalled": 28} and row["effect_problem"] is None
    assert row["detected_after_s"] == pytest.approx(0.3) and row["action"] == "continue" and row["as_expected"]


def test_stall_windows_repeat_until_until_s_or_the_runs_end():
    once = FaultSpec("loop_stall", 2.0, 0.5)
    assert once.windows_s(60.0) == [(2.0, 2.5)] and once.end_s(60.0) == 2.5
    every = FaultSpec("loop_stall", 2.0, 0.5, period_s=3.0)
    assert every.windows_s(12.0) == [(2.0, 2.5), (5.0, 5.5), (8.0, 8.5), (11.0, 11.5)]
    bounded = FaultSpec("loop_stall", 2.0, 0.5, period_s=3.0, until_s=8.0)
    assert bounded.windows_s(60.0) == [(2.0, 2.5), (5.0, 5.5)] and bounded.end_s(60.0) == 5.5
    assert FaultSpec("tick_jitter", 2.0, 4.0, jitter_s=0.01).windows_s(60.0) == [(2.0, 6.0)]


# -- tick_jitter ------------------------------------------------------------------------------

def test_tick_jitter_makes_each_wake_late_by_the_configured_draw():
    """f1's loop from 2 s for 8 s: each wake late after the loop's next deadline by a draw of
    mean 5 ms (an exponential truncated at one control period, its rate set for that mean), at
    instants inside the control period; the wakes' lateness is the lateness the fault applied,
    and the control task's recorded lateness has about the configured mean (a little less: a
    late sensor wake that passes a control deadline runs the control task at once). Before and
    after: on time."""
    mean_s = 0.005
    sc = fullstack(12.0, [{"kind": "tick_jitter", "target": "f1", "start_s": 2.0, "duration_s": 8.0,
                           "jitter_s": mean_s}])
    wakes = []

    def first(stack):
        loop = stack.runtimes["f1"].loop
        run_due = loop.run_due

        def timed(now_us):
            wakes.append((now_us, now_us - loop.next_deadline_us()))
            return run_due(now_us)
        loop.run_due = timed
    run, stack = run_with(sc, first=first)
    row = only(run, "tick_jitter", "f1")
    applied = stack.faults.injector.parts[(0, "f1")].jitter.samples
    assert row["injected"]["wakes"] == len(applied) > 350
    in_window = [2_000_000 <= t - late < 10_000_000 for t, late in wakes]     # by the deadline woken for
    assert [late for (_, late), w in zip(wakes, in_window) if w] == applied     # each wake as drawn
    assert all(late == 0 for (_, late), w in zip(wakes, in_window) if not w)     # at its deadline, as without it
    want = mean_s
    assert row["injected"]["late_s_mean"] == pytest.approx(want, rel=0.1)
    assert row["injected"]["late_s_mean"] == pytest.approx(np.mean(applied) / 1e6)
    assert row["injected"]["late_s_max"] == max(applied) / 1e6 <= 0.02
    assert row["effect"]["late_s_mean"] == pytest.approx(want, rel=0.25) and row["effect_problem"] is None
    assert np.mean(np.asarray(applied) % 1000 != 0) > 0.9                # between the plant's steps too
    control = stack.runtimes["f1"].loop.stats["control"]
    late = np.asarray(control.late_us)
    assert late.size == 600 - control.skipped and np.all(late[:100] == 0) and np.all(late[-99:] == 0)
    assert late[100:-100].mean() / 1e6 == pytest.approx(want, rel=0.25)
    assert np.all(np.asarray(stack.runtimes["f2"].loop.stats["control"].late_us) == 0)


# -- sensor_latency ---------------------------------------------------------------------------

def _record_sensor_bytes(stack, emitted, reads, events):
    dev, rt = stack.fleet.devices["f1"], stack.runtimes["f1"]
    frame = dev.mnav.emulator.frame

    def emit(truth):
        data = frame(truth)
        emitted.append((stack.clock.now_us(), data))
        return data
    dev.mnav.emulator.frame = emit
    for port, out in ((rt.mnav.transport._t, reads), (rt.encoder.transport._t, events)):
        def read(port_read=port.read, out=out):
            data = port_read()
            out.append((stack.clock.now_us(), data))
            return data
        port.read = read


def _read_delays(emitted, reads):
    """Each emitted frame's delay to the read that got it (the stream kept in order)."""
    stream = b"".join(d for _, d in reads)
    ends = np.cumsum([len(d) for _, d in reads])
    out, cursor = [], 0
    for t_us, data in emitted:
        at = stream.find(data, cursor)
        assert at == cursor, "a frame was lost, reordered or split by foreign bytes"
        cursor = at + len(data)
        out.append((t_us, reads[int(np.searchsorted(ends, cursor))][0] - t_us))
    return out


def test_sensor_latency_delays_the_mnav_and_encoder_bytes_in_order():
    """f1's sensors from 2 s for 3 s, 60 ms late: every MNAV packet sent then is read 60 ms after
    it was sent (three control periods) and at most a sensor period more, in order (within a
    sensor period without the fault); the encoder's records 60 to 80 ms after their edges (0 to
    20 ms without the fault). The line drains in order after the fault."""
    sc = fullstack(6.0, [{"kind": "sensor_latency", "target": "f1", "start_s": 2.0, "duration_s": 3.0,
                          "latency_s": 0.06}])
    emitted, reads, events = [], [], []
    run, _ = run_with(sc, first=lambda stack: _record_sensor_bytes(stack, emitted, reads, events))
    delays = dict(_read_delays(emitted, reads))
    sensor_us = 1e6 / 210.0
    inside = [d for t, d in delays.items() if 2_000_000 <= t < 5_000_000]
    assert len(inside) == 150 and all(60_000 <= d < 60_000 + sensor_us for d in inside)
    assert all(0 <= d < sensor_us for t, d in delays.items() if t < 2_000_000 or t >= 5_100_000)
    assert [delays[t] // 10_000 for t in (5_000_000, 5_020_000, 5_040_000)] == [4, 2, 0]
    ages = [(ev[0] * 1_000_000 + ev[1], t_us - (ev[0] * 1_000_000 + ev[1]))
            for t_us, data in events for ev in struct.iter_unpack(EVENT_FORMAT, data) if ev[2] == EV_REL]
    late = [age for stamp, age in ages if 2_000_000 <= stamp <= 4_980_000]
    early = [age for stamp, age in ages if 500_000 <= stamp < 1_980_000]
    assert late and min(late) >= 60_000 and max(late) < 80_000
    assert early and max(early) < 20_000
    row = only(run, "sensor_latency", "f1")
    assert row["injected"]["by_device"]["mnav"] == {"chunks": 150, "delay_s_mean": 0.06, "delay_s_max": 0.06}
    assert row["injected"]["by_device"]["encoder"]["delay_s_mean"] == 0.06 and row["injected"]["chunks"] > 250
    assert 0.06 <= row["effect"]["encoder_age_s"] < 0.08 and row["effect_problem"] is None


def test_sensor_latency_jitter_is_drawn_and_read_no_earlier_than_applied():
    """40 ms plus an exponential extra of mean 10 ms: the applied delays average 50 ms (a little
    more: the bytes stay in order), none below 40 ms; each packet is read at the first of f1's
    reads after its arrival."""
    sc = fullstack(8.0, [{"kind": "sensor_latency", "target": "f1", "start_s": 2.0, "duration_s": 5.0,
                          "latency_s": 0.04, "jitter_s": 0.01}])
    emitted, reads, events = [], [], []
    run, stack = run_with(sc, first=lambda stack: _record_sensor_bytes(stack, emitted, reads, events))
    mnav = dict(stack.faults.injector.parts[(0, "f1")].delays)["mnav"].samples
    assert len(mnav) == 250 and min(mnav) >= 40_000
    row = only(run, "sensor_latency", "f1")["injected"]
    assert row["by_device"]["mnav"]["delay_s_mean"] == pytest.approx(0.05, rel=0.15)
    assert row["by_device"]["mnav"]["delay_s_max"] == max(mnav) / 1e6
    read = [d for t, d in _read_delays(emitted, reads) if 2_000_000 <= t < 7_000_000]
    assert all(0 <= r - a < 1e6 / 210.0 for r, a in zip(read, mnav))          # at the first sensor read after


# -- actuation_delay --------------------------------------------------------------------------

def _record_pwm(stack, written, received):
    dev, rt = stack.fleet.devices["f1"], stack.runtimes["f1"]
    port, maestro = rt.actuators.transport._t, dev.maestro
    write, receive = port.write, maestro.receive

    def on_write(data):
        written.append((stack.clock.now_us(), bytes(data)))
        return write(data)

    def on_receive(data, t_us):
        received.append((t_us, bytes(data)))
        return receive(data, t_us)
    port.write, maestro.receive = on_write, on_receive


def test_actuation_delay_hands_the_maestro_its_bytes_late_in_order():
    """f1's PWM bytes from 2 s for 3 s reach its Maestro 100 ms after the runtime wrote them,
    at that instant (between the control ticks, at the plant's step), in order; before the
    fault the Maestro has them at the tick they were written in."""
    sc = fullstack(6.0, [{"kind": "actuation_delay", "target": "f1", "start_s": 2.0, "duration_s": 3.0,
                          "latency_s": 0.1}])
    written, received = [], []
    run, _ = run_with(sc, first=lambda stack: _record_pwm(stack, written, received))
    assert [d for _, d in written] == [d for _, d in received]
    lag = {tw: tr - tw for (tw, _), (tr, _) in zip(written, received)}
    inside = [d for t, d in lag.items() if 2_000_000 <= t < 5_000_000]
    assert len(inside) == 150 and set(inside) == {100_000}
    assert all(-TICK_US < d <= 0 for t, d in lag.items() if t < 2_000_000)     # the tick it was written in
    row = only(run, "actuation_delay", "f1")
    assert row["injected"] == {"chunks": 150, "delay_s_mean": 0.1, "delay_s_max": 0.1,
                               "by_device": {"pwm": {"chunks": 150, "delay_s_mean": 0.1, "delay_s_max": 0.1}}}
    assert row["effect"] == {"writes": 150, "arrival_after_write_s_median": pytest.approx(0.1)}
    assert row["effect_problem"] is None


def test_actuation_delay_jitter_arrives_at_the_drawn_instants():
    sc = fullstack(6.0, [{"kind": "actuation_delay", "target": "f1", "start_s": 1.0, "duration_s": 4.0,
                          "latency_s": 0.02, "jitter_s": 0.01}])
    written, received = [], []
    run, stack = run_with(sc, first=lambda stack: _record_pwm(stack, written, received))
    applied = stack.faults.injector.parts[(0, "f1")].delays[0][1].samples
    lag = [tr - tw for (tw, _), (tr, _) in zip(written, received) if 1_000_000 <= tw < 5_000_000]
    assert lag == applied and min(lag) >= 20_000
    assert np.mean(np.asarray(lag) % 1000 != 0) > 0.9                   # at their own instants
    assert only(run, "actuation_delay", "f1")["injected"]["delay_s_mean"] == pytest.approx(0.03, rel=0.15)


# -- every kind together ----------------------------------------------------------------------

MIXED = [{"kind": "loop_stall", "target": "f2", "start_s": 1.5, "duration_s": 0.2, "period_s": 1.0},
         {"kind": "tick_jitter", "target": "f1", "start_s": 1.0, "duration_s": 3.0, "jitter_s": 0.004},
         {"kind": "sensor_latency", "target": "f2", "start_s": 1.0, "duration_s": 3.0, "latency_s": 0.01,
          "jitter_s": 0.01},
         {"kind": "actuation_delay", "target": "f1", "start_s": 2.0, "duration_s": 2.0, "latency_s": 0.01,
          "jitter_s": 0.005}]


def test_timing_faults_are_reproducible_for_a_seed():
    a = sim.run(fullstack(5.0, MIXED)).result
    b = sim.run(fullstack(5.0, MIXED)).result
    c = sim.run(fullstack(5.0, MIXED, seed=2)).result
    assert a["faults"] == b["faults"] and a["followers"] == b["followers"]
    assert [f["injected"]["stalls"] for f in a["faults"] if f["kind"] == "loop_stall"] == [4]
    for kind in ("tick_jitter", "sensor_latency", "actuation_delay"):
        key = "late_s_mean" if kind == "tick_jitter" else "delay_s_mean"
        ra, rc = (next(f["injected"][key] for f in r["faults"] if f["kind"] == kind) for r in (a, c))
        assert ra != rc and ra > 0.0


def test_an_idle_timing_fault_changes_nothing():
    """Timing faults not yet due (they start at 5.5 s): until then the run is the one without
    them, to the bit."""
    plain = fullstack(6.0, [])
    idle = fullstack(6.0, [{**f, "start_s": 5.5} for f in MIXED])
    run_a, stack_a = run_with(plain)
    run_b, stack_b = run_with(idle)
    assert {name for name, w in stack_b.wakes.items() if w.jitters or w.stalls} == {"f1", "f2"}
    before = int(5.5 * 50)
    for name in run_a.positions:
        assert np.array_equal(run_a.positions[name][:before], run_b.positions[name][:before])
        assert not np.array_equal(run_a.positions[name], run_b.positions[name]) or name == "leader"


# -- what the behaviour table says ------------------------------------------------------------



# -- refusals ---------------------------------------------------------------------------------

@pytest.mark.parametrize("entry, key, words", [
    ({"kind": "loop_stall", "jitter_s": 0.01}, "jitter_s", "does not apply to kind 'loop_stall'"),
    ({"kind": "loop_stall", "latency_s": 0.1}, "latency_s", "does not apply"),
    ({"kind": "tick_jitter", "jitter_s": 0.01, "period_s": 1.0}, "period_s", "does not apply"),
    ({"kind": "sensor_latency", "latency_s": 0.1, "rate_hz": 5.0}, "rate_hz", "does not apply"),
    ({"kind": "actuation_delay", "latency_s": 0.1, "until_s": 9.0}, "until_s", "does not apply"),
    ({"kind": "gps_loss", "loss_fraction": 0.5}, "loss_fraction", "does not apply to kind 'gps_loss'"),
    ({"kind": "tick_jitter"}, "jitter_s", "required"),
    ({"kind": "sensor_latency", "jitter_s": 0.01}, "latency_s", "required"),
    ({"kind": "actuation_delay"}, "latency_s", "required"),
    ({"kind": "tick_jitter", "jitter_s": 0.0}, "jitter_s", "a tick_jitter needs jitter_s > 0"),
    ({"kind": "sensor_latency", "latency_s": 0.1, "jitter_s": -0.01}, "jitter_s", "out of range (must be >= 0"),
    ({"kind": "actuation_delay", "latency_s": -0.1}, "latency_s", "out of range (must be >= 0"),
    ({"kind": "sensor_latency", "latency_s": 0.0}, "latency_s", "needs a delay"),
    ({"kind": "loop_stall", "period_s": 0.5}, "period_s", "longer than duration_s"),
    ({"kind": "loop_stall", "period_s": -1.0}, "period_s", "out of range (must be >= 0"),
    ({"kind": "loop_stall", "until_s": 9.0}, "until_s", "applies to a repeating loop_stall"),
    ({"kind": "loop_stall", "period_s": 2.0, "until_s": 1.0}, "until_s", "must be after start_s"),
    ({"kind": "radio_loss", "loss_fraction": 1.5}, "loss_fraction", "out of range (must be > 0 and <= 1)"),
])
def test_timing_fault_entries_are_checked(entry, key, words):
    raw = fullstack_raw(5.0, [{"kind": "gps_loss", "start_s": 1.0, "duration_s": 1.0, "target": "f1"},
                              {"start_s": 2.0, "duration_s": 1.0, **entry}])
    with pytest.raises(scenario.ScenarioError) as exc:
        scenario.from_dict(raw, "my.toml")
    message = str(exc.value)
    assert message.startswith(f"my.toml [[faults]] #2 {key}") and words in message, message


@pytest.mark.parametrize("kind, keys", [("tick_jitter", {"jitter_s": 0.005}), ("sensor_latency", {"latency_s": 0.05}),
                                        ("actuation_delay", {"latency_s": 0.05})])
def test_timing_kinds_but_the_stall_are_refused_in_real_time(kind, keys, tmp_path):
    sc = fullstack(5.0, [{"kind": "loop_stall", "target": "f1", "start_s": 1.0, "duration_s": 0.5},
                         {"kind": kind, "start_s": 1.0, "duration_s": 1.0, **keys}])
    with pytest.raises(ValueError, match=re.escape(f"timing.toml [[faults]] #2 kind: {kind} is refused in real "
                                                   f"time (--realtime)")):
        sim.run(sc, realtime=True, run_dir=tmp_path)
    assert not list(tmp_path.glob("*.log"))                              # before any robot process started


def test_a_real_time_stall_stops_and_continues_the_robots_process():
    """In real time a loop_stall is SIGSTOP at its first tick and SIGCONT at the first tick from
    its end, per stall and target; a process still stopped when the run ends is continued."""
    sc = fullstack(10.0, [{"kind": "loop_stall", "start_s": 1.0, "duration_s": 0.5, "period_s": 4.0}])

    class Stack:
        scenario = sc

        def __init__(self):
            self.sent = []

        def signal(self, name, signum):
            self.sent.append((t_now, name, signum))
    stack = Stack()
    injected = processes.ProcessFaults(stack, list(sc.faults), sc.duration_s)
    for k in range(0, 500, 1):
        t_now = k * TICK_US
        injected.before_tick(t_now)
    stop, cont = signal.SIGSTOP, signal.SIGCONT
    assert stack.sent == [(t, n, s) for a in (1_000_000, 5_000_000, 9_000_000)
                          for t, s in ((a, stop), (a + 500_000, cont)) if t < 10_000_000 for n in ("f1", "f2")]
    assert [row["injected"]["stalls"] for row in injected.stalls] == [3, 3]
    assert [row["target"] for row in injected.stalls] == ["f1", "f2"]
    stack.sent.clear()
    late = processes.ProcessFaults(stack, [FaultSpec("loop_stall", 1.0, 5.0, "f1")], 10.0)
    t_now = 1_000_000
    late.before_tick(t_now)
    late.release()
    assert stack.sent == [(t_now, "f1", stop), (t_now, "f1", cont)]
    assert late.stalls[0]["injected"]["stalls"] == 1 and late.stalls[0]["injected"]["stalled_s"] >= 0.0


def test_under_tick_jitter_the_encoder_counts_up_to_each_late_wake():
    """A late wake reads the edges the wheel made up to it (a real encoder reports edges as
    they happen): under 8 ms of mean tick jitter (wakes up to a control period late) the
    followers' filters take their wheel speeds (not one in ten refused) and keep their position."""
    raw = tomllib.loads((SCENARIOS / "thesis-fullstack.toml").read_text())
    raw.update(duration_s=12.0)
    raw["faults"] = [{"kind": "tick_jitter", "start_s": 2.0, "duration_s": 10.0, "jitter_s": 0.008}]
    run = sim.run(scenario.from_dict(raw, "jitter"))
    for name in ("f1", "f2"):
        rt = run.result["robots"][name]["runtime"]
        runs = rt["loop"]["control"]["runs"]
        assert rt["nav"]["rejected"].get("wheel_speed", 0) < 0.1 * runs
        assert rt["nav"]["reacquisitions"] == 0
