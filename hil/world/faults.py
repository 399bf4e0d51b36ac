"""Fault injection in full-stack HIL (the scenario's ``[[faults]]``) and what each fault did.

Every fault acts where it would on the fleet -- on a device's bytes, on the radio channel, on a
cable -- never inside a robot's runtime, which finds out as it would on the road. ``target``
names one robot; empty, every follower.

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

Behaviour as measured: the worst decision the target's supervisor took from the fault's start
to 5 s after its end (run < predict < controlled stop < stop; manual), ``reject`` for a spoof
whose frames were refused while it kept running. Detection: the first tick its supervisor left
"run" or a counter of the fault's kind moved (gated wheel speeds, refused frames, decoder
resyncs). Recovery: from the fault's end until it runs again.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Any

import numpy as np

from firmware_py.drivers.encoder.evdev import EV_REL, EV_SYN, REL_X, SYN_REPORT, InputEvent, encode_events
from firmware_py.onboard.link import leader as leader_msgs
from firmware_py.drivers.radio.mavlink import MavCodec
from firmware_py.kernel.messages import LeaderState
from firmware_py.hil.scenario import FaultSpec, Scenario

SEVERITY = {"run": 0, "predict": 1, "controlled_stop": 2, "stop": 3}
WATCH_AFTER_S = 5.0


def expected(fault: FaultSpec, dead_reckoning_s: float = 15.0, leader_stale_s: float = 1.0,
             leader_timeout_s: float = 3.0) -> set[str]:
    """The documented behaviour(s) of a fault (the table above)."""
    k, d = fault.kind, fault.duration_s
    if k == "radio_blackout":
        if d <= leader_stale_s:
            return {"continue", "predict"}
        return {"predict"} if d < leader_timeout_s else {"controlled_stop"}
    if k in ("latency_spike", "radio_loss", "encoder_stuck", "encoder_glitch", "mnav_garbage"):
        return {"continue"}
    if k == "leader_spoof":
        return {"reject"}
    if k == "gps_loss":
        return {"continue"} if d < dead_reckoning_s else {"stop"}
    if k in ("imu_loss", "actuator_link_loss"):
        return {"stop"}
    return {"manual"}


@dataclass
class Watch:
    """One fault on one robot: what its supervisor and counters did."""

    fault: FaultSpec
    target: str
    worst: str = "run"
    manual: bool = False
    detected_us: int | None = None
    recovered_us: int | None = None
    counter0: int | None = None
    last_action: str = "run"
    refused: int = 0


@dataclass
class FaultInjector:
    scenario: Scenario
    stack: Any                                   # firmware_py.hil.run.fullstack.FullStack
    rng: np.random.Generator = field(init=False)
    watches: list[Watch] = field(default_factory=list)

    def __post_init__(self) -> None:
        self.rng = np.random.default_rng((self.scenario.seed, 11))
        followers = [f.name for f in self.scenario.followers]
        for fault in self.scenario.faults:
            if fault.kind == "process_kill":
                raise ValueError(f"{self.scenario.source}: process_kill kills a robot's process: run with --realtime")
            for target in ([fault.target] if fault.target else followers):
                self.watches.append(Watch(fault, target))
        self._delayed: set[int] = set()
        self._seen: dict[str, int] = {}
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

    # -- per tick -------------------------------------------------------------------------------

    def before_tick(self, t_us: int) -> None:
        """Apply every fault active at ``t_us`` (before the devices sense and the robots run)."""
        for i, fault in enumerate(self.scenario.faults):
            start, end = int(fault.start_s * 1e6), int((fault.start_s + fault.duration_s) * 1e6)
            active = start <= t_us < end
            targets = [fault.target] if fault.target else [f.name for f in self.scenario.followers]
            for name in targets:
                self._apply(i, fault, name, t_us, active, start)

    def _due(self, i: int, name: str, t_us: int, rate_hz: float) -> bool:
        key = hash((i, name))
        nxt = self._next_event_us.get(key, t_us)
        if t_us < nxt:
            return False
        self._next_event_us[key] = t_us + int(1e6 / rate_hz)
        return True

    def _apply(self, i: int, fault: FaultSpec, name: str, t_us: int, active: bool, start_us: int) -> None:
        dev = self.stack.fleet.devices[name]
        port = self.stack.network.ports[name]
        k = fault.kind
        if k == "radio_blackout" and active:
            port._inbox.clear()
        elif k == "latency_spike" and active:
            delay = int(fault.latency_s * 1e6)
            for j, (arrival, frame) in enumerate(port._inbox):
                if id(frame) not in self._delayed:
                    self._delayed.add(id(frame))
                    port._inbox[j] = (arrival + delay, frame)
            port._inbox = type(port._inbox)(sorted(port._inbox, key=lambda e: e[0]))
        elif k == "radio_loss" and active:
            kept = [(a, f) for a, f in port._inbox if id(f) in self._delayed or self.rng.random() >= fault.loss_fraction]
            for _, f in kept:
                self._delayed.add(id(f))
            port._inbox = type(port._inbox)(kept)
        elif k == "leader_spoof" and active and self._due(i, name, t_us, fault.rate_hz):
            fake = LeaderState(t_us, 20.0, -20.0, 0.0, 5.0, 0.0, 0.0)
            msg = leader_msgs.follow_target(fake, self.stack.fleet.configs[name]["robot"]["origin"],
                                            0.5 * self.scenario.plant.length_m)
            self.stack.network.inject(self._spoofer.encode(msg), to=name)
            if self._captured:                   # and a genuine signed frame of seconds ago, replayed
                self.stack.network.inject(self._captured[int(self.rng.integers(len(self._captured)))], to=name)
        elif k == "gps_loss":
            dev.mnav.emulator.gps_available = not active
        elif k == "imu_loss":
            dev.mnav.silent = active
        elif k == "encoder_stuck":
            dev.encoder.stuck = active
        elif k == "encoder_glitch" and active and self._due(i, name, t_us, fault.rate_hz):
            steps = int(self.rng.integers(-64, 65)) or 1
            dev.encoder.inject(encode_events([InputEvent.at(t_us, EV_REL, REL_X, steps),
                                              InputEvent.at(t_us, EV_SYN, SYN_REPORT, 0)]))
        elif k == "actuator_link_loss":
            dev.maestro.connected = not active
        elif k == "mnav_garbage" and active and self._due(i, name, t_us, fault.rate_hz):
            dev.mnav.inject(self.rng.integers(0, 256, 40, dtype=np.uint8).tobytes())
        elif k == "manual_override":
            dev.mnav.emulator.manual_override = active

    # -- what happened ----------------------------------------------------------------------------

    def after_tick(self, t_us: int) -> None:
        for w in self.watches:
            f = w.fault
            start, end = int(f.start_s * 1e6), int((f.start_s + f.duration_s) * 1e6)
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
        if k in ("radio_loss", "latency_spike"):
            return 0
        return 0

    def report(self) -> list[dict[str, Any]]:
        out = []
        for w in self.watches:
            f = w.fault
            end_us = int((f.start_s + f.duration_s) * 1e6)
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
                        "refused": w.refused})
        return out
