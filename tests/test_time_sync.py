"""Two-way time sync: the estimator on synthetic exchanges, and MAVLink TIMESYNC between two
robot cores over the HIL radio, feeding the follower's leader-state timing."""

import math

import numpy as np
import pytest

from firmware_py.controllers.trajectories import build
from firmware_py.controllers.vehicle import VehicleModel
from firmware_py.drivers.radio.mavlink import MAV, MavCodec
from firmware_py.estimator import leader_predictor as lp
from firmware_py.estimator import time_sync as ts
from firmware_py.hil.world.radio import RadioNetwork, RadioSpec
from firmware_py.kernel.messages import VehicleState
from firmware_py.onboard.link import session as link_session
from firmware_py.onboard.robot import Robot, RobotSpec

MODEL = VehicleModel()
OFFSET_NS = 3.7e9                 # the other's clock minus ours
DRIFT = 40e-6                     # 40 ppm


def exchanges(state, rng, n, jitter_ns=5e6, latency_ns=20e6, drift=DRIFT, start_ns=1e9):
    """``n`` exchanges at 1 Hz, each way ``latency + exponential(jitter)``; yields the state and
    the true offset (us) at each answer's arrival."""
    for k in range(n):
        t = start_ns + k * 1e9
        out, back = latency_ns + rng.exponential(jitter_ns), latency_ns + rng.exponential(jitter_ns)
        tc1 = (t + out) + OFFSET_NS + drift * (t + out)
        now = t + out + back
        state = ts.update(state, int(t), int(tc1), int(now))
        yield state, now * 1e-3, (OFFSET_NS + drift * now) * 1e-3


def test_sample_is_the_offset_at_the_round_trips_midpoint():
    s = ts.sample(1_000_000_000, 4_720_000_000, 1_040_000_000)
    assert (s.rtt_us, s.local_us, s.offset_us) == (40_000.0, 1_020_000.0, 3_700_000.0)


@pytest.mark.parametrize("seed", range(5))
def test_offset_and_drift_within_3_ms_under_asymmetric_random_delays(seed):
    rng = np.random.default_rng(seed)
    state, worst = ts.TimeSyncState(), 0.0
    for k, (state, now_us, true_us) in enumerate(exchanges(ts.TimeSyncState(), rng, 180)):
        if k < 2:
            assert ts.offset_us(state, now_us) is None                  # not enough samples yet
        elif k >= 30:
            worst = max(worst, abs(ts.offset_us(state, now_us) - true_us))
    assert worst < 3_000.0
    assert 0.0 < state.estimate.drift_ppm < 80.0
    assert state.refused == state.outliers == state.clock_resets == 0


def test_symmetric_latency_gives_the_offset_exactly():
    state = ts.TimeSyncState()
    for state, now_us, true_us in exchanges(state, np.random.default_rng(0), 40, jitter_ns=0.0, drift=0.0):
        pass
    assert ts.offset_us(state, now_us) == pytest.approx(true_us, abs=1.0)


def test_an_estimate_whose_newest_sample_is_too_old_is_dropped():
    """The other robot stopped answering: the drift's error grows with the time since, and after
    max_age_s the estimate is gone (its users fall back), until answers come again."""
    state = ts.TimeSyncState()
    for state, now_us, true_us in exchanges(state, np.random.default_rng(0), 40):
        pass
    age_us = state.config.max_age_s * 1e6
    assert ts.offset_us(state, now_us + age_us - 1e6) is not None
    assert ts.offset_us(state, now_us + age_us + 1e6) is None
    for state, later_us, true_us in exchanges(state, np.random.default_rng(1), 3, start_ns=(now_us + age_us) * 1e3 + 2e9):
        pass
    assert ts.offset_us(state, later_us) == pytest.approx(true_us, abs=3_000.0)


def test_a_sample_that_waited_in_a_buffer_is_not_fitted():
    """Five exchanges, the first answered 0.8 s late (the other robot was starting up): its
    offset is 0.4 s off; the estimate is the four prompt ones'."""
    state, t = ts.TimeSyncState(), 10**9
    state = ts.update(state, t, t + 20_000_000 + 3_700_000_000, t + 820_000_000)   # answered after 800 ms
    for k in range(1, 5):
        s0 = t + k * 10**9
        state = ts.update(state, s0, s0 + 20_000_000 + 3_700_000_000, s0 + 40_000_000)
    assert state.accepted == 5 and state.estimate.samples == 4
    assert ts.offset_us(state, 5e6) == pytest.approx(3_700_000.0, abs=1.0)
    loose = ts.TimeSyncState(ts.TimeSyncConfig(max_excess_rtt_s=1.0))              # fitting every sample
    for args in [(t, t + 3_720_000_000, t + 820_000_000)] + [(t + k * 10**9, t + k * 10**9 + 3_720_000_000,
                                                             t + k * 10**9 + 40_000_000) for k in range(1, 5)]:
        loose = ts.update(loose, *args)
    assert abs(ts.offset_us(loose, 5e6) - 3_700_000.0) > 50_000.0


def test_answers_that_waited_a_tick_or_two_on_a_busy_machine_are_not_fitted():
    """Five exchanges, 20 ms each way; two answers waited 50 ms more (the answering robot's
    tick late behind other processes), so their offsets read 25 ms low. The estimate is the
    three prompt ones'; a margin of 0.1 s would have fitted all five and erred by 10 ms."""
    def run(config):
        state, t = ts.TimeSyncState(config), 10**9
        for k, wait in enumerate((0, 50_000_000, 0, 50_000_000, 0)):
            s0 = t + k * 10**9
            state = ts.update(state, s0, s0 + 20_000_000 + 3_700_000_000, s0 + 40_000_000 + wait)
        return ts.offset_us(state, 5e6) - 3_700_000.0
    assert run(ts.TimeSyncConfig()) == pytest.approx(0.0, abs=1.0)
    assert run(ts.TimeSyncConfig(max_excess_rtt_s=0.1)) == pytest.approx(-10_000.0, abs=1.0)


def test_absurd_samples_are_refused_and_outliers_dropped():
    state = ts.TimeSyncState()
    for state, now_us, true_us in exchanges(state, np.random.default_rng(1), 20):
        pass
    before = ts.offset_us(state, now_us)
    t = int(now_us * 1e3) + 1_000_000_000
    for ts1, tc1, now in [(t, t + 3_700_000_000, t - 1),                        # negative round trip
                          (t, t + 3_700_000_000, t + 5_000_000_000),            # 5 s round trip
                          (math.nan, t, t), (t, math.inf, t)]:
        state = ts.update(state, ts1, tc1, now)
    assert state.refused == 4
    state = ts.update(state, t, t + 9_000_000_000, t + 40_000_000)              # a corrupt stamp
    state = ts.update(state, t + 1_000_000_000, t + 4_720_000_000, t + 1_040_000_000)
    assert state.outliers == 1 and state.clock_resets == 0
    assert ts.offset_us(state, now_us) == pytest.approx(before, abs=2_000.0)


def test_a_clock_jump_is_relearnt_after_agreeing_suspects():
    state = ts.TimeSyncState()
    for state, now_us, true_us in exchanges(state, np.random.default_rng(2), 20):
        pass
    t = int(now_us * 1e3)
    for k in range(1, 4):                       # the other's clock jumped 10 s ahead
        state = ts.update(state, t + k * 10**9, t + k * 10**9 + 20_000_000 + 13_700_000_000, t + k * 10**9 + 40_000_000)
    assert state.clock_resets == 1 and ts.offset_us(state, t * 1e-3 + 3e6) == pytest.approx(13.7e6, abs=1.0)


def test_config_is_validated():
    for kwargs in ({"window_samples": 0}, {"fit_samples": 100}, {"max_rtt_s": math.nan}, {"max_excess_rtt_s": 0.0}, {"min_samples": True}):
        with pytest.raises(ts.TimeSyncConfigError):
            ts.TimeSyncConfig(**kwargs)
    with pytest.raises(lp.PredictorConfigError):
        lp.PredictorConfig(1.0, timing="gps")


# -- the protocol between two robots -----------------------------------------------------------

LEADER_AHEAD_US = 3_700_000            # the leader's clock minus the follower's
LATENCY_S = 0.02
TICK_US = 20_000


def pair(timing, floor_s=0.01):
    net = RadioNetwork(RadioSpec(latency_s=LATENCY_S), np.random.default_rng(0))
    traj = build("circle", 0.0, 0.0, 0.0, 5.0, 60.0, "left")
    leader = Robot(RobotSpec("leader", 1, "leader", MODEL, trajectory=traj), {"radio": net.port("leader")})
    follower = Robot(RobotSpec("f1", 2, "follower", MODEL, controller="sdre", follows_system_id=1, start_mode="stop",
                               predictor=lp.PredictorConfig(MODEL.length_m, latency_floor_s=floor_s, timing=timing)),
                     {"radio": net.port("f1")})
    return net, leader, follower


def step(net, leader, follower, t_us):
    """One tick at true time ``t_us``: the leader on its clock (``LEADER_AHEAD_US`` ahead)."""
    net.advance(t_us)
    for robot, local in ((leader, t_us + LEADER_AHEAD_US), (follower, t_us)):
        robot.observe(VehicleState(local, 0.0, 0.0, 0.0, 5.0, 0.0, 0.0))
        robot.broadcast(local, 0)
        robot.receive(local, 0)
        robot.control(local)


def run(timing, seconds=5.0, floor_s=0.01):
    net, leader, follower = pair(timing, floor_s)
    t = 0
    for k in range(int(seconds * 1e6 / TICK_US)):
        t = k * TICK_US
        step(net, leader, follower, t)
    return net, leader, follower, t


def true_age_s(follower, t_us):
    """Follower's now minus the true time of validity of the newest state it took."""
    return (t_us - (follower.predictor.last.t_us - LEADER_AHEAD_US)) * 1e-6


def test_the_followers_offset_estimate_converges_to_the_leaders_clock():
    net, leader, follower, t = run("timesync")
    offset = follower.session.peer_offset_us(t)
    assert offset is not None and abs(offset - LEADER_AHEAD_US) < 5_000.0
    assert follower.session.time_sync.accepted >= 3 and follower.session.time_sync.refused == 0


def test_timesync_timing_gives_the_true_leader_age_and_one_way_misses_by_latency_minus_floor():
    _, _, synced, t = run("timesync")
    age = lp.age_s(synced.predictor, t)
    assert age == pytest.approx(true_age_s(synced, t), abs=0.002)
    assert age >= LATENCY_S - 0.002                  # it includes the radio's latency
    _, _, one_way, t = run("one_way")
    miss = true_age_s(one_way, t) - lp.age_s(one_way.predictor, t)
    assert miss == pytest.approx(LATENCY_S - 0.01, abs=0.0005)


@pytest.mark.parametrize("timing", ["one_way", "timesync"])
def test_timesync_goes_on_the_air_only_with_timesync_timing(timing):
    net, leader, follower = pair(timing)
    listener, codec = net.port("listener"), MavCodec(255)
    heard = []
    for k in range(100):                                          # 2 s
        step(net, leader, follower, k * TICK_US)
        heard += [(m.get_srcSystem(), m.tc1 == 0) for m in codec.feed(listener.read()) if m.get_type() == "TIMESYNC"]
    if timing == "one_way":
        assert heard == [] and follower.session.time_sync.accepted == 0
    else:                                                         # 1 Hz requests, each answered by the leader
        assert heard == [(2, True), (1, False), (2, True), (1, False)]


def test_a_request_is_answered_with_our_clock_and_its_stamp_echoed():
    request = MavCodec(2).feed(MavCodec(2).encode(link_session.timesync_message(0, 123_000)))[0]
    answer = link_session.timesync_answer(request, 1, 5_000_000)
    assert (answer.tc1, answer.ts1) == (5_000_000, 123_000)
    assert link_session.timesync_answer(answer, 1, 6_000_000) is None           # an answer is not a request


def test_a_request_addressed_to_another_system_is_not_answered():
    # the ardupilotmega dialect's TIMESYNC has no target fields (every request is a broadcast);
    # one that carries them is answered only by its target or when broadcast
    request = MavCodec(2).feed(MavCodec(2).encode(link_session.timesync_message(0, 123_000)))[0]
    request.target_system, request.target_component = 3, 0
    assert link_session.timesync_answer(request, 1, 5_000_000) is None
    assert link_session.timesync_answer(request, 3, 5_000_000) is not None
    request.target_system = 0
    assert link_session.timesync_answer(request, 1, 5_000_000) is not None


def test_answers_from_another_system_or_to_another_request_are_not_samples():
    net, leader, follower, t = run("timesync", seconds=2.0)
    accepted = follower.session.time_sync.accepted
    stranger = MavCodec(7)
    pending = list(follower.session._sync_pending)
    net.inject(stranger.encode(MAV.MAVLink_timesync_message(1_000_000_000, pending[-1] if pending else t * 1000)), "f1")
    net.inject(MavCodec(1).encode(MAV.MAVLink_timesync_message(1_000_000_000, 42)), "f1")
    follower.receive(t, 0)
    assert follower.session.time_sync.accepted == accepted and follower.session.time_sync.refused == 0
