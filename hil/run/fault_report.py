"""What each fault of a full-stack run did, as the robot and its devices saw it, and whether
the robot behaved as documented: the ``faults`` of a run's result.

Injection is ``firmware_py.hil.world.faults``'s; this module only watches. Every fault is
judged on what the *target* saw: a counter of its drivers, its estimator, its link or its loop,
or what its device received -- never on what the injector did (that is reported beside, as
``injected``). A device that ignores a fault leaves these unmoved and the fault's verdict fails.

| kind | documented behaviour | measured effect (at the robot or its device) | the effect is the configured one when |
|---|---|---|---|
| ``radio_blackout`` | <= 1 s: continue (or predict); up to 3 s: predict; longer: controlled stop, resume when heard again | leader states the link took while it acted, against its rate over the 10 s before | at most 10 % of that rate's states heard |
| ``latency_spike`` | continue (the predictor carries the leader) | the followed robot's state's age at the control ticks, before and until ``latency_s`` after the fault | its largest age at least 90 % of ``latency_s`` above the median before |
| ``radio_loss`` | continue | leader states the link took, against its rate before | the share missing within 0.05 (or four binomial sigmas) of ``loss_fraction`` |
| ``leader_spoof`` | reject (counted; the formation does not move) | frames the link and the MAVLink decoders refused | at least 90 % of ``rate_hz`` times the duration |
| ``gps_loss`` | <= the dead-reckoning bound (15 s): continue on dead reckoning; longer: stop | the MNAV driver's frames without a fix | at least 90 % of the MNAV's frames over the fault |
| ``imu_loss`` | stop (stays stopped: ``resume_imu`` off) | the MNAV driver's frames | at most 10 % of the MNAV's frames over the fault |
| ``encoder_stuck`` | continue (the wheel speeds are gated out; IMU and GPS carry the speed) | the encoder's reports, against their rate before | at most 10 % of that rate's reports |
| ``encoder_glitch`` | continue (gated out) | the wheel speeds the filter refused (and its speed reacquisitions), beyond their rate before | at least ``GLITCH_SEEN`` of the bursts |
| ``actuator_link_loss`` | stop (stays stopped: ``resume_actuator`` off) | the PWM writes that failed | at least 90 % of the control ticks over the fault |
| ``mnav_garbage`` | continue (the decoder resynchronises) | bytes the MNAV decoder dropped | at least 90 % of the bytes injected at ``rate_hz`` |
| ``manual_override`` | manual at once; the mode resumes when it is off | the control ticks the MNAV driver read the switch on | at least 90 % of them |
| ``loop_stall`` | <= 1 s: continue (the formation recovers); longer: stop (controlled or not) | the control periods the loop skipped | at least 90 % of the periods the stalls span (less the one it runs at each stall's end) |
| ``tick_jitter`` | continue | the control task's lateness as the loop measured it | its mean within 25 % of ``jitter_s`` |
| ``sensor_latency`` | continue | the newest encoder edge's age when the control task read it | its median at least 90 % of ``latency_s`` above the median before |
| ``actuation_delay`` | continue (how well the formation holds is the delay margin's question) | each PWM write's arrival at the Maestro (the device's clock) after the robot wrote it | the median at least 90 % of ``latency_s`` |

Behaviour as measured: the worst decision the target's supervisor took from the fault's start
to 5 s after its end (run < predict < controlled stop < stop; manual), ``reject`` for a spoof
whose frames were refused while it kept running. Detection: the first tick its supervisor left
"run", or the measured effect's counter moved beyond its rate before the fault. Recovery: from
the fault's end until the supervisor runs again. A loop_stall's end is its last stall's.
"""

from __future__ import annotations

import math
from collections.abc import Callable
from dataclasses import dataclass, field
from typing import Any

import numpy as np

from firmware_py.drivers.mnav.codec import FRAME_RATE_HZ
from firmware_py.estimator import leader_predictor
from firmware_py.hil.scenario import FaultSpec, Scenario
from firmware_py.hil.world.faults import GARBAGE_BYTES, span_us, targets

SEVERITY = {"run": 0, "predict": 1, "controlled_stop": 2, "stop": 3}
WATCH_AFTER_S = 5.0
BEFORE_S = 10.0                      # the rates a fault's effect is set against: over this long before it
LONGEST_HARMLESS_STALL_S = 1.0       # loop_stall: up to this long the formation recovers
EFFECT_SHARE = 0.9                   # of what a fault should have done, the share the robot must have seen
MISSING_SHARE = 0.1                  # of what a silencing fault removes, the share that may still come
LOSS_TOLERANCE = 0.05                # radio_loss: |measured - configured| at most this (or 4 binomial sigmas)
JITTER_TOLERANCE = 0.25              # tick_jitter: the measured mean within this share of the configured
GLITCH_SEEN = 0.5                    # encoder_glitch: of the bursts, the share the filter must have refused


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


# -- what the target shows, per tick ---------------------------------------------------------------

def _refused(rt) -> float:
    dec = sum(d.counters.unsigned_rejected + d.counters.bad_signature + d.counters.replayed
              for d in rt.robot.session.decoders.values())
    return float(rt.robot.link.rejected + dec)


def _leader_age_s(rt) -> float:
    age = leader_predictor.age_s(rt.robot.predictor, rt.clock.now_us())
    return age if math.isfinite(age) else math.nan


def _late_us(rt) -> tuple[int, float]:
    """The control task's runs so far and the lateness of its newest run (us)."""
    st = rt.loop.stats["control"]
    return st.runs, (float(st.late_us.last(1)[0]) if st.runs else math.nan)


PROBES: dict[str, Callable[[Any], Any]] = {
    "radio_blackout": lambda rt: (float(rt.robot.link.received), _leader_age_s(rt)),
    "latency_spike": lambda rt: (float(rt.robot.link.received), _leader_age_s(rt)),
    "radio_loss": lambda rt: float(rt.robot.link.received),
    "leader_spoof": _refused,
    "gps_loss": lambda rt: float(rt.mnav.decoder.no_fix_frames),
    "imu_loss": lambda rt: float(rt.mnav.decoder.counters.frames),
    "encoder_stuck": lambda rt: float(rt.encoder.counters.frames),
    "encoder_glitch": lambda rt: float(rt.nav.counters.rejected.get("wheel_speed", 0) + rt.nav.counters.speed_reacquisitions),
    "actuator_link_loss": lambda rt: float(rt.actuators.counters.write_failures),
    "mnav_garbage": lambda rt: float(rt.mnav.decoder.counters.garbage_bytes),
    "manual_override": lambda rt: float(rt.mnav.manual_override),
    "loop_stall": lambda rt: float(rt.loop.stats["control"].skipped),
    "tick_jitter": _late_us,
    "sensor_latency": lambda rt: math.nan if rt.encoder_report_age_us is None else float(rt.encoder_report_age_us),
    "actuation_delay": lambda rt: None,          # read from the wire's two ends at the report
}
# the kinds whose probe is a counter that moves when the fault acts (detection)
COUNTERS = ("leader_spoof", "gps_loss", "encoder_glitch", "actuator_link_loss", "mnav_garbage", "loop_stall")


@dataclass
class Watch:
    """One fault on one robot: what its supervisor did and what its probe read, per tick."""

    fault: FaultSpec
    target: str
    index: int
    start_us: int
    end_us: int
    worst: str = "run"
    manual: bool = False
    detected_us: int | None = None
    recovered_us: int | None = None
    t_us: list[int] = field(default_factory=list)
    values: list[Any] = field(default_factory=list)
    late_us: list[float] = field(default_factory=list)          # tick_jitter: each control run's lateness
    last_runs: int | None = None

    def window(self, lo_us: int, hi_us: int) -> list[Any]:
        return [v for t, v in zip(self.t_us, self.values) if lo_us <= t < hi_us]


class FaultWatcher:
    """Watches every fault on every target of a one-process full-stack run (``after_tick``)
    and reports each (``report``)."""

    def __init__(self, scenario: Scenario, stack) -> None:
        self.scenario, self.stack = scenario, stack
        self.watches: list[Watch] = []
        for i, fault in enumerate(scenario.faults):
            start, end = span_us(fault, scenario.duration_s)
            for target in targets(fault, scenario):
                self.watches.append(Watch(fault, target, i, start, end))

    def _horizon_us(self, w: Watch) -> int:
        extra = w.fault.latency_s if w.fault.kind == "latency_spike" else 0.0
        return w.end_us + int((max(WATCH_AFTER_S, extra) + 0.1) * 1e6)

    def after_tick(self, t_us: int) -> None:
        for w in self.watches:
            if t_us < w.start_us - int(BEFORE_S * 1e6) or t_us > self._horizon_us(w):
                continue
            rt = self.stack.runtimes[w.target]
            value = PROBES[w.fault.kind](rt)
            if w.fault.kind == "tick_jitter":
                runs, late = value
                if w.last_runs is not None and runs > w.last_runs and w.start_us <= t_us < w.end_us:
                    w.late_us.extend(rt.loop.stats["control"].late_us.last(runs - w.last_runs).tolist())
                w.last_runs = runs
                value = late
            w.t_us.append(t_us)
            w.values.append(value)
            if t_us < w.start_us or t_us > w.end_us + int(WATCH_AFTER_S * 1e6):
                continue
            d = rt.robot.supervisor.decision
            action = "manual" if d.mode == "manual" else d.action
            if action == "manual":
                w.manual = True
            elif SEVERITY[action] > SEVERITY[w.worst]:
                w.worst = action
            if w.detected_us is None and (action != "run" or self._moved(w, t_us)):
                w.detected_us = t_us
            if t_us >= w.end_us and w.recovered_us is None and action == "run" and (w.worst != "run" or w.manual):
                w.recovered_us = t_us

    def _moved(self, w: Watch, t_us: int) -> bool:
        """A counter of the fault's kind moved beyond its rate before the fault."""
        if w.fault.kind not in COUNTERS:
            return False
        base = _at(w, w.start_us)
        rate = _rate(w)
        return base is not None and w.values[-1] - base > rate * (t_us - w.start_us) * 1e-6 + 0.5

    # -- the report -----------------------------------------------------------------------------

    def effect(self, w: Watch) -> tuple[dict[str, Any], str | None]:
        """The fault's effect as the target saw it, and why it is not the configured one (or None)."""
        f, k, d = w.fault, w.fault.kind, w.fault.duration_s
        during = _delta(w, w.start_us, w.end_us)
        if k in ("radio_blackout", "radio_loss", "encoder_stuck"):
            rate = _rate(w)
            want = rate * d
            effect = {"heard": during, "rate_before_per_s": rate, "expected_without_the_fault": want}
            if k == "radio_blackout":
                ages = [a for _, a in w.window(w.start_us, w.end_us) if math.isfinite(a)]
                effect["leader_age_max_s"] = max(ages) if ages else None
            if not want:
                return effect, f"{k}: the robot heard nothing before the fault to measure it against"
            if k == "radio_loss":
                lost = 1.0 - during / want
                effect["loss_fraction"] = lost
                tol = max(LOSS_TOLERANCE, 4.0 * (f.loss_fraction * (1.0 - f.loss_fraction) / want) ** 0.5)
                if abs(lost - f.loss_fraction) > tol:
                    return effect, f"radio_loss: the robot missed {lost:.3f} of its leader's states, configured {f.loss_fraction:g}"
                return effect, None
            if during is None or during > MISSING_SHARE * want:
                return effect, f"{k}: {during} heard in {d:g} s, at most {MISSING_SHARE * want:.0f} expected"
            return effect, None
        if k == "latency_spike":
            before = [a for _, a in w.window(w.start_us - int(BEFORE_S * 1e6), w.start_us) if math.isfinite(a)]
            after = [a for _, a in w.window(w.start_us, w.end_us + int((f.latency_s + 0.1) * 1e6)) if math.isfinite(a)]
            base = float(np.median(before)) if before else None
            top = max(after) if after else None
            effect = {"leader_age_before_s": base, "leader_age_max_s": top}
            if base is None or top is None or top - base < EFFECT_SHARE * f.latency_s:
                return effect, f"latency_spike: the leader's state at most {top} s old, {base} s before"
            return effect, None
        if k in ("leader_spoof", "gps_loss", "actuator_link_loss", "mnav_garbage"):
            per_s = {"leader_spoof": f.rate_hz, "gps_loss": FRAME_RATE_HZ,
                     "actuator_link_loss": self.scenario.control_rate_hz, "mnav_garbage": f.rate_hz * GARBAGE_BYTES}[k]
            name = {"leader_spoof": "frames_refused", "gps_loss": "frames_without_fix",
                    "actuator_link_loss": "writes_failed", "mnav_garbage": "bytes_dropped"}[k]
            if k == "leader_spoof":          # refused as they arrive, just after each burst
                during = _delta(w, w.start_us, w.end_us + 500_000)
            effect = {name: during}
            if during is None or during < EFFECT_SHARE * per_s * d:
                return effect, f"{k}: {name} {during} in {d:g} s, expected about {per_s * d:.0f}"
            return effect, None
        if k == "imu_loss":
            want = FRAME_RATE_HZ * d
            effect = {"imu_frames_read": during, "expected_without_the_fault": want}
            if during is None or during > MISSING_SHARE * want:
                return effect, f"imu_loss: {during} MNAV frames read in {d:g} s, at most {MISSING_SHARE * want:.0f} expected"
            return effect, None
        if k == "encoder_glitch":
            excess = None if during is None else during - _rate(w) * d
            effect = {"wheel_speeds_refused": during, "beyond_the_rate_before": excess}
            if excess is None or excess < GLITCH_SEEN * f.rate_hz * d:
                return effect, f"encoder_glitch: {excess} wheel speeds refused beyond the usual, expected {GLITCH_SEEN * f.rate_hz * d:.0f}"
            return effect, None
        if k == "manual_override":
            on = w.window(w.start_us, w.end_us)
            share = float(np.mean(on)) if on else 0.0
            effect = {"ticks_on_manual_share": share}
            if share < EFFECT_SHARE:
                return effect, f"manual_override: the switch read on at {share:.2f} of the ticks"
            return effect, None
        if k == "loop_stall":
            windows = f.windows_s(self.scenario.duration_s)
            periods = sum(max(int(round((b - a) * self.scenario.control_rate_hz)) - 1, 0) for a, b in windows)
            skipped = _delta(w, w.start_us, w.end_us + 100_000)
            effect = {"control_periods_skipped": skipped, "periods_stalled": periods}
            if skipped is None or skipped < EFFECT_SHARE * periods:
                return effect, f"loop_stall: the loop skipped {skipped} control periods, the stalls span {periods}"
            return effect, None
        if k == "tick_jitter":
            mean_s = float(np.mean(w.late_us)) * 1e-6 if w.late_us else None
            effect = {"control_runs": len(w.late_us), "late_s_mean": mean_s}
            if mean_s is None or abs(mean_s - f.jitter_s) > JITTER_TOLERANCE * f.jitter_s:
                return effect, f"tick_jitter: the control task ran {mean_s} s late on average, configured {f.jitter_s:g} s"
            return effect, None
        if k == "sensor_latency":
            before = [a for a in _values(w, w.start_us - int(BEFORE_S * 1e6), w.start_us) if math.isfinite(a)]
            inside = [a for a in _values(w, w.start_us + int(f.latency_s * 1e6), w.end_us) if math.isfinite(a)]
            base = float(np.median(before)) * 1e-6 if before else None
            got = float(np.median(inside)) * 1e-6 if inside else None
            effect = {"encoder_age_before_s": base, "encoder_age_s": got}
            if base is None or got is None or got - base < EFFECT_SHARE * f.latency_s:
                return effect, f"sensor_latency: the encoder's reports {got} s old, {base} s before"
            return effect, None
        if k == "actuation_delay":
            delays = self._wire_delays(w)
            got = float(np.median(delays)) * 1e-6 if delays else None
            effect = {"writes": len(delays), "arrival_after_write_s_median": got}
            if got is None or got < EFFECT_SHARE * f.latency_s:
                return effect, f"actuation_delay: the Maestro got the writes {got} s after they were made"
            return effect, None
        return {}, None

    def _wire_delays(self, w: Watch) -> list[int]:
        """Each PWM write the robot made while the fault acted, to its arrival at the Maestro,
        us: the k-th write is the k-th arrival (the line keeps order and loses nothing)."""
        wire = self.stack.wires[w.target, "pwm"]
        maestro = self.stack.fleet.devices[w.target].maestro
        writes, arrivals = list(wire.written_us), list(maestro.arrivals_us)
        shift = (wire.writes - len(writes)) - (maestro.arrivals - len(arrivals))   # first kept write's arrival index
        out = []
        for k, t in enumerate(writes):
            j = k + shift
            if w.start_us <= t < w.end_us and 0 <= j < len(arrivals):
                out.append(arrivals[j] - t)
        return out

    def report(self, injected: dict[tuple[int, str], dict[str, Any]]) -> list[dict[str, Any]]:
        out = []
        for w in self.watches:
            f = w.fault
            if w.manual:
                behaviour = "manual"
            elif f.kind == "leader_spoof" and w.worst == "run" and (_delta(w, w.start_us, w.end_us + 500_000) or 0) > 0:
                behaviour = "reject"
            else:
                behaviour = "continue" if w.worst == "run" else w.worst
            want = expected(f)
            effect, problem = self.effect(w)
            out.append({"kind": f.kind, "target": w.target, "start_s": f.start_s, "duration_s": f.duration_s,
                        "detected_after_s": None if w.detected_us is None else w.detected_us * 1e-6 - f.start_s,
                        "action": behaviour, "expected": sorted(want), "as_expected": behaviour in want,
                        "recovered_after_s": None if w.recovered_us is None else (w.recovered_us - w.end_us) * 1e-6,
                        "effect": effect, "effect_problem": problem, "injected": injected.get((w.index, w.target), {})})
        return out


def _at(w: Watch, t_us: int) -> float | None:
    """The probe's value at the first tick at or after ``t_us``."""
    for t, v in zip(w.t_us, w.values):
        if t >= t_us:
            return v[0] if isinstance(v, tuple) else v
    return None


def _values(w: Watch, lo_us: int, hi_us: int) -> list[float]:
    return [v[0] if isinstance(v, tuple) else v for v in w.window(lo_us, hi_us)]


def _delta(w: Watch, lo_us: int, hi_us: int) -> float | None:
    """How far the probe's counter moved from ``lo_us`` to ``hi_us``."""
    a, b = _at(w, lo_us), _at(w, hi_us)
    if a is None:
        return None
    if b is None:                                   # the run ended first: where it stopped
        b = w.values[-1][0] if isinstance(w.values[-1], tuple) else w.values[-1]
    return b - a


def _rate(w: Watch) -> float:
    """The probe's counter per second over the ``BEFORE_S`` before the fault (from half a second
    into the run at the earliest: the start-up's first reads)."""
    lo = max(w.start_us - int(BEFORE_S * 1e6), 500_000)
    a, b = _at(w, lo), _at(w, w.start_us)
    span_s = (w.start_us - lo) * 1e-6
    if a is None or b is None or span_s <= 0.0:
        return 0.0
    return (b - a) / span_s
