"""The steering actuator's identification (``estimator.actuator_id``) on a simulated servo
with a known latency and time constant."""

import math

import numpy as np
import pytest

from firmware_py.estimator.actuator_id import ActuatorIdConfig, ActuatorIdentifier

L = 0.790575


def drive(latency_s, tau_s, seconds=20.0, rate_hz=50.0, speed=5.0, gain=1.0, trim=0.0, noise=0.002,
          steer=lambda t: 0.05 * math.sin(2.0 * t) + 0.03 * math.sin(5.3 * t), seed=0, gyro_age_s=0.0,
          stamp_gyro=True):
    """A car-like robot whose servo follows the commands ``latency_s`` late through a lag of
    ``tau_s`` (simulated at 1 kHz), a gyro with noise; the identifier fed at ``rate_hz``, each
    tick with the gyro sample taken ``gyro_age_s`` before it (with its own time stamp, or
    ``stamp_gyro=False``: as if it were the tick's)."""
    rng = np.random.default_rng(seed)
    ident = ActuatorIdentifier(ActuatorIdConfig(), L)
    sub, dt = 1000, 1e-3
    phi, sent = 0.0, []           # (t, u)
    k_per_tick, age = int(sub / rate_hz), int(round(gyro_age_s * sub))
    w_hist = []
    for k in range(int(seconds * sub)):
        t = k * dt
        w_hist.append(speed * math.tan(gain * phi + trim) / L)
        if k % k_per_tick == 0:
            u = steer(t)
            sent.append((t, u))
            w = w_hist[max(k - age, 0)] + rng.normal(0, noise)
            measured = int(round((t - gyro_age_s) * 1e6)) if stamp_gyro else None
            ident.tick(int(round(t * 1e6)), u, speed, w, measured)
        acting = [u for (ts, u) in sent if ts <= t - latency_s]
        target = acting[-1] if acting else 0.0
        phi += (target - phi) * dt / tau_s
        if len(sent) > 50:
            sent = sent[-50:]
    return ident


@pytest.mark.parametrize("latency_s, tau_s", [(0.01, 0.25), (0.05, 0.12), (0.07, 0.4)])
def test_the_latency_and_the_time_constant_are_found(latency_s, tau_s):
    ident = drive(latency_s, tau_s)
    est = ident.estimate
    assert est is not None and est.fits >= 5
    assert est.latency_s == pytest.approx(latency_s, abs=0.006)
    assert est.steer_tau_s == pytest.approx(tau_s, rel=0.3)
    assert est.r2 > 0.95


def test_an_aged_gyro_sample_counts_at_its_own_time():
    """A yaw rate 15 ms old at the tick (a 50 Hz MNAV packet): stamped with its own time the
    latency comes out right; taken as the tick's it would read 15 ms more."""
    assert drive(0.04, 0.16, gyro_age_s=0.015).estimate.latency_s == pytest.approx(0.04, abs=0.006)
    assert drive(0.04, 0.16, gyro_age_s=0.015, stamp_gyro=False).estimate.latency_s == pytest.approx(0.055, abs=0.006)


def test_a_gain_error_and_a_trim_do_not_bias_it():
    est = drive(0.04, 0.16, gain=0.85, trim=0.01).estimate
    assert est.latency_s == pytest.approx(0.04, abs=0.006) and est.steer_tau_s == pytest.approx(0.16, rel=0.3)


def test_constant_steering_identifies_nothing():
    ident = drive(0.05, 0.12, steer=lambda t: 0.05)
    assert ident.estimate is None and ident.rejected > 5


def test_a_standing_robot_identifies_nothing():
    ident = drive(0.05, 0.12, speed=0.0)
    assert ident.estimate is None


def test_a_robot_that_measures_its_latency_holds_where_its_config_alone_loses_it():
    """The full stack (hil/scenarios/thesis-fullstack.toml), every command 60 ms late and the
    robots' config at its 10 ms: lyapunov_nn keeps its configured latency and loses the
    formation; measuring it ([vehicle] identify_actuation = true) it holds."""
    from firmware_py.hil.studies import delay_margin

    configured = delay_margin.case(("lyapunov_nn", 0.06, 30.0, "configured"))
    identified = delay_margin.case(("lyapunov_nn", 0.06, 30.0, "identified"))
    assert not configured["holds"], configured
    assert identified["holds"] and identified["separation_error_rms_settled_m"] < 0.03, identified
