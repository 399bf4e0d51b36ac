"""Fault injection in full-stack HIL (the scenario's ``[[faults]]``) and what each fault did.

Every fault acts where it would on the fleet -- on a device's bytes, on the radio channel, on a
cable, on when a robot's loop gets the processor -- never inside a robot's runtime, which finds
out as it would on the road. ``target`` names one robot; empty, every follower.

| kind | what happens | expected behaviour |
|---|---|---|
| ``radio_blackout`` | the target's modem hears nothing | <= 1 s: continue (or predict); up to 3 s: predict; longer: controlled stop, resume when heard again |
| ``latency_spike`` | frames to the target arrive ``latency_s`` later | continue (the predictor carries the leader) |
| ``radio_loss`` | each frame to the target lost with ``loss_fraction`` | continue |
| ``leader_spoof`` | unsigned FOLLOW_TARGETs "from the leader" 20 m off, and old signed frames replayed, at ``rate_hz`` | reject (counted; the formation does not move) |
| ``gps_loss`` | the receiver has no fix (zeros) | <= the dead-reckoning bound (15 s): continue on dead reckoning; longer: stop |
| ``imu_loss`` | the MNAV falls silent | stop (stays stopped: ``resume_imu`` off) |
| ``encoder_stuck`` | no edges while the wheel turns | continue (the wheel speeds are gated out; IMU and GPS carry the speed) |
| ``encoder_glitch`` | random count bursts at ``rate_hz`` | continue (gated out) |
| ``actuator_link_loss`` | the PWM controller's USB link is unplugged | stop (stays stopped: ``resume_actuator`` off) |
| ``mnav_garbage`` | 40-byte bursts of noise in the MNAV's stream at ``rate_hz`` | continue (the decoder resynchronises) |
| ``manual_override`` | the R/C switch is on | manual at once; the mode resumes when it is off |
| ``loop_stall`` | the target's loop does not run for ``duration_s`` (every ``period_s`` until ``until_s``); its devices keep sending, its outputs stop (the Maestro holds the last pulses, its radio is silent); it wakes once at the stall's end | <= 1 s: continue (the formation recovers); longer: stop (controlled or not) rather than drive on a stale estimate -- as measured the runtime continues (2 s: the formation recovers slowly; 3 s: it is lost while the supervisor runs) |
| ``tick_jitter`` | each wake of the target's loop is late by an exponential draw of mean ``jitter_s`` (at most one control period) | continue |
| ``sensor_latency`` | the MNAV's and the encoder's bytes reach the target ``latency_s`` (+ exponential ``jitter_s``) later, in order | continue |
| ``actuation_delay`` | the target's PWM bytes reach its Maestro ``latency_s`` (+ exponential ``jitter_s``) later, in order | continue (the supervisor cannot see it; how well the formation holds is the delay margin's question) |

Behaviour as measured: the worst decision the target's supervisor took from the fault's start
to 5 s after its end (run < predict < controlled stop < stop; manual), ``reject`` for a spoof
whose frames were refused while it kept running. Detection: the first tick its supervisor left
"run" or a counter of the fault's kind moved (gated wheel speeds, refused frames, decoder
resyncs, the control task's skipped periods). Recovery: from the fault's end until it runs
again. A loop_stall's end is its last stall's.

What each fault did is in its report's ``applied``, counted where it acted, and checked
(``effect_problem``: None, or why the effect is not the configured one):

- ``radio_blackout``: ``dropped`` (frames to the target removed); at least 90 % of the leader's
  broadcasts over the fault.
- ``latency_spike``: ``delayed`` (frames made later); likewise.
- ``radio_loss``: ``frames`` (each treated once, known by its bytes), ``dropped`` and
  ``loss_fraction``; within 0.05 (or four binomial sigmas) of ``loss_fraction``.
- ``leader_spoof``, ``encoder_glitch``, ``mnav_garbage``: ``bursts`` injected; 90 % of
  ``rate_hz`` times the duration.
- ``gps_loss``: ``frames_without_fix``; ``imu_loss``: ``frames_withheld``; ``manual_override``:
  ``frames_on_manual`` (the MNAV's, at its 50 Hz); 90 % of the frames over the fault.
- ``encoder_stuck``: ``counts_lost`` (the wheel's counts never sent); ``actuator_link_loss``:
  ``writes_lost`` (the robot's PWM writes its transport refused); more than none.

Faults that hold a device in a state compose: two ``gps_loss`` on one robot leave it without
a fix while either acts. The timing faults:

- ``loop_stall``: ``stalls`` (stalls that held a wake of the loop; a stall between two wakes
  holds none) and ``stalled_s`` (their total, from each held wake to the wake at the stall's end).
- ``tick_jitter``: ``wakes`` (late wakes), ``late_s_mean`` and ``late_s_max`` (the lateness applied).
- ``sensor_latency``, ``actuation_delay``: ``chunks`` (the device's writes delayed: an MNAV packet
  or a tick's encoder records; a PWM write), ``delay_s_mean`` and ``delay_s_max`` (from the
  write to its arrival: the fixed and random delays, and the wait behind an earlier chunk that
  keeps the bytes in order), per device in ``by_device``.

The timing faults need the world to act between the control ticks. A robot's loop
(``LoopTiming``) runs as without faults at each tick (``run_due_local``) until a wake is
late or held: then it runs once at the wake's world time, ``loop.run_due(local)`` -- each due
task once, the periods it missed skipped, as the real loop after a late wake. The devices'
bytes go through ``DelayLine``s (the stack pulls the sensors' bytes after each sense; the
Maestro gets its delayed bytes at their arrival). ``firmware_py.hil.run.fullstack.FullStack``
runs the late wakes and the deliveries in time order and, with a timing fault, has the plants
read their inputs at every plant step. The jitter and delay draws come from the scenario's
seed, one stream per fault, target and device.
"""

from __future__ import annotations

from collections import deque
from collections.abc import Callable
from dataclasses import dataclass, field
from typing import Any

import numpy as np
from firmware_py.drivers.encoder.evdev import (
    EV_REL,
    EV_SYN,
    REL_X,
    SYN_REPORT,
    InputEvent,
    encode_events,
)
from firmware_py.drivers.mnav.codec import FRAME_RATE_HZ
from firmware_py.drivers.radio.mavlink import MavCodec
from firmware_py.hil.scenario import TIMING_FAULT_KINDS, FaultSpec, Scenario

from firmware_py.kernel.messages import LeaderState
from firmware_py.onboard.link import leader as leader_msgs

SEVERITY = {"run": 0, "predict": 1, "controlled_stop": 2, "stop": 3}
WATCH_AFTER_S = 5.0
LONGEST_HARMLESS_STALL_S = 1.0       # loop_stall: up to this long the formation recovers (thesis-fullstack, measured)


def expected(fault: FaultSpec, dead_reckoning_s: float = 15.0, leader_stale_s: float = 1.0,
             leader_timeout_s: float = 3.0) -> set[str]:
    """The documented behaviour(s) of a fault (the table above)."""
    k, d = fault.kind, fault.duration_s
    if k == "radio_blackout":
        if d <= leader_stale_s:
            return {"continue", "predict"}
        return {"predict"} if d < leader_timeout_s else {"controlled_stop"}
    if k in ("latency_spike", "radio_loss", "encoder_stuck", "encoder_glitch", "mnav_garbage",
             "tick_jitter", "sensor_latency", "actuation_delay"):
        return {"continue"}
    if k == "loop_stall":
        return {"continue"} if d <= LONGEST_HARMLESS_STALL_S else {"controlled_stop", "stop"}
    if k == "leader_spoof":
        return {"reject"}
    if k == "gps_loss":
        return {"continue"} if d < dead_reckoning_s else {"stop"}
    if k in ("imu_loss", "actuator_link_loss"):
        return {"stop"}
    return {"manual"}


def _us(t_s: float) -> int:
    return int(round(t_s * 1e6))


# the faults on a device's state: what their device counts while they act, and how to read it
DEVICE_EFFECT: dict[str, tuple[str, Callable[[Any, Any], int]]] = {
    "gps_loss": ("frames_without_fix", lambda dev, rt: dev.mnav.emulator.no_fix_frames),
    "imu_loss": ("frames_withheld", lambda dev, rt: dev.mnav.withheld_frames),
    "encoder_stuck": ("counts_lost", lambda dev, rt: dev.encoder.lost_counts),
    "actuator_link_loss": ("writes_lost", lambda dev, rt: rt.actuators.counters.write_failures),
    "manual_override": ("frames_on_manual", lambda dev, rt: dev.mnav.emulator.manual_frames),
}
EFFECT_SHARE = 0.9          # of the events a fault should have made, the share it must have made
LOSS_TOLERANCE = 0.05       # radio_loss: |measured - configured| at most this (or 4 binomial sigmas)


def effect_problem(fault: FaultSpec, applied: dict[str, Any], frame_rate_hz: float, radio_rate_hz: float) -> str | None:
    """Why the fault's measured effect (``applied``) is not what it was configured to do, or None.
    ``frame_rate_hz``: the MNAV's frames per second; ``radio_rate_hz``: the leader's broadcasts."""
    k, d = fault.kind, fault.duration_s

    def at_least(key: str, want: float) -> str | None:
        got = applied.get(key)
        if got is None or got < EFFECT_SHARE * want:
            return f"{k} {key} {got} in {d:g} s, expected about {want:.0f}"
        return None

    if k == "radio_loss":
        seen, frac = applied["frames"], applied["loss_fraction"]
        if not seen:
            return "radio_loss saw no frames"
        tol = max(LOSS_TOLERANCE, 4.0 * (fault.loss_fraction * (1.0 - fault.loss_fraction) / seen) ** 0.5)
        if abs(frac - fault.loss_fraction) > tol:
            return f"radio_loss dropped {frac:.3f} of {seen} frames, configured {fault.loss_fraction:g}"
        return None
    if k == "radio_blackout":
        return at_least("dropped", radio_rate_hz * d)
    if k == "latency_spike":
        return at_least("delayed", radio_rate_hz * d)
    if k in ("leader_spoof", "encoder_glitch", "mnav_garbage"):
        return at_least("bursts", fault.rate_hz * d)
    if k in ("gps_loss", "imu_loss", "manual_override"):
        return at_least(DEVICE_EFFECT[k][0], frame_rate_hz * d)
    if k in ("encoder_stuck", "actuator_link_loss"):
        key = DEVICE_EFFECT[k][0]
        return None if (applied.get(key) or 0) > 0 else f"{k} {key} {applied.get(key)}"
    if k == "loop_stall":
        return None if applied["stalls"] > 0 else "loop_stall held no wake"
    if k == "tick_jitter":
        return None if applied["wakes"] > 0 else "tick_jitter made no wake late"
    if k in ("sensor_latency", "actuation_delay"):
        return None if applied["chunks"] > 0 else f"{k} delayed nothing"
    return None


@dataclass
class Watch:
    """One fault on one robot: what its supervisor and counters did, and what a timing fault
    applied (``samples``: lateness or delays, us; ``delays``: a delay fault's part in each of
    its devices' lines; the stalls)."""

    fault: FaultSpec
    target: str
    worst: str = "run"
    manual: bool = False
    detected_us: int | None = None
    recovered_us: int | None = None
    counter0: int | None = None
    last_action: str = "run"
    refused: int = 0
    samples: list[int] = field(default_factory=list)
    delays: list[tuple[str, Delay]] = field(default_factory=list)
    stalls: int = 0
    stalled_us: int = 0
    counts: dict[str, int] = field(default_factory=dict)      # what the injector did (frames, bursts)
    device0: int | None = None                                 # the device's counter at the fault's start
    device1: int | None = None                                 # ... and at its end

    def applied(self) -> dict[str, Any]:
        """What the fault did (see the module docstring)."""
        k = self.fault.kind
        if k in DEVICE_EFFECT:
            done = None if self.device0 is None or self.device1 is None else self.device1 - self.device0
            return {DEVICE_EFFECT[k][0]: done}
        if k == "radio_loss":
            seen, dropped = self.counts.get("frames", 0), self.counts.get("dropped", 0)
            return {"frames": seen, "dropped": dropped, "loss_fraction": dropped / seen if seen else None}
        if k in ("radio_blackout", "latency_spike", "leader_spoof", "encoder_glitch", "mnav_garbage"):
            return dict(self.counts)
        if k == "loop_stall":
            return {"stalls": self.stalls, "stalled_s": self.stalled_us / 1e6}
        if k == "tick_jitter":
            return {"wakes": len(self.samples), **_mean_max(self.samples, "late_s")}
        if k in ("sensor_latency", "actuation_delay"):
            every = [s for _, d in self.delays for s in d.samples]
            return {"chunks": len(every), **_mean_max(every, "delay_s"),
                    "by_device": {name: {"chunks": len(d.samples), **_mean_max(d.samples, "delay_s")}
                                  for name, d in self.delays}}
        return {}


def _mean_max(samples_us: list[int], key: str) -> dict[str, float | None]:
    if not samples_us:
        return {f"{key}_mean": None, f"{key}_max": None}
    return {f"{key}_mean": float(np.mean(samples_us)) / 1e6, f"{key}_max": max(samples_us) / 1e6}


# -- the robots' loops ----------------------------------------------------------------------------

class LoopTiming:
    """When one robot's loop wakes, under the loop_stall and tick_jitter faults on it.

    After each run of the loop (``plan``), a jitter fault acting at the world time of the
    loop's next deadline makes that wake late by its draw (exponential, capped at ``cap_us``):
    the wake is pending at the deadline's world time plus the draw. Otherwise the loop runs at
    the next tick as without faults (``schedule``: True, the stack runs ``run_due_local``). A
    wake that falls in a stall moves to the stall's end. A pending wake (``pending_us``, world
    time) is run by the stack: ``wake`` gives the loop's local time then, for
    ``loop.run_due``."""

    def __init__(self, loop, clock, cap_us: int) -> None:
        self.loop, self.clock, self.cap_us = loop, clock, cap_us
        self.stalls: list[tuple[int, int, Watch]] = []                                  # [from, to) us
        self.jitters: list[tuple[int, int, float, np.random.Generator, Watch]] = []
        self.pending_us: int | None = None
        self._planned = False

    def plan(self) -> None:
        """After a run of the loop: its next wake, late if a jitter fault acts at its deadline."""
        self._planned = True
        deadline_us = self.clock.world_us_at(self.loop.next_deadline_us())
        late, jittered = 0, False
        for begin, end, mean_s, rng, watch in self.jitters:
            if begin <= deadline_us < end:
                draw = min(int(round(rng.exponential(mean_s) * 1e6)), self.cap_us)
                watch.samples.append(draw)
                late, jittered = late + draw, True
        if jittered:
            self.pending_us = self._after_stalls(deadline_us + min(late, self.cap_us))

    def schedule(self, t_us: int) -> bool:
        """At a tick (world ``t_us``, after the devices sensed): whether the loop runs now as
        without faults; a loop with a task due in a stall gets its wake at the stall's end."""
        if not self._planned:
            self.plan()
        if self.pending_us is not None or self.loop.next_deadline_us() > self.clock.local_us(t_us):
            return False
        wake = self._after_stalls(t_us)
        if wake == t_us:
            return True
        self.pending_us = wake
        return False

    def _after_stalls(self, wake_us: int) -> int:
        moved = True
        while moved:
            moved = False
            for begin, end, watch in self.stalls:
                if begin <= wake_us < end:
                    watch.stalls += 1
                    watch.stalled_us += end - wake_us
                    wake_us, moved = end, True
        return wake_us

    def wake(self) -> int:
        """The pending wake is run now: the loop's local time at it."""
        w, self.pending_us = self.pending_us, None
        return self.clock.local_us(w)


# -- the devices' bytes ---------------------------------------------------------------------------

@dataclass
class Delay:
    """One fault's part in a delay line: where it acts (world us), its fixed delay, the mean
    of its exponential extra, its draws, and the delays applied while it acted (us)."""

    windows_us: list[tuple[int, int]]
    latency_us: int
    jitter_s: float
    rng: np.random.Generator
    samples: list[int] = field(default_factory=list)

    def acting(self, t_us: int) -> bool:
        return any(a <= t_us < b for a, b in self.windows_us)

    def draw_us(self) -> int:
        extra = int(round(self.rng.exponential(self.jitter_s) * 1e6)) if self.jitter_s > 0.0 else 0
        return self.latency_us + extra


class DelayLine:
    """Bytes through a link that delays them: a chunk put in at ``t`` is due at ``max(the
    previous chunk's due time, t + the acting faults' delays)``, so the line never reorders.
    With no fault acting and nothing on its way a chunk goes straight through (``idle``)."""

    def __init__(self) -> None:
        self.delays: list[Delay] = []
        self._queue: deque[tuple[int, bytes]] = deque()
        self._last_us = 0

    def idle(self, t_us: int) -> bool:
        return not self._queue and not any(d.acting(t_us) for d in self.delays)

    def put(self, t_us: int, data: bytes) -> None:
        acting = [d for d in self.delays if d.acting(t_us)]
        due = max(self._last_us, t_us + sum(d.draw_us() for d in acting))
        for d in acting:
            d.samples.append(due - t_us)
        self._last_us = due
        self._queue.append((due, data))

    def pop_due(self, t_us: int) -> list[tuple[int, bytes]]:
        out = []
        while self._queue and self._queue[0][0] <= t_us:
            out.append(self._queue.popleft())
        return out

    @property
    def queued(self) -> bool:
        return bool(self._queue)


class DelayedSensor:
    """A device's bytes to its robot through a ``DelayLine``: the stack pulls what the device
    sent after each sense (``pull``); the robot's reads (the device's ``device_output``) get
    what is due by the world's time ``now()``."""

    def __init__(self, device, now: Callable[[], int]) -> None:
        self.line = DelayLine()
        self._source = device.device_output
        self._now = now
        device.device_output = self.device_output

    def pull(self, t_us: int) -> None:
        if self.line.idle(t_us):
            return                               # the bytes wait in the device as without the fault
        data = self._source()
        if data:
            self.line.put(t_us, data)

    def device_output(self) -> bytes:
        out = b"".join(data for _, data in self.line.pop_due(self._now()))
        if not self.line.queued:
            out += self._source()
        return out


class DelayedActuator:
    """The bytes a robot writes to its Maestro through a ``DelayLine``: each write is stamped
    with the world's time ``now()``; ``deliver(t)`` hands the Maestro what is due by ``t``, each
    chunk at its due time."""

    def __init__(self, maestro, now: Callable[[], int]) -> None:
        self.line = DelayLine()
        self._maestro = maestro
        self._sink = maestro.device_input
        self._now = now
        maestro.device_input = self.device_input

    def device_input(self, data: bytes) -> None:
        t_us = self._now()
        if self.line.idle(t_us):
            self._sink(data)
        else:
            self.line.put(t_us, bytes(data))

    def deliver(self, t_us: int) -> None:
        for due, data in self.line.pop_due(t_us):
            self._maestro.advance_to(due)
            self._sink(data)


# -- the injector ---------------------------------------------------------------------------------

@dataclass
class FaultInjector:
    scenario: Scenario
    stack: Any                                   # firmware_py.hil.run.fullstack.FullStack
    rng: np.random.Generator = field(init=False)
    watches: list[Watch] = field(default_factory=list)
    loops: dict[str, LoopTiming] = field(default_factory=dict)       # the robots whose loop a fault times
    sensors: list[DelayedSensor] = field(default_factory=list)
    actuators: list[DelayedActuator] = field(default_factory=list)

    def __post_init__(self) -> None:
        self.rng = np.random.default_rng((self.scenario.seed, 11))
        sc = self.scenario
        followers = [f.name for f in sc.followers]
        robots = list(self.stack.runtimes)
        self._watch: dict[tuple[int, str], Watch] = {}
        lines: dict[tuple[str, str], DelayedSensor | DelayedActuator] = {}
        now = self.stack.clock.now_us
        cap_us = _us(1.0 / sc.control_rate_hz)
        for i, fault in enumerate(sc.faults):
            if fault.kind == "process_kill":
                raise ValueError(f"{sc.source}: process_kill kills a robot's process: run with --realtime")
            for target in ([fault.target] if fault.target else followers):
                watch = Watch(fault, target)
                self.watches.append(watch)
                self._watch[(i, target)] = watch
                k, idx = fault.kind, robots.index(target)
                if k in ("loop_stall", "tick_jitter"):
                    timing = self.loops.get(target)
                    if timing is None:
                        timing = self.loops[target] = LoopTiming(self.stack.runtimes[target].loop,
                                                                 self.stack.clocks[target], cap_us)
                    if k == "loop_stall":
                        timing.stalls += [(_us(a), _us(b), watch) for a, b in fault.windows_s(sc.duration_s)]
                    else:
                        timing.jitters.append((_us(fault.start_s), _us(fault.start_s + fault.duration_s),
                                               fault.jitter_s, np.random.default_rng((sc.seed, 12, i, idx)), watch))
                elif k in ("sensor_latency", "actuation_delay"):
                    dev = self.stack.fleet.devices[target]
                    chosen = (("mnav", dev.mnav), ("encoder", dev.encoder)) if k == "sensor_latency" \
                        else (("pwm", dev.maestro),)
                    for j, (name, device) in enumerate(chosen):
                        line = lines.get((target, name))
                        if line is None:
                            line = lines[(target, name)] = (DelayedSensor(device, now) if name != "pwm"
                                                            else DelayedActuator(device, now))
                            (self.actuators if name == "pwm" else self.sensors).append(line)
                        delay = Delay([(_us(fault.start_s), _us(fault.start_s + fault.duration_s))],
                                      _us(fault.latency_s), fault.jitter_s,
                                      np.random.default_rng((sc.seed, 13, i, idx, j)))
                        line.line.delays.append(delay)
                        watch.delays.append((name, delay))
        self._treated: dict[tuple[int, str], set[bytes]] = {}   # per fault and port: the frames it has treated
        self._next_event_us: dict[int, int] = {}
        self._captured: list[bytes] = []         # the leader's own frames, for the replay attack
        self._spoofer = MavCodec(1)              # unsigned: the attacker has no key
        network = self.stack.network
        send = network.send

        def capture(sender: str, frame: bytes) -> None:
            if sender == "leader" and len(self._captured) < 200:
                self._captured.append(frame)
            send(sender, frame)
        network.send = capture

    @property
    def timing(self) -> bool:
        """Whether a fault acts between the control ticks (a timing fault)."""
        return any(f.kind in TIMING_FAULT_KINDS for f in self.scenario.faults)

    def _span_us(self, fault: FaultSpec) -> tuple[int, int]:
        """When the fault starts and ends (a loop_stall: its last stall's end), us."""
        if fault.kind in TIMING_FAULT_KINDS:
            return _us(fault.start_s), _us(fault.end_s(self.scenario.duration_s))
        return int(fault.start_s * 1e6), int((fault.start_s + fault.duration_s) * 1e6)

    # -- between the ticks (the timing faults) ----------------------------------------------------

    def after_sense(self, t_us: int) -> None:
        """The sensors' bytes sent at ``t_us`` onto their delay lines."""
        for sensor in self.sensors:
            sensor.pull(t_us)

    def deliver(self, t_us: int) -> None:
        """The delayed PWM bytes due by ``t_us`` to their Maestros."""
        for actuator in self.actuators:
            actuator.deliver(t_us)

    # -- per tick -------------------------------------------------------------------------------

    def before_tick(self, t_us: int) -> None:
        """Apply every fault active at ``t_us`` (before the devices sense and the robots run).
        Faults that hold a device in a state (no fix, silent, stuck, unplugged, manual) compose:
        the device is in it while any of them acts."""
        held: dict[tuple[str, str], bool] = {}
        for i, fault in enumerate(self.scenario.faults):
            start, end = int(fault.start_s * 1e6), int((fault.start_s + fault.duration_s) * 1e6)
            active = start <= t_us < end
            targets = [fault.target] if fault.target else [f.name for f in self.scenario.followers]
            for name in targets:
                if fault.kind in DEVICE_EFFECT:
                    held[(name, fault.kind)] = held.get((name, fault.kind), False) or active
                    self._read_device(self._watch[(i, name)], t_us, start, end)
                else:
                    self._apply(i, fault, name, t_us, active)
        for (name, kind), on in held.items():
            dev = self.stack.fleet.devices[name]
            if kind == "gps_loss":
                dev.mnav.emulator.gps_available = not on
            elif kind == "imu_loss":
                dev.mnav.silent = on
            elif kind == "encoder_stuck":
                dev.encoder.stuck = on
            elif kind == "actuator_link_loss":
                dev.maestro.connected = not on
            else:
                dev.mnav.emulator.manual_override = on

    def _read_device(self, w: Watch, t_us: int, start_us: int, end_us: int) -> None:
        """A device fault's counter at its first tick and at the first tick after it."""
        if w.device0 is None and t_us >= start_us:
            w.device0 = self._device_count(w)
        if w.device1 is None and t_us >= end_us:
            w.device1 = self._device_count(w)

    def _device_count(self, w: Watch) -> int:
        return DEVICE_EFFECT[w.fault.kind][1](self.stack.fleet.devices[w.target], self.stack.runtimes[w.target])

    def finish(self) -> None:
        """At the run's end: a device fault still acting is read where the run stopped."""
        for w in self.watches:
            if w.fault.kind in DEVICE_EFFECT and w.device0 is not None and w.device1 is None:
                w.device1 = self._device_count(w)

    def _due(self, i: int, name: str, t_us: int, rate_hz: float) -> bool:
        """Whether an event of fault ``i`` on ``name`` is due: ``rate_hz`` on absolute deadlines
        (at the ticks' granularity; no burst to catch up after a gap)."""
        key = hash((i, name))
        nxt = self._next_event_us.get(key, t_us)
        if t_us < nxt:
            return False
        period = int(1e6 / rate_hz)
        self._next_event_us[key] = nxt + period if nxt + period > t_us else t_us + period
        return True

    def _apply(self, i: int, fault: FaultSpec, name: str, t_us: int, active: bool) -> None:
        if not active:
            return
        dev = self.stack.fleet.devices[name]
        port = self.stack.network.ports[name]
        counts = self._watch[(i, name)].counts
        k = fault.kind
        if k == "radio_blackout":
            counts["dropped"] = counts.get("dropped", 0) + len(port._inbox)
            port._inbox.clear()
        elif k in ("latency_spike", "radio_loss"):
            # each frame treated once by this fault, known by its bytes (not by id(): CPython
            # reuses the ids of frames gone for new ones)
            treated = self._treated.setdefault((i, name), set())
            out = []
            for arrival, frame in port._inbox:
                key = bytes(frame)
                if key in treated:
                    out.append((arrival, frame))
                    continue
                treated.add(key)
                if k == "latency_spike":
                    counts["delayed"] = counts.get("delayed", 0) + 1
                    out.append((arrival + int(fault.latency_s * 1e6), frame))
                else:
                    counts["frames"] = counts.get("frames", 0) + 1
                    if self.rng.random() < fault.loss_fraction:
                        counts["dropped"] = counts.get("dropped", 0) + 1
                    else:
                        out.append((arrival, frame))
            self._treated[(i, name)] = {bytes(f) for _, f in out} & treated
            port._inbox = type(port._inbox)(sorted(out, key=lambda e: e[0]))
        elif k == "leader_spoof" and self._due(i, name, t_us, fault.rate_hz):
            fake = LeaderState(t_us, 20.0, -20.0, 0.0, 5.0, 0.0, 0.0)
            msg = leader_msgs.follow_target(fake, self.stack.fleet.configs[name]["robot"]["origin"],
                                            0.5 * self.scenario.plant.length_m)
            self.stack.network.inject(self._spoofer.encode(msg), to=name)
            if self._captured:                   # and a genuine signed frame of seconds ago, replayed
                self.stack.network.inject(self._captured[int(self.rng.integers(len(self._captured)))], to=name)
            counts["bursts"] = counts.get("bursts", 0) + 1
        elif k == "encoder_glitch" and self._due(i, name, t_us, fault.rate_hz):
            steps = int(self.rng.integers(-64, 65)) or 1
            dev.encoder.inject(encode_events([InputEvent.at(t_us, EV_REL, REL_X, steps),
                                              InputEvent.at(t_us, EV_SYN, SYN_REPORT, 0)]))
            counts["bursts"] = counts.get("bursts", 0) + 1
        elif k == "mnav_garbage" and self._due(i, name, t_us, fault.rate_hz):
            dev.mnav.inject(self.rng.integers(0, 256, 40, dtype=np.uint8).tobytes())
            counts["bursts"] = counts.get("bursts", 0) + 1

    # -- what happened ----------------------------------------------------------------------------

    def after_tick(self, t_us: int) -> None:
        for w in self.watches:
            f = w.fault
            start, end = self._span_us(f)
            if t_us < start or t_us > end + int(WATCH_AFTER_S * 1e6):
                continue
            runtime = self.stack.runtimes[w.target]
            d = runtime.robot.supervisor.decision
            action = "manual" if d.mode == "manual" else d.action
            counter = self._counter(w, runtime)
            if w.counter0 is None:
                w.counter0 = counter
            if action == "manual":
                w.manual = True
            elif SEVERITY[action] > SEVERITY[w.worst]:
                w.worst = action
            if w.detected_us is None and (action != "run" or counter > w.counter0):
                w.detected_us = t_us
            if t_us >= end and w.recovered_us is None and action == "run" and (w.worst != "run" or w.manual):
                w.recovered_us = t_us
            w.last_action = action
            w.refused = counter - (w.counter0 or 0)

    @staticmethod
    def _counter(w: Watch, runtime) -> int:
        k = w.fault.kind
        if k == "leader_spoof":
            link = runtime.robot.link
            dec = sum(d.counters.unsigned_rejected + d.counters.bad_signature + d.counters.replayed
                      for d in runtime.robot.session.decoders.values())
            return link.rejected + dec
        if k in ("encoder_stuck", "encoder_glitch"):
            return runtime.nav.counters.rejected.get("wheel_speed", 0) + runtime.nav.counters.speed_reacquisitions
        if k == "mnav_garbage":
            c = runtime.mnav.decoder.counters
            return c.resyncs + c.garbage_bytes + c.checksum_errors
        if k in ("loop_stall", "tick_jitter"):
            return runtime.loop.stats["control"].skipped
        return 0

    def report(self) -> list[dict[str, Any]]:
        self.finish()
        radio_hz = self.scenario.radio.rate_hz if self.scenario.radio is not None else 0.0
        out = []
        for w in self.watches:
            f = w.fault
            end_us = self._span_us(f)[1]
            if w.manual:
                behaviour = "manual"
            elif f.kind == "leader_spoof" and w.worst == "run" and w.refused > 0:
                behaviour = "reject"
            else:
                behaviour = "continue" if w.worst == "run" else w.worst
            want = expected(f)
            out.append({"kind": f.kind, "target": w.target, "start_s": f.start_s, "duration_s": f.duration_s,
                        "detected_after_s": None if w.detected_us is None else w.detected_us * 1e-6 - f.start_s,
                        "action": behaviour, "expected": sorted(want), "as_expected": behaviour in want,
                        "recovered_after_s": None if w.recovered_us is None else (w.recovered_us - end_us) * 1e-6,
                        "refused": w.refused, "applied": (applied := w.applied()),
                        "effect_problem": effect_problem(f, applied, FRAME_RATE_HZ, radio_hz)})
        return out
