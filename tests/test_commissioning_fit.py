"""The commissioning fits (``estimator.commissioning_fit``) on simulated commissioning drives with
known parameters: they recover them, their 95 % intervals hold the truth as often as they say,
and they refuse what the data cannot support."""

from __future__ import annotations


import numpy as np
import pytest

from firmware_py.estimator.commissioning_fit import (
    Estimate,
    fit_drive,
    fit_gps_latency,
    fit_steering,
    fit_wheel_radius,
)

L_M = 0.79
HZ = 50.0
SEEDS = range(40)
MIN_COVERED = 34               # of 40: 85 %

STEER_TRUTH = {"steer_gain": 1.07, "steer_trim_rad": -0.02, "steer_tau_s": 0.18, "actuation_latency_s": 0.035}

LIMIT_N_M = 100.0
RADIUS_M = 0.147
DRIVE_TRUTH = {"effective_mass_kg": 8.3, "rolling_resistance_n": 42.0, "viscous_resistance_n_per_mps": 1.5,
               "drive_deadband": 0.03}

GPS_LATENCY_S = 0.12


# ---------------------------------------------------------------------------------------------
# simulated records

def _lag_at(t: np.ndarray, u: np.ndarray, tau_s: float, at: np.ndarray) -> np.ndarray:
    """The first-order lag of the held commands, exactly, at any times (at rest at u[0] before)."""
    a = np.exp(-np.diff(t) / tau_s)
    y = np.empty(t.size)
    y[0] = u[0]
    for k in range(t.size - 1):
        y[k + 1] = a[k] * y[k] + (1.0 - a[k]) * u[k]
    k = np.clip(np.searchsorted(t, at, side="right") - 1, 0, t.size - 1)
    out = u[k] + (y[k] - u[k]) * np.exp(-(at - t[k]) / tau_s)
    return np.where(at < t[0], u[0], out)


def _steering_record(seed: int, seconds: float = 60.0, command: str = "steps+chirp", noise_radps: float = 0.005):
    """Half steps (random levels around 0.03 rad every 1.5 s), half a chirp 0.2..3 Hz, at 1..2 m/s;
    the car-like yaw rate of the true servo, with gyro noise."""
    rng = np.random.default_rng(seed)
    t = np.arange(0.0, seconds, 1.0 / HZ)
    half = seconds / 2.0
    if command == "steps+chirp":
        levels = 0.03 + rng.uniform(-0.1, 0.1, int(half / 1.5) + 1)
        steps = levels[np.minimum((t / 1.5).astype(int), levels.size - 1)]
        tc = t - half
        chirp = 0.03 + 0.06 * np.sin(2.0 * np.pi * (0.2 * tc + 0.5 * 2.8 / half * tc ** 2))
        u = np.where(t < half, steps, chirp)
    elif command == "constant":
        u = np.full(t.size, 0.05)
    elif command == "slow sine":
        u = 0.03 + 0.08 * np.sin(2.0 * np.pi * 0.02 * t)
    else:
        raise AssertionError(command)
    v = 1.5 + 0.5 * np.sin(2.0 * np.pi * t / 20.0)
    s = STEER_TRUTH
    phi = s["steer_gain"] * _lag_at(t, u, s["steer_tau_s"], t - s["actuation_latency_s"]) + s["steer_trim_rad"]
    w = v * np.tan(phi) / L_M + rng.normal(0.0, noise_radps, t.size)
    return t, u, v, w


def _dead_zone(tau: float, b: float) -> float:
    return float(np.sign(tau) * max(abs(tau) - b * LIMIT_N_M, 0.0) / (1.0 - b))


def _drive_record(seed: int, phases: list, torque_noise_n_m: float = 1.0, loop_floor_n_m: float = 0.0):
    """The true drive (m a = dz(tau) / r - F - c v, integrated 10 times per tick) under phases:
    ("speed", v, s) a speed loop (its torque noisy, not below loop_floor_n_m), ("torque", tau, s)
    a held torque, ("coast", v) no torque until the speed is below v. Accelerometer noise
    0.05 m/s^2, speed noise 0.01 m/s."""
    rng = np.random.default_rng(seed)
    m, big_f, c, b = (DRIVE_TRUTH[k] for k in ("effective_mass_kg", "rolling_resistance_n",
                                               "viscous_resistance_n_per_mps", "drive_deadband"))
    dt, sub = 1.0 / HZ, 10
    rows = []
    v = 0.0

    def accel(tau: float, v: float) -> float:
        a = (_dead_zone(tau, b) / RADIUS_M - big_f - c * v) / m
        return a if v > 0.0 or a > 0.0 else 0.0

    def tick(tau: float) -> None:
        nonlocal v
        rows.append((len(rows) * dt, tau, v, accel(tau, v)))
        for _ in range(sub):
            v = max(v + accel(tau, v) * dt / sub, 0.0)

    for phase in phases:
        if phase[0] == "speed":
            _, target, seconds = phase
            hold = b * LIMIT_N_M + (1.0 - b) * RADIUS_M * (big_f + c * target)
            for _ in range(int(seconds * HZ)):
                loop = hold + 20.0 * (target - v) + rng.normal(0.0, torque_noise_n_m)
                tick(float(np.clip(loop, loop_floor_n_m, LIMIT_N_M)))
        elif phase[0] == "torque":
            for _ in range(int(phase[2] * HZ)):
                tick(phase[1])
        else:
            while v > phase[1]:
                tick(0.0)
    t, tau, v_true, a = (np.array(col) for col in zip(*rows))
    return t, tau, v_true + rng.normal(0.0, 0.01, t.size), a + rng.normal(0.0, 0.05, t.size)


def _drive_phases(rounds: int, edge: bool = True) -> list:
    """Three speed levels, torque steps up and down, coast-downs, and (``edge``) short steps to
    just outside and just inside the dead band (3.5 and 2.5 N m)."""
    phases: list = [("torque", 14.0, 0.5)]
    for _ in range(rounds):
        for target in (1.0, 2.0, 3.0):
            phases += [("speed", target, 2.0), ("torque", 16.0, 0.2), ("speed", target, 1.0),
                       ("torque", 6.0, 0.2), ("speed", target, 1.0)]
            if edge:
                phases += [("torque", 3.5, 0.1), ("speed", target, 1.0), ("torque", 2.5, 0.1),
                           ("speed", target, 1.0)]
            phases += [("coast", 0.4), ("torque", 15.0, 0.4)]
    return phases


def _gps_record(seed: int, latency_s: float = GPS_LATENCY_S, seconds: float = 40.0, sigma_mps: float = 0.05,
                speed=None, scale: float = 1.03):
    """GPS speeds at 4 Hz of the robot's speed latency_s before their stamps (noise sigma_mps);
    the wheels' speed at 50 Hz, ``scale`` times too low (a wheel radius off)."""
    rng = np.random.default_rng(seed)
    speed = speed or (lambda t: 3.0 + 1.5 * np.sin(0.7 * t) + 0.5 * np.sign(np.sin(0.23 * t)))
    tt = np.arange(0.0, seconds, 1.0 / HZ)
    tf = np.arange(1.0, seconds - 0.5, 0.25) + rng.uniform(0.0, 0.01)
    return tf, speed(tf - latency_s) + rng.normal(0.0, sigma_mps, tf.size), tt, speed(tt) / scale


def _radius_segments(seed: int, true_m: float, configured_m: float, sigma_m: float, lengths_m=(15, 25, 20, 30, 18)):
    """Stretches of the given lengths: the encoder's distance at the configured radius (0.1 %
    noise), the GPS chord with two end point errors of sigma_m each."""
    rng = np.random.default_rng(seed)
    out = []
    for length in lengths_m:
        wheel = length * configured_m / true_m * (1.0 + rng.normal(0.0, 0.001))
        gps = length + rng.normal(0.0, sigma_m) - rng.normal(0.0, sigma_m)
        out.append((wheel, gps))
    return out


def _assert_covers(estimates: list[dict[str, Estimate]], truth: dict[str, float]) -> None:
    for key, x in truth.items():
        covered = sum(e[key].contains(x) for e in estimates)
        assert covered >= MIN_COVERED, f"{key}: the truth in {covered} of {len(estimates)} intervals"


# ---------------------------------------------------------------------------------------------
# steering

def test_steering_recovers_gain_trim_lag_and_latency():
    t, u, v, w = _steering_record(1)
    fit = fit_steering(t, u, v, w, L_M)
    assert list(fit) == ["steer_gain", "steer_trim_rad", "steer_tau_s", "actuation_latency_s"]
    for key, x in STEER_TRUTH.items():
        assert fit[key].ok, fit[key].refused
        assert fit[key].contains(x), (key, fit[key])
        assert fit[key].samples == t.size
        assert fit[key].quality > 0.99
    assert fit["steer_gain"].value == pytest.approx(1.07, abs=0.01)
    assert fit["steer_trim_rad"].value == pytest.approx(-0.02, abs=0.005)
    assert fit["steer_tau_s"].value == pytest.approx(0.18, rel=0.10)
    assert fit["actuation_latency_s"].value == pytest.approx(0.035, abs=0.005)
    # the intervals say something
    assert fit["steer_gain"].high - fit["steer_gain"].low < 0.02
    assert fit["steer_trim_rad"].high - fit["steer_trim_rad"].low < 0.002
    assert fit["steer_tau_s"].high - fit["steer_tau_s"].low < 0.04
    assert fit["actuation_latency_s"].high - fit["actuation_latency_s"].low < 0.01


def test_steering_intervals_cover_the_truth():
    fits = [fit_steering(*_steering_record(seed, seconds=30.0), L_M) for seed in SEEDS]
    assert all(e.ok for f in fits for e in f.values())
    _assert_covers(fits, STEER_TRUTH)


def test_steering_without_excitation_is_refused():
    t, u, v, w = _steering_record(3, command="constant")
    fit = fit_steering(t, u, v, w, L_M)
    for e in fit.values():
        assert not e.ok and e.value is None and e.low is None and not e.contains(STEER_TRUTH["steer_gain"])
        assert "excitation" in e.refused


def test_steering_with_too_few_samples_at_speed_is_refused():
    t, u, v, w = _steering_record(4)
    v = np.where(t < 0.8, v, 0.3)                  # 40 samples at speed, the rest too slow
    fit = fit_steering(t, u, v, w, L_M)
    assert all(not e.ok and "40 samples" in e.refused and e.samples == 40 for e in fit.values())


def test_steering_with_a_yaw_rate_it_does_not_explain_is_refused():
    t, u, v, _ = _steering_record(5)
    w = np.random.default_rng(5).normal(0.0, 0.2, t.size)
    fit = fit_steering(t, u, v, w, L_M)
    assert all(not e.ok and "R^2" in e.refused and e.quality < 0.5 for e in fit.values())


def test_a_slow_sine_pins_the_lag_but_not_the_latency():
    t, u, v, w = _steering_record(0, command="slow sine")
    fit = fit_steering(t, u, v, w, L_M)
    assert not fit["actuation_latency_s"].ok and "not pinned down" in fit["actuation_latency_s"].refused
    for key in ("steer_gain", "steer_trim_rad", "steer_tau_s"):
        assert fit[key].ok and fit[key].contains(STEER_TRUTH[key]), (key, fit[key])
    assert fit["steer_tau_s"].low > 0.06 and fit["steer_tau_s"].high < 0.25   # about D + tau, not the grid


# ---------------------------------------------------------------------------------------------
# drive

def test_drive_recovers_mass_resistance_and_dead_band():
    t, tau, v, a = _drive_record(1, _drive_phases(3))
    fit = fit_drive(t, tau, v, a, RADIUS_M, LIMIT_N_M)
    assert list(fit) == ["effective_mass_kg", "rolling_resistance_n", "viscous_resistance_n_per_mps", "drive_deadband"]
    for key, x in DRIVE_TRUTH.items():
        assert fit[key].ok, fit[key].refused
        assert fit[key].contains(x), (key, fit[key])
        assert fit[key].quality > 0.99
        assert fit[key].samples == np.count_nonzero(v >= 0.2)
    assert fit["effective_mass_kg"].value == pytest.approx(8.3, rel=0.02)
    assert fit["rolling_resistance_n"].value == pytest.approx(42.0, rel=0.02)
    assert fit["viscous_resistance_n_per_mps"].value == pytest.approx(1.5, rel=0.10)
    assert fit["drive_deadband"].value == pytest.approx(0.03, abs=0.0025)
    assert fit["effective_mass_kg"].high - fit["effective_mass_kg"].low < 0.1
    assert fit["rolling_resistance_n"].high - fit["rolling_resistance_n"].low < 1.0
    assert fit["viscous_resistance_n_per_mps"].high - fit["viscous_resistance_n_per_mps"].low < 0.3
    assert fit["drive_deadband"].high - fit["drive_deadband"].low < 0.01


def test_drive_intervals_cover_the_truth():
    fits = [fit_drive(*_drive_record(seed, _drive_phases(2)), RADIUS_M, LIMIT_N_M) for seed in SEEDS]
    assert all(e.ok for f in fits for e in f.values())
    _assert_covers(fits, DRIVE_TRUTH)


def test_drive_at_one_speed_refuses_the_viscous_resistance_only():
    phases: list = [("torque", 14.0, 0.5), ("speed", 2.0, 2.0)]
    for _ in range(12):
        phases += [("speed", 2.0, 1.0), ("torque", 7.0, 0.04), ("speed", 2.0, 0.5), ("torque", 12.0, 0.04),
                   ("speed", 2.0, 0.5), ("torque", 2.5, 0.02)]
    t, tau, v, a = _drive_record(2, phases, torque_noise_n_m=0.3)
    cruise = t >= 2.5                                # the start-up left out: one speed, 2 m/s
    assert np.ptp(v[cruise]) < 0.3
    fit = fit_drive(t[cruise], tau[cruise], v[cruise], a[cruise], RADIUS_M, LIMIT_N_M)
    viscous = fit["viscous_resistance_n_per_mps"]
    assert not viscous.ok and "cannot be told apart" in viscous.refused
    mass, rolling = fit["effective_mass_kg"], fit["rolling_resistance_n"]
    assert mass.ok and mass.contains(8.3) and mass.value == pytest.approx(8.3, rel=0.02)
    # with no viscous term the rolling resistance holds all of it at the speed driven
    resistance_at_speed = 42.0 + 1.5 * float(np.mean(v[cruise]))
    assert rolling.ok and rolling.value == pytest.approx(resistance_at_speed, rel=0.02)
    assert rolling.contains(resistance_at_speed)
    assert fit["drive_deadband"].ok and fit["drive_deadband"].contains(0.03)


def test_drive_with_too_few_samples_is_refused():
    t, tau, v, a = _drive_record(3, _drive_phases(1))
    short = slice(25, 65)                            # 40 samples
    fit = fit_drive(t[short], tau[short], v[short], a[short], RADIUS_M, LIMIT_N_M)
    assert all(not e.ok and "40 samples" in e.refused for e in fit.values())


def test_drive_at_one_torque_is_refused():
    t, tau, v, a = _drive_record(4, [("torque", 14.0, 0.4), ("torque", 9.5, 6.0)])
    fit = fit_drive(t, tau, v, a, RADIUS_M, LIMIT_N_M)
    assert all(not e.ok and "two clearly different levels" in e.refused for e in fit.values())


def test_drive_dead_band_is_refused_when_its_edge_was_never_driven_near():
    """Coasting (no torque) and driving well above the band fit b through the model's form
    alone; no command came within 3 grid steps (0.75 N m) of its edge at 3 N m."""
    t, tau, v, a = _drive_record(5, _drive_phases(2, edge=False), loop_floor_n_m=4.5)
    assert not np.any(np.abs(np.abs(tau[v >= 0.2]) - 3.0) <= 0.75)
    fit = fit_drive(t, tau, v, a, RADIUS_M, LIMIT_N_M)
    assert not fit["drive_deadband"].ok and "edge" in fit["drive_deadband"].refused
    tolerances = {"effective_mass_kg": 0.02, "rolling_resistance_n": 0.02, "viscous_resistance_n_per_mps": 0.1}
    for key, rel in tolerances.items():
        assert fit[key].ok and fit[key].value == pytest.approx(DRIVE_TRUTH[key], rel=rel), (key, fit[key])


# ---------------------------------------------------------------------------------------------
# wheel radius

def test_wheel_radius_recovers_the_truth():
    segments = _radius_segments(1, true_m=0.147, configured_m=0.143, sigma_m=0.02)
    e = fit_wheel_radius(segments, 0.143, 0.02)
    assert e.ok and e.contains(0.147) and e.value == pytest.approx(0.147, abs=0.0005)
    assert e.samples == 5 and 0.0 < e.quality <= 1.0
    assert e.high - e.low < 0.001
    assert not e.contains(0.143)                     # the configured radius is told apart


def test_wheel_radius_intervals_cover_the_truth():
    fits = [fit_wheel_radius(_radius_segments(seed, 0.147, 0.143, 0.3), 0.143, 0.3) for seed in SEEDS]
    assert all(e.ok for e in fits)
    _assert_covers([{"r": e} for e in fits], {"r": 0.147})
    assert np.mean([e.high - e.low for e in fits]) < 0.0075   # the GPS alone: 0.0051


def test_wheel_radius_widens_for_stretches_that_disagree():
    agree = fit_wheel_radius([(20.0, 20.6), (30.0, 30.9), (25.0, 25.75)], 0.143, 0.02)
    slip = fit_wheel_radius([(20.0, 20.6), (30.0, 32.0), (25.0, 25.0)], 0.143, 0.02)
    assert agree.ok and slip.ok
    assert agree.quality == pytest.approx(1.0) and slip.quality < 0.5
    assert slip.high - slip.low > 3.0 * (agree.high - agree.low)


def test_wheel_radius_from_too_little_distance_is_refused():
    e = fit_wheel_radius([(4.0, 4.1), (6.0, 6.2)], 0.143, 0.02)
    assert not e.ok and "10 m" in e.refused and e.value is None and not e.contains(0.143)
    e = fit_wheel_radius([(30.0, 31.0), (0.0, 0.1)], 0.143, 0.02)
    assert not e.ok and "not positive" in e.refused


# ---------------------------------------------------------------------------------------------
# GPS latency

def test_gps_latency_recovers_the_truth():
    e = fit_gps_latency(*_gps_record(1, sigma_mps=0.02))
    assert e.ok and e.contains(GPS_LATENCY_S) and e.value == pytest.approx(GPS_LATENCY_S, abs=0.005)
    assert e.high - e.low < 0.03 and e.quality > 0.99 and e.samples > 140


def test_gps_latency_intervals_cover_the_truth():
    fits = [fit_gps_latency(*_gps_record(seed, latency_s=0.0825)) for seed in SEEDS]
    assert all(e.ok for e in fits)
    _assert_covers([{"lat": e} for e in fits], {"lat": 0.0825})
    assert np.mean([e.high - e.low for e in fits]) < 0.06


def test_gps_latency_with_correlated_speed_errors_widens():
    """A receiver whose speed error wanders (a slow error beside the white one) gives fewer
    independent fixes than it gives fixes: the interval widens and still holds the truth."""
    tf, fs, tt, ts = _gps_record(5, sigma_mps=0.01)
    rng = np.random.default_rng(5)
    slow = np.convolve(rng.normal(0.0, 0.05, tf.size + 20), np.ones(20) / np.sqrt(20), "valid")[:tf.size]
    white = fit_gps_latency(tf, fs, tt, ts)
    wandering = fit_gps_latency(tf, fs + slow, tt, ts)
    assert white.ok and wandering.ok and wandering.contains(GPS_LATENCY_S)
    assert wandering.high - wandering.low > 1.5 * (white.high - white.low)


def test_gps_latency_at_one_speed_is_refused():
    """At one speed a latency changes nothing the GPS sees."""
    e = fit_gps_latency(*_gps_record(3, speed=lambda t: np.full(np.shape(t), 2.5)))
    assert not e.ok and "nothing to time" in e.refused


def test_gps_latency_with_too_few_fixes_is_refused():
    tf, fs, tt, ts = _gps_record(4)
    e = fit_gps_latency(tf[:19], fs[:19], tt, ts)
    assert not e.ok and "19 fixes" in e.refused


# ---------------------------------------------------------------------------------------------
# bad input

def _steering_args():
    t, u, v, w = _steering_record(0, seconds=4.0)
    return {"t_s": t, "steer_cmd_rad": u, "speed_mps": v, "yaw_rate_radps": w}


def _drive_args():
    t, tau, v, a = _drive_record(0, _drive_phases(1))
    return {"t_s": t, "torque_cmd_n_m": tau, "speed_mps": v, "accel_mps2": a}


def _gps_args():
    tf, fs, tt, ts = _gps_record(0, seconds=10.0)
    return {"t_fix_s": tf, "fix_speed_mps": fs, "t_track_s": tt, "track_speed_mps": ts}


CALLS = {
    "steering": (_steering_args, lambda kw: fit_steering(length_m=L_M, **kw)),
    "drive": (_drive_args, lambda kw: fit_drive(wheel_radius_m=RADIUS_M, torque_limit_n_m=LIMIT_N_M, **kw)),
    "gps": (_gps_args, lambda kw: fit_gps_latency(**kw)),
}
ARRAYS = [(fit, name) for fit, names in (("steering", ("steer_cmd_rad", "speed_mps", "yaw_rate_radps")),
                                         ("drive", ("torque_cmd_n_m", "speed_mps", "accel_mps2")),
                                         ("gps", ("fix_speed_mps", "track_speed_mps")))
          for name in names]


@pytest.mark.parametrize(("fit", "name"), ARRAYS)
def test_mismatched_lengths_raise_naming_the_argument(fit, name):
    make, call = CALLS[fit]
    kw = make()
    call(kw)                                         # well formed: no error
    kw[name] = kw[name][:-1]
    with pytest.raises(ValueError, match=name):
        call(kw)


@pytest.mark.parametrize(("fit", "name"), ARRAYS + [("steering", "t_s"), ("drive", "t_s"), ("gps", "t_fix_s"),
                                                    ("gps", "t_track_s")])
def test_non_finite_values_raise_naming_the_argument(fit, name):
    make, call = CALLS[fit]
    kw = make()
    bad = np.array(kw[name], dtype=float)
    bad[3] = np.nan
    kw[name] = bad
    with pytest.raises(ValueError, match=name):
        call(kw)


def test_bad_scalars_and_segments_raise_naming_the_argument():
    kw = _steering_args()
    with pytest.raises(ValueError, match="length_m"):
        fit_steering(length_m=float("nan"), **kw)
    with pytest.raises(ValueError, match="t_s"):
        fit_steering(length_m=L_M, **{**kw, "t_s": kw["t_s"][::-1]})
    with pytest.raises(ValueError, match="torque_limit_n_m"):
        fit_drive(wheel_radius_m=RADIUS_M, torque_limit_n_m=0.0, **_drive_args())
    with pytest.raises(ValueError, match="segments"):
        fit_wheel_radius([(20.0, float("nan"))], 0.143, 0.02)
    with pytest.raises(ValueError, match="segments"):
        fit_wheel_radius([(20.0, 21.0, 3.0)], 0.143, 0.02)
    with pytest.raises(ValueError, match="gps_sigma_m"):
        fit_wheel_radius([(20.0, 21.0)], 0.143, -1.0)


def test_an_estimate_contains_only_its_interval():
    e = Estimate(1.0, 0.9, 1.1, 0.95, 100)
    assert e.ok and e.contains(0.9) and e.contains(1.1) and not e.contains(1.11) and not e.contains(0.89)
    refused = Estimate(None, None, None, None, 10, "no data")
    assert not refused.ok and not refused.contains(1.0)
