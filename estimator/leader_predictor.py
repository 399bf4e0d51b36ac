"""Leader-state predictor: between radio packets, carry the followed robot's last broadcast
state to the follower's current time with the car-like model, compensating the radio link's
latency and the offset between the sender's clock and ours.

Pure and time-injected: ``update(state, message, arrival_us)`` takes a packet with the local
time it arrived, ``predict(state, now_us)`` answers at a local time; no clock is ever read, so
a HIL run or a replay is deterministic.

Timing model. A packet carries only the sender's time of validity ``t_us`` (on the sender's
clock). The receiver knows its own arrival time, and

    arrival_local - t_sender = offset + latency + jitter

One-way timing cannot separate the clock offset from the latency, so the predictor estimates
their sum over the packets that got through fastest: the *transport delay*
``d = min(arrival - t_sender)`` over a sliding window of the last ``window_packets`` accepted
packets (ArduPilot's ``JitterCorrection`` does the same: it keeps the minimum observed offset
and lets it grow back after a number of samples; a sliding minimum grows back smoothly as the
fastest packet leaves the window). ``d`` converges to ``offset + minimum latency``. The part
of ``d`` that is latency cannot be observed one way; the link's known floor (its airtime,
``latency_floor_s``, default 0) is taken off, so the sender's time maps to local time as

    t_local = t_sender + d - latency_floor_s

and the prediction runs from that mapped time of validity to the requested local time. With
the floor right, what is left is the window minimum's excess over the true fastest latency
(a few ms at 20 Hz). With ``synchronised_clocks`` (HIL on one simulated clock) the offset is
known to be zero and ``t_local = t_sender`` exactly; ``d`` is still measured (it is then the
minimum latency) and reported.

With ``timing = "timesync"`` the offset comes from a two-way exchange instead
(``estimator.time_sync``, MAVLink TIMESYNC: no floor to configure, the error is half the round
trip's asymmetry): the follower hands it in (``with_sync_offset``, the sender's clock minus
ours) and the sender's time maps as ``t_local = t_sender - offset``; until it has one, the
one-way mapping above stands. ``d`` is measured and reported either way, and the band below
is always about ``d``.

Robustness: non-finite packets, duplicates (same sender time as the last accepted) and
out-of-order packets (older than the last accepted) are counted and dropped. A packet whose
``arrival - t_sender`` leaves the band ``d +- clock_jump_s`` is *suspect*: it is dropped; if
``jump_confirm_packets`` consecutive suspects agree with each other (within the same band),
a clock on one side has jumped (or the link's delay changed for good), and the timing is
re-learnt from them (counted in ``clock_resets``); a suspect followed by a normal packet was a
single straggler or a corrupt stamp (counted in ``delay_outliers``). Offset drift of real
crystals (tens of ppm) is followed by the sliding minimum: downwards at once, upwards within
one window.

Prediction: constant speed and steering, so the rear axle (which moves along the heading: no
side slip) runs on an arc of yaw rate w; the CG is L/2 ahead of it. Exact for a steady turn.
The horizon is capped at ``max_horizon_s`` (the state is held where the arc left it) and the
prediction is marked ``stale`` once its age passes ``stale_after_s``.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, replace

from firmware_py.kernel.messages import LeaderState

TIMINGS = ("one_way", "timesync")


class PredictorConfigError(ValueError):
    """A predictor setting out of its range."""


@dataclass(frozen=True, slots=True)
class PredictorConfig:
    """How the predictor works; validated on construction.

    ``length_m``: the followed robot's wheelbase L (the CG is L/2 ahead of the rear axle).
    ``stale_after_s``: age past which a prediction is flagged stale (failsafes act on it).
    ``max_horizon_s``: the longest extrapolation; beyond it the state is held.
    ``window_packets``: packets in the sliding minimum of ``arrival - t_sender``.
    ``clock_jump_s``: half-width of the band around ``d`` outside which a packet is suspect.
    ``jump_confirm_packets``: consecutive agreeing suspects that confirm a clock jump.
    ``latency_floor_s``: the link's known minimum one-way latency, taken off ``d``.
    ``synchronised_clocks``: sender and receiver share one clock (offset known to be zero).
    ``timing``: ``"one_way"`` (``d - latency_floor_s``) or ``"timesync"`` (the two-way offset
    handed in by ``with_sync_offset``, one-way until there is one).
    """

    length_m: float
    stale_after_s: float = 1.0
    max_horizon_s: float = 2.0
    window_packets: int = 100
    clock_jump_s: float = 0.5
    jump_confirm_packets: int = 3
    latency_floor_s: float = 0.0
    synchronised_clocks: bool = False
    timing: str = "timesync"

    def __post_init__(self) -> None:
        if self.timing not in TIMINGS:
            raise PredictorConfigError(f"timing must be one of {', '.join(TIMINGS)}, got {self.timing!r}")
        for name in ("length_m", "stale_after_s", "clock_jump_s"):
            value = getattr(self, name)
            if not (math.isfinite(value) and value > 0.0):
                raise PredictorConfigError(f"{name} must be finite and > 0, got {value!r}")
        for name in ("max_horizon_s", "latency_floor_s"):
            value = getattr(self, name)
            if not (math.isfinite(value) and value >= 0.0):
                raise PredictorConfigError(f"{name} must be finite and >= 0, got {value!r}")
        for name in ("window_packets", "jump_confirm_packets"):
            value = getattr(self, name)
            if isinstance(value, bool) or not isinstance(value, int) or value < 1:
                raise PredictorConfigError(f"{name} must be an integer >= 1, got {value!r}")


@dataclass(frozen=True, slots=True)
class PredictorState:
    """Everything the predictor knows, frozen; ``update`` returns a new one.

    ``last`` is the newest accepted packet as sent (sender's clock); ``delays_us`` the
    ``arrival - t_sender`` of the accepted packets in the window, oldest first;
    ``transport_delay_us`` their minimum (None before the first packet); ``suspects`` the
    pending ``(arrival - t_sender, packet)`` pairs outside the band; ``sync_offset_us`` the
    two-way estimate of the sender's clock minus ours (None: none yet, or one-way timing).
    """

    config: PredictorConfig
    last: LeaderState | None = None
    delays_us: tuple[int, ...] = ()
    transport_delay_us: int | None = None
    suspects: tuple[tuple[int, LeaderState], ...] = ()
    received: int = 0
    out_of_order: int = 0
    duplicates: int = 0
    non_finite: int = 0
    delay_outliers: int = 0
    clock_resets: int = 0
    sync_offset_us: float | None = None


@dataclass(frozen=True, slots=True)
class LeaderPrediction:
    """The followed robot's state at a local time, with how much to trust it.

    ``state.t_us`` is the requested local time. ``age_s``: local now minus the mapped time of
    validity of the packet predicted from. ``horizon_s``: the extrapolation actually applied
    (age clamped to [0, max_horizon_s]). ``transport_delay_s``: the current ``d`` (offset +
    minimum latency). ``clock_offset_s``: what was added to the sender's time to map it
    (``d - latency_floor_s``; minus the two-way offset with TIMESYNC timing; 0 with
    synchronised clocks).
    """

    state: LeaderState
    age_s: float
    horizon_s: float
    transport_delay_s: float
    clock_offset_s: float
    stale: bool


def _finite(message: LeaderState) -> bool:
    return all(math.isfinite(v) for v in (message.x_m, message.y_m, message.heading_rad, message.speed_mps,
                                          message.steer_rad, message.yaw_rate_radps))


def _accept(state: PredictorState, message: LeaderState, delay_us: int) -> PredictorState:
    window = (state.delays_us + (delay_us,))[-state.config.window_packets:]
    return replace(state, last=message, delays_us=window, transport_delay_us=min(window),
                   received=state.received + 1)


def update(state: PredictorState, message: LeaderState, arrival_us: int) -> PredictorState:
    """Take a packet that arrived at local time ``arrival_us``; return the new state.

    Non-finite, duplicate and out-of-order packets are counted and dropped; a packet whose
    timing leaves the band around ``d`` is held as a suspect until a clock jump is confirmed
    (timing re-learnt from the suspects) or disproved (counted as a delay outlier).
    """
    if not _finite(message):
        return replace(state, non_finite=state.non_finite + 1)
    delay_us = arrival_us - message.t_us
    cfg = state.config
    if state.last is None or state.transport_delay_us is None:
        return _accept(state, message, delay_us)
    if not cfg.synchronised_clocks:
        band_us = cfg.clock_jump_s * 1e6
        if abs(delay_us - state.transport_delay_us) > band_us:
            suspects = state.suspects
            if suspects and abs(delay_us - suspects[0][0]) > band_us:
                suspects = ()                      # the earlier suspects disagree: start afresh
            suspects = suspects + ((delay_us, message),)
            dropped = len(state.suspects) + 1 - len(suspects)
            if len(suspects) < cfg.jump_confirm_packets:
                return replace(state, suspects=suspects, delay_outliers=state.delay_outliers + dropped)
            delays = tuple(s[0] for s in suspects)[-cfg.window_packets:]
            newest = max((s[1] for s in suspects), key=lambda m: m.t_us)
            return replace(state, last=newest, delays_us=delays, transport_delay_us=min(delays), suspects=(),
                           received=state.received + 1, clock_resets=state.clock_resets + 1,
                           delay_outliers=state.delay_outliers + dropped)
        if state.suspects:                         # a normal packet: the suspects were stragglers
            state = replace(state, suspects=(), delay_outliers=state.delay_outliers + len(state.suspects))
    if message.t_us == state.last.t_us:
        return replace(state, duplicates=state.duplicates + 1)
    if message.t_us < state.last.t_us:
        return replace(state, out_of_order=state.out_of_order + 1)
    return _accept(state, message, delay_us)


def with_sync_offset(state: PredictorState, offset_us: float | None) -> PredictorState:
    """``state`` with the two-way estimate of the sender's clock minus ours (None: none)."""
    return replace(state, sync_offset_us=offset_us)


def clock_offset_us(state: PredictorState) -> float | None:
    """What maps the sender's time to local time (None before the first packet)."""
    if state.transport_delay_us is None:
        return None
    if state.config.synchronised_clocks:
        return 0.0
    if state.config.timing == "timesync" and state.sync_offset_us is not None:
        return -state.sync_offset_us
    return state.transport_delay_us - state.config.latency_floor_s * 1e6


def age_s(state: PredictorState, now_us: int) -> float:
    """Local ``now_us`` minus the mapped time of validity of the newest packet (inf before any)."""
    offset = clock_offset_us(state)
    if state.last is None or offset is None:
        return math.inf
    return (now_us - (state.last.t_us + offset)) * 1e-6


def carry(last: LeaderState, dt_s: float, length_m: float, t_us: int) -> LeaderState:
    """``last`` carried ``dt_s`` ahead at constant speed and yaw rate, stamped ``t_us``: the
    rear axle on an arc (a line when the turn is negligible), the CG L/2 ahead of it."""
    if dt_s == 0.0:
        return replace(last, t_us=t_us)
    half = 0.5 * length_m
    v, w, th = last.speed_mps, last.yaw_rate_radps, last.heading_rad
    bx, by = last.x_m - half * math.cos(th), last.y_m - half * math.sin(th)
    th_t = th + w * dt_s
    if abs(w * dt_s) < 1e-9:
        bx, by = bx + v * dt_s * math.cos(th), by + v * dt_s * math.sin(th)
    else:
        r = v / w
        bx, by = bx + r * (math.sin(th_t) - math.sin(th)), by - r * (math.cos(th_t) - math.cos(th))
    th_t = math.atan2(math.sin(th_t), math.cos(th_t))
    return LeaderState(t_us, bx + half * math.cos(th_t), by + half * math.sin(th_t), th_t, v, last.steer_rad, w)


def predict(state: PredictorState, now_us: int) -> LeaderPrediction | None:
    """The followed robot's state at local time ``now_us`` (None before the first packet)."""
    offset = clock_offset_us(state)
    if state.last is None or offset is None or state.transport_delay_us is None:
        return None
    cfg = state.config
    age = age_s(state, now_us)
    horizon = min(max(age, 0.0), cfg.max_horizon_s)
    return LeaderPrediction(carry(state.last, horizon, cfg.length_m, now_us), age, horizon,
                            state.transport_delay_us * 1e-6, offset * 1e-6, age > cfg.stale_after_s)
