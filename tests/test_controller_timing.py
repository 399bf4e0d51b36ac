"""Time between ticks (controllers.api.tick_timing): regular ticks step with the real elapsed
time; after a gap learning steps with the bound and the feed-forward's rate filters restart."""

import math

import numpy as np
import pytest

from firmware_py.controllers import api, backstepping_nn, lyapunov_nn, sdre, sdre_nn
from firmware_py.controllers.api import FollowerParams
from firmware_py.controllers.geometry import desired_pose
from firmware_py.controllers.vehicle import VehicleModel
from firmware_py.kernel.messages import FormationSetpoint, LeaderState, VehicleState

MODEL = VehicleModel()
SETPOINT = FormationSetpoint.from_degrees(4.0774, 78.8199)
NOMINAL_S = 0.02
GAP_US = 300_000            # a stalled robot process
LEARNING_LAWS = (backstepping_nn, lyapunov_nn, sdre_nn)


def params(module):
    return FollowerParams(MODEL, module.Gains(), nominal_dt_s=NOMINAL_S)


def states(t_us, leader_speed=5.0):
    """The leader on its 60 m circle, the follower 0.3 m behind and 0.2 m outside its desired
    pose (so every law has an error to learn from); nothing but ``t_us`` changes with time."""
    phi_l = math.atan(MODEL.length_m / 60.0)
    w_l = leader_speed * math.tan(phi_l) / MODEL.length_m
    leader = LeaderState(t_us, 0.0, 0.0, 0.3, leader_speed, phi_l, w_l)
    xd, yd, thd = desired_pose(0.0, 0.0, 0.3, SETPOINT.separation_m, SETPOINT.bearing_rad, MODEL.d_m)
    c, s = math.cos(thd), math.sin(thd)
    follower = VehicleState(t_us, xd - 0.3 * c + 0.2 * s, yd - 0.3 * s - 0.2 * c, thd + 0.02, 4.6, 0.012, 0.07)
    return follower, leader


def weights(module, memory):
    if module is backstepping_nn:
        return memory.w
    return np.concatenate((memory.nets.w1, memory.nets.w2))


def step_at(module, memory, t_us, **kw):
    follower, leader = states(t_us, **kw)
    return module.step(follower, leader, SETPOINT, params(module), memory)


def test_regular_and_jittered_ticks_step_with_the_real_elapsed_time():
    rng = np.random.default_rng(0)
    last = 1_000_000
    for _ in range(500):
        t = last + int(rng.integers(1_000, int(api.max_step_s(NOMINAL_S) * 1e6)))   # 1 ms .. the bound
        timing = api.tick_timing(t, last, NOMINAL_S)
        assert timing.dt_s == (t - last) * 1e-6 and not timing.restart
        last = t
    first = api.tick_timing(5, None, NOMINAL_S)
    assert first.dt_s == NOMINAL_S and first.restart


@pytest.mark.parametrize("gap_us", [60_000, GAP_US, 5_000_000])
def test_a_gap_steps_with_the_bound_and_restarts(gap_us):
    timing = api.tick_timing(1_000_000 + gap_us, 1_000_000, NOMINAL_S)
    assert timing.dt_s == api.max_step_s(NOMINAL_S) == FollowerParams(MODEL, None, nominal_dt_s=NOMINAL_S).max_dt_s
    assert timing.restart
    assert api.max_step_s(NOMINAL_S) == pytest.approx(2.5 * NOMINAL_S)


@pytest.mark.parametrize("t_us", [1_000_000, 990_000])
def test_a_repeated_or_earlier_stamp_learns_nothing_and_restarts(t_us):
    timing = api.tick_timing(t_us, 1_000_000, NOMINAL_S)
    assert timing.dt_s == 0.0 and timing.restart


@pytest.mark.parametrize("module", LEARNING_LAWS, ids=lambda m: m.NAME)
def test_a_learning_step_after_a_gap_is_the_step_of_the_bound(module):
    t0 = 1_000_000
    start = step_at(module, module.init(params(module), 7), t0).memory
    bound_us = round(api.max_step_s(NOMINAL_S) * 1e6)
    after_gap = weights(module, step_at(module, start, t0 + GAP_US).memory)
    at_bound = weights(module, step_at(module, start, t0 + bound_us).memory)
    regular = weights(module, step_at(module, start, t0 + 20_000).memory)
    w0 = weights(module, start)
    np.testing.assert_allclose(after_gap, at_bound, rtol=1e-9, atol=1e-15)
    assert np.linalg.norm(after_gap - w0) > np.linalg.norm(regular - w0) > 0.0   # still learning, bounded


def feedforward_of(module, memory):
    return memory.core.ff if module is sdre_nn else memory.ff


def ramp(module, ticks_us):
    """The feed-forward after 1 s of a leader accelerating at 0.5 m/s^2 at 50 Hz, then a tick
    at each of ``ticks_us`` (after the last)."""
    memory = module.init(params(module), 7)
    times = [1_000_000 + 20_000 * k for k in range(51)]
    for dt_us in ticks_us:
        times.append(times[-1] + dt_us)
    for t in times:
        memory = step_at(module, memory, t, leader_speed=5.0 + 0.5 * (t - 1_000_000) * 1e-6).memory
    ff = feedforward_of(module, memory)
    return ff.v_fd_rate, ff.phi_fd_rate


@pytest.mark.parametrize("module", (sdre, sdre_nn, lyapunov_nn), ids=lambda m: m.NAME)
@pytest.mark.parametrize("gap_us", [GAP_US, 3_000_000])
def test_feedforward_rates_after_a_gap_are_finite_and_no_larger_than_without(module, gap_us):
    regular = ramp(module, [20_000])
    after_gap = ramp(module, [gap_us])
    assert regular[0] == pytest.approx(0.5, rel=0.1)     # the filter tracks the ramp on regular ticks
    for r_gap, r_reg in zip(after_gap, regular):
        assert math.isfinite(r_gap) and abs(r_gap) <= abs(r_reg)
    resumed = ramp(module, [gap_us, 20_000])[0]          # the next regular tick differentiates again
    assert 0.0 < resumed <= regular[0]
