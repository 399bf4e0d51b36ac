"""The leader-state predictor: latency and clock-offset compensation over a jittery link,
robustness to bad packets and clock jumps, staleness, and the car-like prediction itself.

The link is simulated here in true time: the leader drives a 60 m circle at 5 m/s (exact
truth in closed form), broadcasts at 20 Hz stamped with its own clock (true time + offset),
each packet takes 80 ms +- 20 ms (uniform) to arrive, the follower stamps arrivals with its
own clock and asks for a prediction every 20 ms (50 Hz). The sender's clock runs 3.7 s ahead
of the follower's, so the offset local - sender is -3.7 s and d = -3.7 s + 60 ms.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
import pytest
from hypothesis import given, settings, strategies as st

from firmware_py.estimator import leader_predictor as lp
from firmware_py.kernel.messages import LeaderState

L = 0.790575
V_MPS, RADIUS_M = 5.0, 60.0
MIN_LATENCY_S, MAX_LATENCY_S = 0.060, 0.100
SENDER_AHEAD_S = 3.7                 # sender clock = true time + 3.7 s; local clock = true time
OFFSET_S = -SENDER_AHEAD_S           # local - sender


def truth(t_s: float, stamp_us: int | None = None) -> LeaderState:
    """The leader at true time ``t_s``: rear axle on the circle, CG L/2 ahead of it."""
    w = V_MPS / RADIUS_M
    th = w * t_s
    bx, by = RADIUS_M * math.sin(th), RADIUS_M * (1 - math.cos(th))
    return LeaderState(int(round(t_s * 1e6)) if stamp_us is None else stamp_us,
                       bx + 0.5 * L * math.cos(th), by + 0.5 * L * math.sin(th),
                       math.atan2(math.sin(th), math.cos(th)), V_MPS, math.atan(L / RADIUS_M), w)


@dataclass
class Run:
    t_s: np.ndarray            # true time of each follower tick
    error_m: np.ndarray        # predicted CG vs truth
    hold_error_m: np.ndarray   # last packet as received (no prediction) vs truth
    stale: np.ndarray
    predictions: list
    state: lp.PredictorState   # at the end
    states: list               # after each tick


def simulate(config: lp.PredictorConfig, *, sender_ahead_s: float = SENDER_AHEAD_S, duration_s: float = 60.0, seed: int = 0,
             sender_jump: tuple[float, float] | None = None, receiver_jump: tuple[float, float] | None = None,
             straggler_at_s: float | None = None) -> Run:
    """Run the link and the predictor; jumps are (true time, size) of a step in that side's clock;
    a straggler is the packet sent at that time, delivered 2 s late."""
    rng = np.random.default_rng(seed)
    packets = []                                            # (true arrival time, packet)
    for k in range(int(duration_s * 20)):
        t_send = k / 20
        sender_clock = t_send + sender_ahead_s + (sender_jump[1] if sender_jump and t_send >= sender_jump[0] else 0.0)
        latency = rng.uniform(MIN_LATENCY_S, MAX_LATENCY_S)
        if straggler_at_s is not None and abs(t_send - straggler_at_s) < 1e-9:
            latency = 2.0
        packets.append((t_send + latency, truth(t_send, int(round(sender_clock * 1e6)))))
    packets.sort(key=lambda p: p[0])

    def local_us(t_true: float) -> int:
        jump = receiver_jump[1] if receiver_jump and t_true >= receiver_jump[0] else 0.0
        return int(round((t_true + jump) * 1e6))

    state, held = lp.PredictorState(config), None
    n = int(duration_s * 50)
    t_axis, err, hold_err, stale, preds, states = np.arange(n) / 50, np.full(n, np.nan), np.full(n, np.nan), \
        np.zeros(n, bool), [], []
    j = 0
    for i, t in enumerate(t_axis):
        while j < len(packets) and packets[j][0] <= t:
            arrival, packet = packets[j]
            state = lp.update(state, packet, local_us(arrival))
            held = packet
            j += 1
        p = lp.predict(state, local_us(t))
        preds.append(p)
        states.append(state)
        if p is not None:
            want = truth(t)
            err[i] = math.hypot(p.state.x_m - want.x_m, p.state.y_m - want.y_m)
            hold_err[i] = math.hypot(held.x_m - want.x_m, held.y_m - want.y_m)
            stale[i] = p.stale
    return Run(t_axis, err, hold_err, stale, preds, state, states)


def rms(a: np.ndarray) -> float:
    return float(np.sqrt(np.mean(a ** 2)))


# --- latency and clock-offset compensation ------------------------------------------------------------------

def test_latency_and_offset_are_compensated_to_a_few_cm():
    """Sender clock 3.7 s ahead, latency 80 +- 20 ms, the link's 60 ms floor known: the predicted CG
    is within 1 cm RMS of the truth (measured, seed 0, over 5-60 s: 1.8 mm RMS, 9.7 mm max;
    seeds 0-4: 1.8-3.6 mm RMS); the uncompensated answers are 0.53 m RMS off."""
    cfg = lp.PredictorConfig(L, latency_floor_s=MIN_LATENCY_S)
    run = simulate(cfg)
    settled = run.t_s >= 5.0
    assert rms(run.error_m[settled]) < 0.01
    assert np.max(run.error_m[settled]) < 0.03
    # holding the last packet as received (no prediction): ~0.5 m RMS
    assert rms(run.hold_error_m[settled]) > 0.3
    assert rms(run.hold_error_m[settled]) > 30 * rms(run.error_m[settled])
    # predicting but assuming the clocks agree: the sender's stamps are 3.7 s "in the future",
    # so nothing is extrapolated -- as bad as holding
    naive = simulate(lp.PredictorConfig(L, synchronised_clocks=True))
    assert rms(naive.error_m[settled]) > 30 * rms(run.error_m[settled])
    assert not run.stale[settled].any()


def test_transport_delay_converges_to_offset_plus_min_latency():
    run = simulate(lp.PredictorConfig(L, latency_floor_s=MIN_LATENCY_S))
    want_s = OFFSET_S + MIN_LATENCY_S
    last = run.predictions[-1]
    assert last.transport_delay_s == pytest.approx(want_s, abs=2e-3)
    assert last.transport_delay_s >= want_s - 1e-6           # a minimum of delays can never undershoot the floor
    assert last.clock_offset_s == pytest.approx(OFFSET_S, abs=2e-3)
    # the age is the time since the leader was really where it said (latency + time since arrival)
    ages = np.array([p.age_s for p in run.predictions[250:]])
    assert MIN_LATENCY_S - 2e-3 < ages.min() and ages.max() < MAX_LATENCY_S + 0.05 + 2e-3


def test_unknown_latency_floor_leaves_exactly_that_much_uncompensated():
    """Offset and latency are not separable one way: with the floor not given (0), the 60 ms
    of the fastest packets stays uncompensated, an along-track error of v * 60 ms = 0.30 m."""
    run = simulate(lp.PredictorConfig(L))
    settled = run.t_s >= 5.0
    assert rms(run.error_m[settled]) == pytest.approx(V_MPS * MIN_LATENCY_S, rel=0.05)


def test_synchronised_clocks_need_no_floor():
    """One clock (HIL): the stamps map exactly, the whole latency is compensated, d is measured
    as the minimum latency."""
    run = simulate(lp.PredictorConfig(L, synchronised_clocks=True), sender_ahead_s=0.0)
    settled = run.t_s >= 5.0
    assert np.max(run.error_m[settled]) < 1e-6
    last = run.predictions[-1]
    assert last.clock_offset_s == 0.0
    assert last.transport_delay_s == pytest.approx(MIN_LATENCY_S, abs=2e-3)


# --- bad packets ---------------------------------------------------------------------------------------------

def test_out_of_order_duplicate_and_non_finite_packets_are_counted_and_dropped():
    cfg = lp.PredictorConfig(L)
    s = lp.PredictorState(cfg)
    for k in range(3):
        s = lp.update(s, truth(k * 0.05), int(k * 50_000 + 80_000))
    d = s.transport_delay_us
    s = lp.update(s, truth(0.05), 210_000)                                    # older than the last
    s = lp.update(s, truth(0.10), 215_000)                                    # the last again
    s = lp.update(s, LeaderState(150_000, 0.0, 0.0, math.inf, V_MPS, 0.0, 0.0), 230_000)
    s = lp.update(s, LeaderState(150_000, math.nan, 0.0, 0.0, V_MPS, 0.0, 0.0), 231_000)
    assert (s.received, s.out_of_order, s.duplicates, s.non_finite) == (3, 1, 1, 2)
    assert s.last == truth(0.10) and s.transport_delay_us == d and len(s.delays_us) == 3
    s = lp.update(s, truth(0.15), 232_000)                                    # and life goes on
    assert s.received == 4 and s.last == truth(0.15)


def test_a_single_straggler_is_an_outlier_not_a_clock_jump():
    run = simulate(lp.PredictorConfig(L, latency_floor_s=MIN_LATENCY_S), straggler_at_s=20.0, duration_s=30.0)
    assert run.state.delay_outliers == 1 and run.state.clock_resets == 0
    assert run.predictions[-1].clock_offset_s == pytest.approx(OFFSET_S, abs=2e-3)
    assert np.max(run.error_m[run.t_s >= 5.0]) < 0.03


# --- clock jumps ---------------------------------------------------------------------------------------------

@pytest.mark.parametrize("jump_s", [-10.0, 10.0, 1.5])
def test_sender_clock_jump_is_relearnt(jump_s):
    run = simulate(lp.PredictorConfig(L, latency_floor_s=MIN_LATENCY_S), sender_jump=(30.0, jump_s))
    assert run.state.clock_resets == 1 and run.state.delay_outliers == 0
    before = run.predictions[int(29.9 * 50)]
    assert before.clock_offset_s == pytest.approx(OFFSET_S, abs=2e-3)
    assert run.predictions[-1].clock_offset_s == pytest.approx(OFFSET_S - jump_s, abs=2e-3)
    # the packets of the jump are held back until it is confirmed (3 packets, ~0.15 s), then
    # the new mapping takes over; on this steady turn the extrapolation in between stays exact
    assert np.max(run.error_m[run.t_s >= 5.0]) < 0.06
    assert rms(run.error_m[run.t_s >= 35.0]) < 0.01


def test_receiver_clock_jump_is_relearnt_and_flagged_stale_meanwhile():
    run = simulate(lp.PredictorConfig(L, latency_floor_s=MIN_LATENCY_S), receiver_jump=(30.0, 5.0))
    assert run.state.clock_resets == 1
    assert run.predictions[-1].clock_offset_s == pytest.approx(OFFSET_S + 5.0, abs=2e-3)
    # between the jump and the re-learning the old mapping says the packet is 5 s old: stale
    # (and wrong, so flagged); before and after, never stale
    reset_tick = next(i for i, s in enumerate(run.states) if s.clock_resets == 1)
    jumped = int(30.0 * 50)
    assert 0 < reset_tick - jumped <= 12                       # re-learnt within 0.25 s
    assert run.stale[jumped:reset_tick].all()
    assert not run.stale[250:jumped].any() and not run.stale[reset_tick:].any()
    assert rms(run.error_m[run.t_s >= 35.0]) < 0.01


# --- staleness -----------------------------------------------------------------------------------------------

@pytest.mark.parametrize("timeout_s", [1.0, 0.3])
def test_stale_after_the_timeout(timeout_s):
    kwargs = {} if timeout_s == 1.0 else {"stale_after_s": timeout_s}        # 1.0 s is the default
    s = lp.update(lp.PredictorState(lp.PredictorConfig(L, **kwargs)), truth(1.0, 4_700_000), 1_080_000)
    valid_local_us = 4_700_000 + s.transport_delay_us                        # floor 0: validity = arrival
    assert lp.predict(s, valid_local_us + int((timeout_s - 0.01) * 1e6)).stale is False
    late = lp.predict(s, valid_local_us + int((timeout_s + 0.01) * 1e6))
    assert late.stale is True and late.age_s == pytest.approx(timeout_s + 0.01)


def test_prediction_before_any_packet_is_none_and_age_infinite():
    s = lp.PredictorState(lp.PredictorConfig(L))
    assert lp.predict(s, 123) is None and lp.age_s(s, 123) == math.inf


# --- the car-like prediction ---------------------------------------------------------------------------------

def integrate_rear_axle(bx, by, th, v, w, t_s, steps=2000):
    """RK4 of bx' = v cos th, by' = v sin th, th' = w: an independent check of the arc formula."""
    h = t_s / steps

    def f(s):
        return np.array([v * math.cos(s[2]), v * math.sin(s[2]), w])
    s = np.array([bx, by, th])
    for _ in range(steps):
        k1 = f(s); k2 = f(s + h / 2 * k1); k3 = f(s + h / 2 * k2); k4 = f(s + h * k3)
        s = s + h / 6 * (k1 + 2 * k2 + 2 * k3 + k4)
    return s


@settings(max_examples=60, deadline=None)
@given(v=st.floats(-3.0, 8.0), phi=st.floats(-0.6, 0.6), th=st.floats(-math.pi, math.pi),
       horizon=st.floats(0.0, 2.0))
def test_prediction_matches_the_kinematics_for_any_steady_turn(v, phi, th, horizon):
    w = v * math.tan(phi) / L
    cg = LeaderState(0, 3.0 + 0.5 * L * math.cos(th), -2.0 + 0.5 * L * math.sin(th), th, v, phi, w)
    s = lp.update(lp.PredictorState(lp.PredictorConfig(L, synchronised_clocks=True)), cg, 0)
    got = lp.predict(s, int(round(horizon * 1e6)))
    bx, by, th_t = integrate_rear_axle(3.0, -2.0, th, v, w, round(horizon * 1e6) * 1e-6)
    assert got.state.x_m == pytest.approx(bx + 0.5 * L * math.cos(th_t), abs=1e-7)
    assert got.state.y_m == pytest.approx(by + 0.5 * L * math.sin(th_t), abs=1e-7)
    assert math.cos(got.state.heading_rad - th_t) == pytest.approx(1.0, abs=1e-12)
    assert -math.pi <= got.state.heading_rad <= math.pi


def test_horizon_is_capped():
    s = lp.update(lp.PredictorState(lp.PredictorConfig(L, max_horizon_s=0.5, synchronised_clocks=True)),
                  truth(1.0), 1_000_000)
    far = lp.predict(s, 9_000_000)
    assert far.horizon_s == 0.5 and far.age_s == pytest.approx(8.0)
    assert (far.state.x_m, far.state.y_m) == pytest.approx((truth(1.5).x_m, truth(1.5).y_m), abs=1e-9)
    assert far.state.t_us == 9_000_000


@pytest.mark.parametrize("field, value", [("length_m", 0.0), ("stale_after_s", -1.0), ("max_horizon_s", math.nan),
                                          ("window_packets", 0), ("jump_confirm_packets", 1.5),
                                          ("latency_floor_s", -0.01), ("clock_jump_s", math.inf)])
def test_bad_config_is_refused_with_a_value_error(field, value):
    kwargs = {"length_m": L, field: value}
    with pytest.raises(lp.PredictorConfigError) as info:
        lp.PredictorConfig(**kwargs)
    assert isinstance(info.value, ValueError) and field in str(info.value)
