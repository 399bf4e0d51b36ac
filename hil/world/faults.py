"""Fault injection in full-stack HIL (the scenario's ``[[faults]]``): each fault acts where it
would on the fleet -- on a device, on a robot's modem, on the radio channel, on a cable, on
when a robot's loop gets the processor -- never inside a robot's runtime, which finds out as it
would on the road. ``target`` names one robot; empty, every follower. What each fault did, as
the robot and its devices saw it, and whether the robot behaved as documented, is
``firmware_py.hil.run.fault_report``'s.

| kind | what acts | how |
|---|---|---|
| ``radio_blackout`` | the target's modem | hears nothing (every frame due while it acts is lost) |
| ``latency_spike`` | the target's modem | every frame due while it acts is heard ``latency_s`` later |
| ``radio_loss`` | the target's modem | every frame due while it acts is lost with ``loss_fraction`` |
| ``leader_spoof`` | an attacker on the channel | unsigned FOLLOW_TARGETs "from the leader" 20 m off, and old signed frames replayed, at ``rate_hz`` |
| ``gps_loss`` | the target's GPS receiver | no fix (the MNAV's GPS block reads zeros) |
| ``imu_loss`` | the target's MNAV | silent |
| ``encoder_stuck`` | the target's encoder line | no edges while the wheel turns |
| ``encoder_glitch`` | the target's encoder line | bursts of counts (-64 .. 64) at ``rate_hz`` |
| ``actuator_link_loss`` | the target's PWM controller | its USB link unplugged: writes refused |
| ``mnav_garbage`` | the target's MNAV line | 40-byte bursts of noise in the stream at ``rate_hz`` |
| ``manual_override`` | the target's R/C | the manual switch on |
| ``loop_stall`` | the target's processor | its loop does not run for ``duration_s`` (every ``period_s`` until ``until_s``); its devices keep sending, its outputs stop (the Maestro holds the last pulses, its radio is silent); it wakes once at the stall's end |
| ``tick_jitter`` | the target's processor | each wake of its loop late by a draw of mean ``jitter_s`` (``firmware_py.hil.world.wakes``) |
| ``sensor_latency`` | the target's sensor lines | the MNAV's and the encoder's bytes reach it ``latency_s`` (+ exponential ``jitter_s``) later, in order |
| ``actuation_delay`` | the target's PWM line | its PWM bytes reach its Maestro ``latency_s`` (+ exponential ``jitter_s``) later, in order |

Every fault acts through one call or state of the thing it acts on (a modem's impairment, a
device's state or its ``inject``, a wake's stall or jitter, a delay line), so that a device that
ignores a fault is one change away (the tests make each do so and see the verdict fail). What
the injector did is counted (``counts``, per fault and target: frames it dropped, delayed or
treated, bursts, ...) and reported beside what the robots saw, never judged.

Faults that hold a device in a state compose: two ``gps_loss`` on one robot leave it without a
fix while either acts. The timing faults act between the control ticks: every robot's loop runs
at its own wakes (``firmware_py.hil.world.wakes``); the devices' bytes go through
``DelayLine``s (the stack pulls the sensors' bytes after each sense; the Maestro gets its
delayed bytes at their arrival). ``firmware_py.hil.run.fullstack.FullStack`` runs the wakes and
the deliveries in time order. Every random draw comes from the scenario's seed, one stream per
fault, target and device.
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
from firmware_py.drivers.radio.mavlink import MavCodec
from firmware_py.hil.scenario import FaultSpec, Scenario
from firmware_py.hil.world.wakes import Jitter, Stall, truncated_rate
from firmware_py.kernel.messages import LeaderState
from firmware_py.onboard.link import leader as leader_msgs

# the faults that hold a device in a state while they act
HELD_KINDS = ("gps_loss", "imu_loss", "encoder_stuck", "actuator_link_loss", "manual_override")
RADIO_KINDS = ("radio_blackout", "latency_spike", "radio_loss")
EVENT_KINDS = ("leader_spoof", "encoder_glitch", "mnav_garbage")
GARBAGE_BYTES = 40          # an mnav_garbage burst
GLITCH_MAX_COUNTS = 64      # an encoder_glitch burst: a report of up to this many counts either way


def _us(t_s: float) -> int:
    return int(round(t_s * 1e6))


def span_us(fault: FaultSpec, run_s: float) -> tuple[int, int]:
    """When the fault starts and ends (a loop_stall: its last stall's end), world us."""
    return _us(fault.start_s), _us(fault.end_s(run_s))


def targets(fault: FaultSpec, scenario: Scenario) -> list[str]:
    """The robots a fault acts on: its target, or every follower."""
    return [fault.target] if fault.target else [f.name for f in scenario.followers]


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

    @property
    def next_due_us(self) -> int | None:
        return self._queue[0][0] if self._queue else None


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

    @property
    def next_due_us(self) -> int | None:
        return self.line.next_due_us

    def deliver(self, t_us: int) -> None:
        for due, data in self.line.pop_due(t_us):
            self._maestro.advance_to(due)
            self._sink(data)


# -- the injector ---------------------------------------------------------------------------------

@dataclass
class Part:
    """One fault on one robot, as the injector holds it: its timing parts and what it did."""

    fault: FaultSpec
    target: str
    jitter: Jitter | None = None
    stalls: list[Stall] = field(default_factory=list)
    delays: list[tuple[str, Delay]] = field(default_factory=list)
    counts: dict[str, Any] = field(default_factory=dict)

    def injected(self) -> dict[str, Any]:
        """What the injector did (never a verdict): its counts, and a timing fault's parts."""
        k = self.fault.kind
        if k == "loop_stall":
            return {"stalls": sum(s.held > 0 for s in self.stalls), "stalled_s": sum(s.held_us for s in self.stalls) / 1e6}
        if k == "tick_jitter":
            samples = self.jitter.samples if self.jitter is not None else []
            return {"wakes": len(samples), **_mean_max(samples, "late_s")}
        if k in ("sensor_latency", "actuation_delay"):
            every = [s for _, d in self.delays for s in d.samples]
            return {"chunks": len(every), **_mean_max(every, "delay_s"),
                    "by_device": {name: {"chunks": len(d.samples), **_mean_max(d.samples, "delay_s")}
                                  for name, d in self.delays}}
        return dict(self.counts)


def _mean_max(samples_us: list[int], key: str) -> dict[str, float | None]:
    if not samples_us:
        return {f"{key}_mean": None, f"{key}_max": None}
    return {f"{key}_mean": float(np.mean(samples_us)) / 1e6, f"{key}_max": max(samples_us) / 1e6}


@dataclass
class FaultInjector:
    scenario: Scenario
    stack: Any                                   # firmware_py.hil.run.fullstack.FullStack
    rng: np.random.Generator = field(init=False)
    parts: dict[tuple[int, str], Part] = field(default_factory=dict)   # (fault index, target)
    sensors: list[DelayedSensor] = field(default_factory=list)
    actuators: dict[str, DelayedActuator] = field(default_factory=dict)     # per robot

    def __post_init__(self) -> None:
        self.rng = np.random.default_rng((self.scenario.seed, 11))
        sc = self.scenario
        robots = list(self.stack.runtimes)
        lines: dict[tuple[str, str], DelayedSensor | DelayedActuator] = {}
        now = self.stack.clock.now_us
        cap_s = 1.0 / sc.control_rate_hz
        timed: set[str] = set()
        for i, fault in enumerate(sc.faults):
            if fault.kind == "process_kill":
                raise ValueError(f"{sc.source}: process_kill kills a robot's process: run with --realtime")
            for target in targets(fault, sc):
                part = self.parts[(i, target)] = Part(fault, target)
                k, idx = fault.kind, robots.index(target)
                if k in ("loop_stall", "tick_jitter"):
                    wakes = self.stack.wakes[target]
                    timed.add(target)
                    if k == "loop_stall":
                        part.stalls = [Stall(_us(a), _us(b)) for a, b in fault.windows_s(sc.duration_s)]
                        wakes.stalls += part.stalls
                    else:
                        part.jitter = Jitter(_us(fault.start_s), _us(fault.start_s + fault.duration_s),
                                             truncated_rate(fault.jitter_s, cap_s),
                                             np.random.default_rng((sc.seed, 12, i, idx)))
                        wakes.jitters.append(part.jitter)
                elif k in ("sensor_latency", "actuation_delay"):
                    dev = self.stack.fleet.devices[target]
                    chosen = (("mnav", dev.mnav), ("encoder", dev.encoder)) if k == "sensor_latency" \
                        else (("pwm", dev.maestro),)
                    for j, (name, device) in enumerate(chosen):
                        line = lines.get((target, name))
                        if line is None:
                            line = lines[(target, name)] = (DelayedSensor(device, now) if name != "pwm"
                                                            else DelayedActuator(device, now))
                            if name == "pwm":
                                self.actuators[target] = line
                            else:
                                self.sensors.append(line)
                        delay = Delay([(_us(fault.start_s), _us(fault.start_s + fault.duration_s))],
                                      _us(fault.latency_s), fault.jitter_s,
                                      np.random.default_rng((sc.seed, 13, i, idx, j)))
                        line.line.delays.append(delay)
                        part.delays.append((name, delay))
                elif k in RADIO_KINDS:
                    self.stack.network.ports[target].impairments.append(self._impairment(part, i, idx))
        for target in timed:                      # the first wakes again, with the faults that time them
            self.stack.wakes[target].plan()
        self._next_event_us: dict[tuple[int, str], int] = {}
        self._captured: list[bytes] = []         # the leader's own frames, for the replay attack
        self._spoofer = MavCodec(1)              # unsigned: the attacker has no key
        network = self.stack.network
        if network is not None and any(f.kind == "leader_spoof" for f in sc.faults):
            send = network.send

            def capture(sender: str, frame: bytes) -> None:
                if sender == "leader" and len(self._captured) < 200:
                    self._captured.append(frame)
                send(sender, frame)
            network.send = capture

    def _impairment(self, part: Part, i: int, idx: int) -> Callable[[int, bytes], int | None]:
        """What a radio fault does to each frame due at the target's modem while it acts."""
        f = part.fault
        start, end = _us(f.start_s), _us(f.start_s + f.duration_s)
        rng = np.random.default_rng((self.scenario.seed, 15, i, idx))
        counts = part.counts

        def impair(arrival_us: int, frame: bytes) -> int | None:
            if not start <= arrival_us < end:
                return arrival_us
            counts["frames"] = counts.get("frames", 0) + 1
            if f.kind == "latency_spike":
                counts["delayed"] = counts.get("delayed", 0) + 1
                return arrival_us + _us(f.latency_s)
            if f.kind == "radio_loss" and rng.random() >= f.loss_fraction:
                return arrival_us
            counts["dropped"] = counts.get("dropped", 0) + 1
            return None
        return impair

    # -- between the ticks (the timing faults) ----------------------------------------------------

    def after_sense(self, t_us: int) -> None:
        """The sensors' bytes sent at ``t_us`` onto their delay lines."""
        for sensor in self.sensors:
            sensor.pull(t_us)

    def deliveries(self) -> list[tuple[str, int]]:
        """(robot, when) of each robot's next delayed PWM bytes on their way."""
        return [(name, line.next_due_us) for name, line in self.actuators.items() if line.next_due_us is not None]

    def deliver(self, name: str, t_us: int) -> None:
        """Robot ``name``'s delayed PWM bytes due by ``t_us`` to its Maestro."""
        self.actuators[name].deliver(t_us)

    # -- per tick -------------------------------------------------------------------------------

    def before_tick(self, t_us: int) -> None:
        """Apply every fault active at ``t_us`` (before the devices sense and the robots run).
        Faults that hold a device in a state (no fix, silent, stuck, unplugged, manual) compose:
        the device is in it while any of them acts."""
        held: dict[tuple[str, str], bool] = {}
        for (i, name), part in self.parts.items():
            fault = part.fault
            active = _us(fault.start_s) <= t_us < _us(fault.start_s + fault.duration_s)
            if fault.kind in HELD_KINDS:
                held[(name, fault.kind)] = held.get((name, fault.kind), False) or active
            elif active and fault.kind in EVENT_KINDS and self._due(i, name, t_us, fault.rate_hz):
                self._event(part, t_us)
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

    def _due(self, i: int, name: str, t_us: int, rate_hz: float) -> bool:
        """Whether an event of fault ``i`` on ``name`` is due: ``rate_hz`` on absolute deadlines
        (at the ticks' granularity; no burst to catch up after a gap)."""
        key = (i, name)
        nxt = self._next_event_us.get(key, t_us)
        if t_us < nxt:
            return False
        period = int(1e6 / rate_hz)
        self._next_event_us[key] = nxt + period if nxt + period > t_us else t_us + period
        return True

    def _event(self, part: Part, t_us: int) -> None:
        """One burst of a spoof, a glitch or garbage, through the thing it acts on."""
        k, name, counts = part.fault.kind, part.target, part.counts
        dev = self.stack.fleet.devices[name]
        if k == "leader_spoof":
            fake = LeaderState(t_us, 20.0, -20.0, 0.0, 5.0, 0.0, 0.0)
            msg = leader_msgs.follow_target(fake, self.stack.fleet.configs[name]["robot"]["origin"],
                                            0.5 * self.scenario.plant.length_m)
            self.stack.network.inject(self._spoofer.encode(msg), to=name)
            frames = 1
            if self._captured:                   # and a genuine signed frame of seconds ago, replayed
                self.stack.network.inject(self._captured[int(self.rng.integers(len(self._captured)))], to=name)
                frames += 1
            counts["frames"] = counts.get("frames", 0) + frames
        elif k == "encoder_glitch":
            steps = int(self.rng.integers(-GLITCH_MAX_COUNTS, GLITCH_MAX_COUNTS + 1)) or 1
            stamp = dev.encoder.stamp_us(t_us)        # noise on the line: edges the kernel stamps now
            dev.encoder.inject(encode_events([InputEvent.at(stamp, EV_REL, REL_X, steps),
                                              InputEvent.at(stamp, EV_SYN, SYN_REPORT, 0)]))
        else:
            dev.mnav.inject(self.rng.integers(0, 256, GARBAGE_BYTES, dtype=np.uint8).tobytes())
        counts["bursts"] = counts.get("bursts", 0) + 1

    def injected(self) -> dict[tuple[int, str], dict[str, Any]]:
        """What the injector did, per (fault index, target)."""
        return {key: part.injected() for key, part in self.parts.items()}
