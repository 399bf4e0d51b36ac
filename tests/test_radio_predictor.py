"""The HIL radio channel and the leader-state predictor."""

import math

import numpy as np
import pytest

from firmware_py.estimator import leader_predictor as lp
from firmware_py.kernel.messages import LeaderState
from firmware_py.hil.world import radio
from firmware_py.hil import scenario
from firmware_py.hil.run import sim

L = 0.790575


def circle_state(t_s, v=5.0, radius=60.0):
    """A robot whose rear axle drives a circle: the exact truth to predict."""
    w = v / radius
    th = w * t_s
    bx, by = radius * math.sin(th), radius * (1 - math.cos(th))
    d = L / 2
    return LeaderState(int(round(t_s * 1e6)), bx + d * math.cos(th), by + d * math.sin(th), th, v,
                       math.atan(L / radius), w)


SYNC = lp.PredictorConfig(L, synchronised_clocks=True)


def test_prediction_is_exact_on_a_steady_turn():
    state = lp.update(lp.PredictorState(SYNC), circle_state(1.0), 1_000_000)
    for horizon in (0.02, 0.3, 1.5):
        got = lp.predict(state, int(round((1.0 + horizon) * 1e6))).state
        want = circle_state(1.0 + horizon)
        assert (got.x_m, got.y_m, got.heading_rad) == pytest.approx((want.x_m, want.y_m, want.heading_rad), abs=1e-9)
    assert lp.age_s(state, 1_500_000) == pytest.approx(0.5)


def test_prediction_horizon_is_capped_and_late_packets_dropped():
    state = lp.update(lp.PredictorState(SYNC), circle_state(1.0), 1_000_000)
    capped = lp.predict(state, 60_000_000)
    assert capped.horizon_s == 2.0 and capped.stale
    assert capped.state.x_m == pytest.approx(lp.predict(state, 3_000_000).state.x_m)
    older = lp.update(state, circle_state(0.5), 1_100_000)
    assert older.last == state.last and older.out_of_order == 1
    nan = lp.update(state, LeaderState(2_000_000, math.nan, 0, 0, 0, 0, 0), 2_000_000)
    assert nan.last == state.last and nan.non_finite == 1
    assert lp.predict(lp.PredictorState(SYNC), 0) is None


def test_radio_latency_and_loss_per_frame():
    net = radio.RadioNetwork(radio.RadioSpec(latency_s=0.1, loss_fraction=0.3), np.random.default_rng(0))
    a, b, c = net.port("a"), net.port("b"), net.port("c")
    delivered = []
    for k in range(50 * 200):                                 # 200 s of 50 Hz ticks, a frame every 50 ms
        t_us = k * 20_000
        net.advance(t_us)
        if k % 5 == 0:
            a.write(t_us.to_bytes(8, "little"))
        data = b.read()
        delivered += [(t_us, int.from_bytes(data[i:i + 8], "little")) for i in range(0, len(data), 8)]
        c.read()
    assert net.frames_sent["a"] == 2000
    assert net.frames_lost["a"] / (2 * 2000) == pytest.approx(0.3, abs=0.03)   # two listeners
    assert len(delivered) == pytest.approx(2000 * 0.7, rel=0.05)
    assert all(100_000 <= arrive - sent < 120_000 for arrive, sent in delivered)
    assert [s for _, s in delivered] == sorted(s for _, s in delivered)
    assert a.read() == b""                                    # a sender does not hear itself


def test_latency_is_compensated_in_closed_loop():
    raw = {"duration_s": 60.0, "radio": {"latency_s": 0.2, "loss_fraction": 0.1},
           "followers": [{"name": "f1", "controller": "sdre"}]}
    res = sim.run(scenario.from_dict(raw)).result["followers"][0]
    assert res["separation_error_rms_last_quarter_m"] < 0.005
    link = res["radio"]
    assert link["leader_states_received"] > 0.85 * 20 * 60 and link["decoder"]["radio"]["lost"] > 0
