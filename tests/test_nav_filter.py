"""The navigation filter on simulated data with known truth: consistency (NEES), gating,
outages, out-of-order and late measurements, the steering angle without a sensor, no NaN."""

import dataclasses
import math

import numpy as np
import pytest
from scipy.stats import chi2

from firmware_py.estimator.nav_filter import NavConfig, NavFilter
from firmware_py.kernel.messages import ImuSample

L, LEVER = 0.790575, 0.395
CFG = NavConfig(gps_latency_s=0.1, gps_pos_sigma_m=1.0, gps_vel_sigma_mps=0.1, wheel_speed_sigma_mps=0.05,
                gyro_sigma_radps=0.003, accel_sigma_mps2=0.2, carlike_sigma_radps=0.02)


def imu(t_us, w, a):
    return ImuSample(t_us, a, 0.0, -9.81, 0.0, 0.0, -w, 0.0, 0.0, 0.0, 25.0, 25.0, 25.0, 0.0, 0.0)


def truth_run(seconds=60.0, rate=50.0, seed=0, steer=lambda t: 0.05 * math.sin(0.2 * t), speed=5.0,
              gyro_bias=0.004, wheel_scale=1.02, accel_full_scale=math.inf, gps_pos_sigma=CFG.gps_pos_sigma_m,
              gps_vel_sigma=CFG.gps_vel_sigma_mps):
    """A car-like robot driving with a slowly changing steering angle (and ``speed``, m/s, a
    number or a function of time); the sensors the filter expects, with the noise its
    configuration states (the GPS's: ``gps_pos_sigma``, ``gps_vel_sigma``), the accelerometer
    at the reference point (it feels v' - lever w^2) and saturated at ``accel_full_scale``.
    Yields (kind, t_us, data, truth)."""
    rng = np.random.default_rng(seed)
    speed_of = speed if callable(speed) else (lambda t, v=speed: v)
    dt = 1.0 / rate
    x = y = th = 0.0
    phi = steer(0.0)
    out = []
    hist = []
    for k in range(int(seconds * rate)):
        t = k * dt
        u = steer(t)
        speed = speed_of(t)
        accel = (speed_of(t + 1e-4) - speed_of(t - 1e-4)) / 2e-4
        w = speed * math.tan(phi) / L
        vx = speed * math.cos(th) - LEVER * w * math.sin(th)
        vy = speed * math.sin(th) + LEVER * w * math.cos(th)
        t_us = int(round(t * 1e6))
        hist.append((t_us, x, y, th, vx, vy))
        truth = (x, y, th, speed, phi)
        gyro = w + gyro_bias + rng.normal(0, CFG.gyro_sigma_radps / math.sqrt(dt))
        acc = accel - LEVER * w * w + rng.normal(0, CFG.accel_sigma_mps2 / math.sqrt(dt))
        acc = min(max(acc, -accel_full_scale), accel_full_scale)
        out.append(("imu", t_us, imu(t_us, gyro, acc), truth))
        out.append(("steer", t_us, u, truth))
        out.append(("wheel", t_us, wheel_scale * speed + rng.normal(0, CFG.wheel_speed_sigma_mps), truth))
        if k % int(rate / 4) == 0 and t >= CFG.gps_latency_s:
            # a 4 Hz fix describing the robot 0.1 s ago, arriving now
            t_fix = t_us - int(CFG.gps_latency_s * 1e6)
            h = min(hist, key=lambda r: abs(r[0] - t_fix))
            out.append(("gps", t_us, (h[1] + rng.normal(0, gps_pos_sigma), h[2] + rng.normal(0, gps_pos_sigma),
                                      h[4] + rng.normal(0, gps_vel_sigma), h[5] + rng.normal(0, gps_vel_sigma)),
                        truth))
        # integrate the truth over dt (fine steps)
        for j in range(10):
            h_ = dt / 10
            speed = speed_of(t + (j + 0.5) * h_)
            w = speed * math.tan(phi) / L
            x += (speed * math.cos(th) - LEVER * w * math.sin(th)) * h_
            y += (speed * math.sin(th) + LEVER * w * math.cos(th)) * h_
            th += w * h_
            phi += (u - phi) / CFG.steer_tau_s * h_
    return out


def feed_one(nav, kind, t_us, data) -> None:
    """One event of a run into the filter."""
    if kind == "imu":
        nav.imu(data)
        nav.carlike()
    elif kind == "steer":
        nav.steering_command(data)
    elif kind == "wheel":
        nav.wheel_speed(data)
    elif kind == "gps":
        nav.gps(t_us, *data)


def feed(nav, events, skip_gps=lambda t_s: False, every=None):
    for kind, t_us, data, truth in events:
        if kind == "gps" and skip_gps(t_us * 1e-6):
            continue
        feed_one(nav, kind, t_us, data)
        if kind == "imu" and every:
            every(nav, truth)


def test_filter_is_consistent_nees_within_bounds():
    """Normalised estimation error squared of (x, y, heading, speed) over Monte Carlo runs."""
    runs, nees = 8, []
    for seed in range(runs):
        nav = NavFilter(CFG)
        samples = []

        def record(nav, truth):
            if nav.initialised_position and nav.t_us > 20e6:
                x = nav.ekf.x[[0, 1, 2, 3]]
                err = x - np.array(truth[:4])
                err[2] = math.remainder(err[2], 2 * math.pi)
                p = nav.ekf.P[np.ix_([0, 1, 2, 3], [0, 1, 2, 3])]
                samples.append(float(err @ np.linalg.solve(p, err)))
        feed(nav, truth_run(seconds=60.0, seed=seed), every=record)
        nees.append(np.mean(samples))
    mean = float(np.mean(nees))
    # a consistent filter's NEES averages to the dimension (4); allow the band of a chi-square
    # with the runs' effective degrees of freedom (samples are correlated: use the runs only)
    lo, hi = chi2.ppf(0.005, 4 * runs) / runs, chi2.ppf(0.995, 4 * runs) / runs
    assert 0.5 * lo < mean < 1.5 * hi, (mean, lo, hi)


def test_estimates_position_heading_speed_and_steering_without_a_steering_sensor():
    nav = NavFilter(CFG)
    errs = []

    def record(nav, truth):
        if nav.t_us > 20e6:
            e = nav.estimate()
            errs.append((math.hypot(e.state.x_m - truth[0], e.state.y_m - truth[1]),
                         abs(math.remainder(e.state.heading_rad - truth[2], 2 * math.pi)),
                         abs(e.state.speed_mps - truth[3]), abs(e.state.steer_rad - truth[4])))
    feed(nav, truth_run(seed=11), every=record)
    pos, head, speed, steer = (float(np.sqrt(np.mean(np.square(c)))) for c in zip(*errs))
    assert pos < 0.6 and head < math.radians(1.0) and speed < 0.05 and steer < 0.005
    est = nav.estimate()
    assert est.gyro_bias_radps == pytest.approx(0.004, abs=0.001)
    assert est.wheel_scale == pytest.approx(1.02, abs=0.005)
    assert est.position_ok and est.heading_ok


def test_gps_jumps_are_rejected_and_a_lasting_shift_is_reacquired():
    nav = NavFilter(CFG)
    events = truth_run(seconds=40.0, seed=3)
    shifted = []
    for kind, t_us, data, truth in events:
        if kind == "gps" and 20e6 <= t_us < 21e6:
            data = (data[0] + 50.0, data[1], data[2], data[3])          # a 1 s jump
        if kind == "gps" and t_us >= 30e6:
            data = (data[0] + 30.0, data[1], data[2], data[3])          # the receiver really moved
        shifted.append((kind, t_us, data, truth))
    feed(nav, shifted)
    assert nav.counters.rejected["gps_position"] >= 4
    assert nav.counters.reacquisitions == 1
    e = nav.estimate()
    truth = events[-1][3]
    assert abs(e.state.x_m - (truth[0] + 30.0)) < 3.0                   # followed the shifted fixes


def test_outage_dead_reckons_and_drops_position_ok_after_the_limit():
    cfg = NavConfig(**{**CFG.__dict__, "dead_reckoning_limit_s": 10.0})
    nav = NavFilter(cfg)
    flags = []
    feed(nav, truth_run(seconds=60.0, seed=4), skip_gps=lambda t: 30.0 <= t,
         every=lambda nav, truth: flags.append((nav.t_us * 1e-6, nav.estimate().position_ok,
                                                math.hypot(nav.ekf.x[0] - truth[0], nav.ekf.x[1] - truth[1]))))
    ok_at = {round(t): ok for t, ok, _ in flags}
    assert ok_at[35] and ok_at[39] and not ok_at[42] and not ok_at[59]
    err_after_10s = next(e for t, _, e in flags if t >= 40.0)
    assert err_after_10s < 3.0                                            # 50 m driven blind


def test_out_of_order_and_late_measurements_are_counted_and_dropped():
    nav = NavFilter(CFG)
    nav.imu(imu(0, 0.0, 0.0))
    nav.gps(200_000, 0.0, 0.0, 5.0, 0.0)
    nav.imu(imu(1_000_000, 0.0, 0.0))
    x = nav.ekf.x.copy()
    nav.imu(imu(900_000, 1.0, 1.0))                                       # older than the state
    assert nav.counters.out_of_order == 1 and np.array_equal(nav.ekf.x, x)
    nav.imu(imu(5_000_000, 0.0, 0.0))
    nav.gps(2_000_000, 0.0, 0.0)                                          # valid 3.1 s ago
    assert nav.counters.late == 1


def test_no_nan_ever_comes_out_and_covariance_stays_symmetric_positive():
    nav = NavFilter(CFG)
    feed(nav, truth_run(seconds=10.0, seed=5))
    nav.imu(imu(nav.t_us + 20_000, math.nan, 0.0))
    nav.gps(nav.t_us, math.nan, 0.0, 1.0, 1.0)
    nav.wheel_speed(math.inf)
    nav.heading(math.nan)
    e = nav.estimate()
    assert all(math.isfinite(v) for v in (e.state.x_m, e.state.y_m, e.state.heading_rad, e.state.speed_mps))
    p = nav.ekf.P
    assert np.allclose(p, p.T) and np.linalg.eigvalsh(p).min() > 0
    assert nav.counters.rejected["imu"] == 1 and nav.counters.rejected["wheel_speed"] >= 1


def test_an_imu_gap_is_bridged_at_the_measured_rate():
    nav = NavFilter(CFG)
    nav.imu(imu(0, 0.5, 0.0))
    nav.set_pose(0.0, 0.0, 0.0)
    nav.imu(imu(1_500_000, 0.5, 0.0))                                     # 1.5 s gap, turning at 0.5 rad/s
    assert nav.ekf.x[2] == pytest.approx(0.75, abs=0.01) and nav.counters.imu_gaps == 1


def rms_errors(cfg, events, after_s=10.0):
    """RMS (horizontal position, speed, heading) error after ``after_s``, and the filter."""
    nav = NavFilter(cfg)
    out = []

    def record(nav, truth):
        if nav.t_us > after_s * 1e6:
            e = nav.estimate().state
            out.append((math.hypot(e.x_m - truth[0], e.y_m - truth[1]), e.speed_mps - truth[3],
                        math.remainder(e.heading_rad - truth[2], 2 * math.pi)))
    feed(nav, events, every=record)
    return np.sqrt(np.mean(np.square(out), axis=0)), nav


def test_gps_latency_is_compensated_while_braking_and_turning():
    """3 m/s^2 speed swings and 0.3 rad steering: the 0.1 s late fix and velocity are
    compared with the state as it was then. Ignoring the latency costs 5x in position."""
    events = truth_run(seconds=40.0, seed=5, speed=lambda t: 5.0 + 3.0 * math.sin(t),
                       steer=lambda t: 0.3 * math.sin(0.5 * t))
    (pos, speed, head), nav = rms_errors(CFG, events)
    (pos0, speed0, head0), nav0 = rms_errors(dataclasses.replace(CFG, gps_latency_s=0.0), events)
    assert pos < 0.3 and speed < 0.07 and head < math.radians(1.0)
    assert pos0 > 3 * pos and speed0 > 2 * speed
    assert nav.counters.rejected.get("gps_velocity", 0) <= 2 < nav0.counters.rejected["gps_velocity"]


def brake(t):
    """8 m/s, then a 0.25 s stop at 24 m/s^2 (beyond the MNAV's 2 g) to 2 m/s."""
    return 8.0 if t < 20.0 else (2.0 if t > 20.25 else 8.0 - 24.0 * (t - 20.0))


def test_a_saturated_accelerometer_hands_the_speed_to_the_wheels():
    events = truth_run(seconds=30.0, seed=6, speed=brake, accel_full_scale=19.6)

    def speed_errors(cfg):
        nav, errs = NavFilter(cfg), []

        def record(nav, truth):
            if 20.0 <= nav.t_us * 1e-6 <= 21.0:
                errs.append(abs(nav.estimate().state.speed_mps - truth[3]))
        feed(nav, events, every=record)
        return float(np.mean(errs)), nav

    mean_err, nav = speed_errors(CFG)
    blind_err, blind = speed_errors(dataclasses.replace(CFG, accel_full_scale_mps2=math.inf))
    assert nav.counters.imu_saturated >= 10 and blind.counters.imu_saturated == 0
    assert mean_err < 0.15 < 0.5 < blind_err
    assert nav.counters.rejected.get("wheel_speed", 0) < 10 < blind.counters.rejected["wheel_speed"]


def test_a_wheel_speed_that_is_a_window_mean_is_compared_with_the_speed_then():
    """Wheel readings that are the mean over the last 0.1 s (age 0.05 s) under 3 m/s^2."""
    events = truth_run(seconds=30.0, seed=7, speed=lambda t: 5.0 + 3.0 * math.sin(t), wheel_scale=1.0)
    lagged = []
    for kind, t_us, data, truth in events:
        if kind == "wheel":
            t = t_us * 1e-6
            data = 5.0 + 3.0 * math.sin(t - 0.05)      # the window mean, to second order
        lagged.append((kind, t_us, data, truth))

    def speed_rms(age_s):
        nav, errs = NavFilter(CFG), []
        for kind, t_us, data, truth in lagged:
            if kind == "wheel":
                nav.wheel_speed(data, age_s=age_s)
                continue
            feed(nav, [(kind, t_us, data, truth)])
            if kind == "imu" and t_us > 10e6:
                errs.append(nav.estimate().state.speed_mps - truth[3])
        return float(np.sqrt(np.mean(np.square(errs))))

    # what remains is the accelerometer noise integrated over the 0.05 s (about 0.045 m/s)
    compensated, ignored = speed_rms(0.05), speed_rms(0.0)
    assert compensated < 0.07 and ignored > 1.5 * compensated


RTK = dataclasses.replace(CFG, gps_pos_sigma_m=0.03, gps_vel_sigma_mps=0.05)


def stalled(events, start_s, duration_s, stamps):
    """``events`` as a robot whose loop stalls from ``start_s`` for ``duration_s`` feeds them: no
    steering command or wheel reading in the stall (its control task does not run), its IMU
    samples and fixes read at once at its end. ``stamps``: "sent" (each with its own time, in
    the order sent: the MNAV's frames), "imu_first" (the IMU's first, then the fixes: a receiver
    on its own port read after the IMU), "read" (all at the read time: the samples on one
    instant, the fixes as received then)."""
    t0, t1 = int(start_s * 1e6), int((start_s + duration_s) * 1e6)
    out, held = [], []
    for ev in events:
        kind, t_us = ev[0], ev[1]
        if not t0 <= t_us < t1:
            if held and t_us >= t1:
                if stamps == "imu_first":
                    held.sort(key=lambda e: e[0] != "imu")
                elif stamps == "read":
                    held = [(k, t1 - 1, imu(t1 - 1, -d.gyro_z_radps, d.accel_x_mps2) if k == "imu" else d, tr)
                            for k, _, d, tr in held]
                out += held
                held = []
            out.append(ev)
        elif kind in ("imu", "gps"):
            held.append(ev)
    return out


@pytest.mark.parametrize("stamps, duration_s", [("sent", 0.3), ("imu_first", 0.5)])
def test_a_backlog_read_after_a_stall_is_taken_in_time_order(stamps, duration_s):
    """RTK fixes (3 cm), 5 m/s in 0.3 rad steering swings; the loop stalls at 20 s (the
    steering held, no wheel speed) and reads the backlog at once. Each sample at its own time,
    the fixes in the IMU's order or after it (0.6 s old at most: compared with the state then
    through the predicted motion since): every fix is accepted, nothing is reacquired, and the
    position does not jump: the error vector after the backlog is within 4 cm of the one before
    the stall, and that change within 2 cm of the filter's own over the same span unstalled
    (the measured 0.8 and 2.8 cm against 0.2 and 1.8 cm)."""
    held_steer = lambda t: 0.3 * math.sin(0.5 * 20.0) if 20.0 <= t < 20.0 + duration_s else 0.3 * math.sin(0.5 * t)
    events = truth_run(seconds=30.0, seed=11, steer=held_steer, gps_pos_sigma=0.03, gps_vel_sigma=0.05)
    jump, nav = backlog_jump(stalled(events, 20.0, duration_s, stamps), 20.0, duration_s)
    own, _ = backlog_jump(events, 20.0, duration_s)
    assert jump < 0.04 and jump < own + 0.02
    assert nav.counters.rejected.get("gps_position", 0) == 0 and nav.counters.reacquisitions == 0
    assert nav.counters.out_of_order == 0 and nav.counters.late == 0


def test_a_backlog_on_the_read_time_is_refused_and_jumps():
    """The same 0.3 s backlog all on its read time (what a driver that stamps the poll's time
    gives): the samples collapse onto one instant (out of order), the fixes are taken as 0.1 s
    old when they are up to 0.4 s old and refused, and the position jumps (22 cm)."""
    held_steer = lambda t: 0.3 * math.sin(0.5 * 20.0) if 20.0 <= t < 20.3 else 0.3 * math.sin(0.5 * t)
    events = truth_run(seconds=30.0, seed=11, steer=held_steer, gps_pos_sigma=0.03, gps_vel_sigma=0.05)
    jump, nav = backlog_jump(stalled(events, 20.0, 0.3, "read"), 20.0, 0.3)
    assert nav.counters.out_of_order >= 10 and nav.counters.rejected.get("gps_position", 0) >= 1
    assert jump > 0.1


def backlog_jump(events, start_s, duration_s):
    """Feed ``events`` (RTK); the change of the position error vector from the last IMU sample
    before the stall to the first tick after the backlog, and the filter."""
    nav = NavFilter(RTK)
    errors = {}

    def record(nav, truth):
        e = nav.estimate().state
        errors[nav.t_us] = (e.x_m - truth[0], e.y_m - truth[1])
    for kind, t_us, data, truth in events:
        feed_one(nav, kind, t_us, data)
        if kind == "imu" and nav.t_us == data.t_us:
            record(nav, truth)
        if t_us >= (start_s + duration_s) * 1e6 and kind == "steer":
            break
    before = errors[max(t for t in errors if t < start_s * 1e6)]
    after_t = max(errors)
    after = errors[after_t]
    for kind, t_us, data, truth in events:      # the rest of the run, for the counters
        if t_us > after_t:
            feed_one(nav, kind, t_us, data)
    return math.hypot(after[0] - before[0], after[1] - before[1]), nav


def mag_imu(t_us, heading_rad, field_n_t=2.2e-5, declination_rad=0.0):
    """An IMU sample standing still, heading ``heading_rad`` (east, counter-clockwise), its
    magnetometer in a field ``declination_rad`` east of true north."""
    psi = math.pi / 2.0 - heading_rad - declination_rad      # from magnetic north, clockwise
    return ImuSample(t_us, 0.0, 0.0, -9.81, 0.0, 0.0, 0.0, field_n_t * math.cos(psi), -field_n_t * math.sin(psi),
                     4.5e-5, 25.0, 25.0, 25.0, 0.0, 0.0)


@pytest.mark.parametrize("heading_deg", [-170.0, -45.0, 0.0, 30.0, 135.0])
def test_a_standing_robot_takes_its_heading_from_the_magnetometer(heading_deg):
    """Powered on (or restarted) standing, the GPS gives no course: the magnetometer starts
    the heading, off by the declination the robot was not told, and it is healthy."""
    nav = NavFilter(CFG)
    truth = math.radians(heading_deg)
    nav.imu(mag_imu(0, truth, declination_rad=math.radians(-1.0)))
    nav.wheel_speed(0.0)
    for k in range(1, 5):
        nav.imu(mag_imu(k * 20_000, truth, declination_rad=math.radians(-1.0)))
    nav.gps(100_000, 0.0, 0.0, 0.0, 0.0)
    est = nav.estimate()
    assert est.heading_ok and nav.counters.mag_alignments == 1
    assert abs(math.degrees(math.remainder(est.state.heading_rad - truth, 2 * math.pi)) + 1.0) < 0.1


def test_a_moving_robot_takes_its_heading_from_the_gps_course_not_the_magnetometer():
    nav = NavFilter(CFG)
    nav.imu(mag_imu(0, 0.3))
    nav.wheel_speed(5.0)
    nav.imu(mag_imu(20_000, 0.3))
    nav.imu(ImuSample(40_000, 0.0, 0.0, -9.81, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0, 25.0, 25.0, 25.0, 0.0, 0.0))
    assert nav.counters.mag_alignments == 0 and not nav.estimate().heading_ok


def test_the_filters_steps_are_filterpys_extended_kalman_filter():
    """``Ekf`` is filterpy's ExtendedKalmanFilter written out in numpy (the robot does not import
    filterpy, whose package import pulls in scipy.stats): over random predictions and 2-row
    updates both give the same x and P, so a change of filterpy's equations shows here."""
    from filterpy.kalman import ExtendedKalmanFilter

    from firmware_py.estimator.nav_filter import Ekf

    rng = np.random.default_rng(3)
    n = 8

    def fx(x, u):
        return x + u * np.sin(x)                 # any nonlinear transition

    class Reference(ExtendedKalmanFilter):
        def predict_x(self, u=0):
            self.x = fx(self.x, u)

    ours, ref = Ekf(n, fx), Reference(dim_x=n, dim_z=2)
    a = rng.normal(size=(n, n))
    ours.x, ours.P = rng.normal(size=n), a @ a.T + np.eye(n)
    ref.x, ref.P = ours.x.copy(), ours.P.copy()
    for _ in range(50):
        f = np.eye(n) + 0.05 * rng.normal(size=(n, n))
        q = np.diag(rng.uniform(1e-4, 1e-2, n))
        ours.F, ours.q, ref.F, ref.Q = f, np.diag(q).copy(), f, q      # ours keeps a diagonal Q as its diagonal
        u = rng.uniform(0.01, 0.05)
        ours.predict(u)
        ref.predict(u=u)
        h = rng.normal(size=(2, n))
        r = np.diag(rng.uniform(0.1, 1.0, 2))
        z = h @ ref.x + rng.normal(size=2)
        ours.update(z - h @ ours.x, h, r)
        ref.update(z, HJacobian=lambda _x: h, Hx=lambda x: h @ x, R=r)
        np.testing.assert_allclose(ours.x, ref.x, rtol=1e-10, atol=1e-12)
        np.testing.assert_allclose(ours.P, ref.P, rtol=1e-10, atol=1e-12)
