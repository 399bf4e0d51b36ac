"""The HIL GPS error model: the shared Gauss-Markov part's statistics, its exactness for any
step, that robots share it (so differencing leaves only white noise), determinism, and the
profiles' magnitudes.

Statistical tolerances are stated against the estimators' own spread: over a record of
length D, a Gauss-Markov process of correlation time T gives a sample standard deviation
with relative std ~ 0.5 sqrt(2T/D) and a lag-T autocorrelation with std ~ sqrt(1.41 T/D).
Seeds are fixed, so the tests are repeatable; the bounds sit at 4-5 of those sigmas.
"""

from __future__ import annotations

import math

import numpy as np
import pytest

from firmware_py.hil.world import gps_error as ge

# the model's shared and white parts alone (the shipped profiles add each receiver's own part)
STD = ge.GpsProfile("shared-and-white", white_sigma_m=1.5, shared_sigma_m=3.0, shared_tau_s=60.0,
                    velocity_sigma_mps=0.1)
RTK = ge.PROFILES["rtk"]


def shared_series(profile, times_s, seed=0):
    shared = ge.SharedGpsError(profile, np.random.default_rng(seed))
    return np.array([shared.sample_m(int(round(t * 1e6))) for t in times_s])


def autocorr(x: np.ndarray, lag: int) -> float:
    x = x - x.mean()
    return float(np.dot(x[:-lag], x[lag:]) / np.dot(x, x))


def test_shared_error_has_the_stationary_sigma_and_autocorrelation_e_minus_1_at_tau():
    """100 000 samples every 6 s (D = 6e5 s = 10 000 T): sigma's relative std ~0.5 % per
    axis, the lag-T autocorrelation's std ~0.012 per axis."""
    dt_s, lag = 6.0, 10                                       # lag * dt = T = 60 s
    x = shared_series(STD, np.arange(100_000) * dt_s)
    for axis in (0, 1):
        assert abs(x[:, axis].mean()) < 0.2                   # std of the mean ~0.04 m
        assert x[:, axis].std() == pytest.approx(3.0, rel=0.03)
        assert autocorr(x[:, axis], lag) == pytest.approx(math.exp(-1.0), abs=0.05)
        assert autocorr(x[:, axis], 1) == pytest.approx(math.exp(-0.1), abs=0.02)
    # east and north are independent
    assert abs(np.corrcoef(x[:, 0], x[:, 1])[0, 1]) < 0.05


def test_shared_error_is_exact_for_any_step():
    """Steps of 0.25 s, 30 s and 90 s in turn: the variance stays 9 m^2 and each step's
    correlation is exp(-dt/T). (An Euler step x += -x dt/T + sigma sqrt(2 dt/T) n would give
    a correlation of -0.5 and a variance blown up over the 90 s steps.)"""
    steps_s = np.tile([0.25, 30.0, 90.0], 20_000)
    times_s = np.concatenate([[0.0], np.cumsum(steps_s)])
    x = shared_series(STD, times_s, seed=1)
    assert x.std(axis=0) == pytest.approx([3.0, 3.0], rel=0.03)
    # tolerances 4-5 sigma of the estimate (its std measured over 12 seeds: 6e-5, 0.004 and
    # 0.008 for the 0.25 s, 30 s and 90 s steps)
    for k, (dt_s, tol) in enumerate(((0.25, 3e-4), (30.0, 0.02), (90.0, 0.035))):
        before, after = x[k:-1:3], x[k + 1::3]
        for axis in (0, 1):
            r = np.corrcoef(before[:, axis], after[:, axis])[0, 1]
            assert r == pytest.approx(math.exp(-dt_s / 60.0), abs=tol)


def test_two_robots_share_the_slow_error_so_their_difference_is_white_only():
    shared = ge.SharedGpsError(STD, np.random.default_rng(10))
    a = ge.GpsErrorModel(STD, shared, np.random.default_rng(11))
    b = ge.GpsErrorModel(STD, shared, np.random.default_rng(12))
    times_us = np.arange(40_000) * 250_000                   # 4 Hz fixes for 10 000 s
    both = np.array([(a.error_m(int(t)), b.error_m(int(t))) for t in times_us])   # fixes at the same instants
    ea, eb = both[:, 0], both[:, 1]
    diff = ea - eb
    white_diff_sigma = math.sqrt(2.0) * 1.5                   # 2.12 m; std of the estimate ~0.4 %
    assert diff.std(axis=0) == pytest.approx([white_diff_sigma] * 2, rel=0.03)
    assert abs(autocorr(diff[:, 0], 1)) < 0.03               # nothing slow is left in it
    # each robot alone carries the slow part: its error is strongly correlated fix to fix
    assert autocorr(ea[:, 0], 1) > 0.7
    # if the robots had separate slow errors, the difference would be ~4.7 m per axis
    c = ge.GpsErrorModel(STD, ge.SharedGpsError(STD, np.random.default_rng(13)), np.random.default_rng(14))
    ec = np.array([c.error_m(int(t)) for t in times_us])
    assert (ea - ec).std(axis=0).min() > 3.0


def build(seed):
    shared = ge.SharedGpsError(STD, np.random.default_rng((seed, 0)))
    return [ge.GpsErrorModel(STD, shared, np.random.default_rng((seed, 1, i))) for i in range(2)]


def test_deterministic_for_a_seed_and_the_same_time_gives_the_same_value():
    times_us = [0, 250_000, 250_000, 500_000, 3_000_000, 3_000_000, 60_000_000]

    def run(seed):
        robots = build(seed)
        return [r.error_m(t) for t in times_us for r in robots]

    first = run(7)
    assert first == run(7)
    assert first != run(8)
    assert first[2:4] == first[4:6]                            # t = 250 ms asked twice, per robot
    shared = ge.SharedGpsError(STD, np.random.default_rng(3))
    assert shared.sample_m(1_000_000) == shared.sample_m(1_000_000)


def test_queries_going_back_in_time_are_refused():
    shared = ge.SharedGpsError(STD, np.random.default_rng(0))
    robot = ge.GpsErrorModel(STD, shared, np.random.default_rng(1))
    robot.error_m(2_000_000)
    with pytest.raises(ge.QueryTimeError):
        robot.error_m(1_999_999)
    with pytest.raises(ValueError):                             # QueryTimeError is a ValueError
        shared.sample_m(1_000_000)


def test_rtk_is_centimetre_level_and_two_rovers_differ_by_their_own_parts():
    """The shipped rtk profile over 20 000 fixes 1 s apart (667 own correlation times): two
    rovers' difference has the std of both own and white parts, sqrt(2 (0.005^2 + 0.007^2)) =
    1.2 cm per axis, within 5 %; neither is ever a decimetre off."""
    shared = ge.SharedGpsError(RTK, np.random.default_rng(20))
    a = ge.GpsErrorModel(RTK, shared, np.random.default_rng(21))
    b = ge.GpsErrorModel(RTK, shared, np.random.default_rng(22))
    both = np.array([(a.error_m(t), b.error_m(t)) for t in range(0, 20_000 * 1_000_000, 1_000_000)])
    ea, eb = both[:, 0], both[:, 1]
    assert (ea - eb).std(axis=0) == pytest.approx([math.sqrt(2 * (0.005**2 + 0.007**2))] * 2, rel=0.05)
    assert np.abs(ea).max() < 0.12
    assert not np.allclose(ea - eb, 0.0, atol=0.005)


@pytest.mark.parametrize("name, sigma_mps", [("standard", 0.1), ("rtk", 0.02)])
def test_velocity_noise_per_profile(name, sigma_mps):
    p = ge.profile(name)
    robot = ge.GpsErrorModel(p, ge.SharedGpsError(p, np.random.default_rng(0)), np.random.default_rng(1))
    v = np.array([robot.velocity_error_mps() for _ in range(5_000)])
    assert v.std(axis=0) == pytest.approx([sigma_mps] * 2, rel=0.05)


def test_profiles_and_their_validation():
    # as the module says: strongly correlated between robots, not identical
    assert ge.profile("standard").correlation() == pytest.approx(0.90, abs=0.01)
    assert RTK.correlation() == pytest.approx(0.84, abs=0.005)
    # the standard receivers' slow relative error (both own parts) stays within half a metre
    assert math.sqrt(2.0) * ge.profile("standard").own_sigma_m < 0.5
    with pytest.raises(ge.GpsProfileError):
        ge.profile("dgps")
    with pytest.raises(ValueError):
        ge.GpsProfile("bad", white_sigma_m=-1.0, shared_sigma_m=0.0, shared_tau_s=1.0, velocity_sigma_mps=0.0)
    with pytest.raises(ValueError):
        ge.GpsProfile("bad", white_sigma_m=1.0, shared_sigma_m=1.0, shared_tau_s=0.0, velocity_sigma_mps=0.0)
    with pytest.raises(ge.GpsProfileError):
        ge.GpsErrorModel(RTK, ge.SharedGpsError(STD, np.random.default_rng(0)), np.random.default_rng(1))


def test_receivers_own_errors_make_their_errors_correlated_but_not_identical():
    """Two receivers of one scenario: shared 3 m / 60 s, own 0.5 m / 10 s, white 0.3 m. Over
    20 000 fixes 1 s apart (D = 2000 T of the own process), the measured correlation of their
    errors per axis sits at the profile's (0.962) within 0.01, and the difference of their
    fixes has the std of both receivers' own and white parts (sqrt(2 (0.5^2 + 0.3^2)) = 0.825 m)
    within 5 %."""
    p = ge.GpsProfile("test", white_sigma_m=0.3, shared_sigma_m=3.0, shared_tau_s=60.0, velocity_sigma_mps=0.1,
                      own_sigma_m=0.5, own_tau_s=10.0)
    shared = ge.SharedGpsError(p, np.random.default_rng(1))
    a, b = (ge.GpsErrorModel(p, shared, np.random.default_rng(seed)) for seed in (2, 3))
    times = [int(k * 1e6) for k in range(20_000)]
    both = np.array([(a.error_m(t), b.error_m(t)) for t in times])   # the shared process moves forward
    ea, eb = both[:, 0], both[:, 1]
    assert p.correlation() == pytest.approx(9.0 / (9.0 + 0.25 + 0.09))
    for axis in (0, 1):
        assert np.corrcoef(ea[:, axis], eb[:, axis])[0, 1] == pytest.approx(p.correlation(), abs=0.01)
        assert np.std(ea[:, axis] - eb[:, axis]) == pytest.approx(math.sqrt(2 * (0.25 + 0.09)), rel=0.05)
    assert not np.allclose(ea, eb)


def test_without_an_own_part_the_receiver_draws_exactly_as_before():
    """own_sigma_m = 0 draws nothing more than the shared and white parts."""
    shared1, shared2 = (ge.SharedGpsError(STD, np.random.default_rng(4)) for _ in range(2))
    plain = ge.GpsErrorModel(STD, shared1, np.random.default_rng(5))
    rng = np.random.default_rng(5)
    for k in range(50):
        t = k * 250_000
        se, sn = shared2.sample_m(t)
        we, wn = STD.white_sigma_m * rng.standard_normal(2)
        assert plain.error_m(t) == (se + float(we), sn + float(wn))


def test_a_receiver_fixes_at_its_own_epochs():
    """4 Hz fixes inside 50 Hz packets: a receiver with phase 130 ms fixes in the first packet
    at or after 130 ms + k 250 ms, one with phase 0 at k 250 ms."""
    from firmware_py.hil.world.emulators.mnav import MnavEmulator, Truth
    fix_times = {}
    for phase_us in (0, 130_000):
        mnav = MnavEmulator(seed=1, gps_phase_us=phase_us)
        seen, previous = [], None
        for k in range(40):                                   # 50 Hz for 0.8 s
            t = k * 20_000
            mnav.frame(Truth(t, 0.0, 0.0, 0.0, 1.0, 0.0, 0.0, 1.0, 0.0, 0.395, 0.0))
            if mnav._gps is not previous:                     # a new fix's fields
                seen.append(t)
                previous = mnav._gps
        fix_times[phase_us] = seen
    assert fix_times[0] == [0, 260_000, 500_000, 760_000]
    assert fix_times[130_000] == [140_000, 380_000, 640_000]
    with pytest.raises(ValueError, match="gps_phase_us"):
        MnavEmulator(gps_phase_us=250_000)


def test_an_own_error_time_constant_must_be_positive():
    with pytest.raises(ge.GpsProfileError, match="own_tau_s"):
        ge.GpsProfile("bad", 0.1, 0.0, 60.0, 0.1, own_sigma_m=0.1, own_tau_s=0.0)


def test_own_gps_epochs_act_in_the_full_stack():
    """``[sensors] gps_epochs = "own"``: the fleet's receivers fix at different phases."""
    import dataclasses
    from pathlib import Path
    from firmware_py.hil import scenario as scenario_mod
    from firmware_py.hil.run.fullstack import FullStack
    from firmware_py.hil.run.sim import system_ids
    sc = scenario_mod.load(Path(__file__).resolve().parents[1] / "hil" / "scenarios" / "thesis-fullstack.toml")
    phases = {}
    for epochs in ("shared", "own"):
        s = dataclasses.replace(sc, sensors=dataclasses.replace(sc.sensors, gps_epochs=epochs))
        stack = FullStack(s, system_ids(s))
        try:
            phases[epochs] = {name: dev.mnav.emulator._next_gps_us for name, dev in stack.fleet.devices.items()}
        finally:
            stack.close()
    assert set(phases["shared"].values()) == {0}
    assert len(set(phases["own"].values())) == len(phases["own"]) and all(0 <= p < 250_000 for p in phases["own"].values())
