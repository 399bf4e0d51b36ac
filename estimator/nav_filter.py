"""The navigation filter: an extended Kalman filter over the car-like model.

The filter's two steps are filterpy's ``ExtendedKalmanFilter`` equations written out in numpy
(``Ekf`` below; the prediction P = F P F^T + Q with the nonlinear x = f(x, u), the update
in Joseph form), in filterpy's vocabulary: x, P, F, Q, H, R, y, S, K. Written by hand
because filterpy's EKF module imports ``scipy.linalg`` and its package import pulls in
``scipy.stats``: 60 MiB of a robot process whose whole budget is 48. A test steps both on
the same inputs and requires the same x and P (``tests/test_nav_filter.py``), so a change of
filterpy's equations shows.

State x:

    0 px, 1 py      position of the reference point (the IMU / GPS antenna) in the local
                    tangent plane, east and north, metres (origin: the first good fix or
                    the configured one; geodesy by ``kernel.geodesy``)
    2 theta         heading, counter-clockwise from east
    3 v             longitudinal speed of the rear axle
    4 phi           steering angle (the robot has no sensor for it)
    5 b_g           gyro bias, rad/s (about the vertical)
    6 b_a           accelerometer bias, m/s^2 (longitudinal)
    7 k_w           wheel-speed scale (tyre radius error), dimensionless

Prediction at every IMU sample (the IMU is the input): w = -gyro_z - b_g (sensor z down),
a = accel_x - b_a; the reference point, ``lever_m`` ahead of the rear axle, moves at
v (cos, sin)(theta) + lever w (-sin, cos)(theta) (no side slip); theta' = w; v' = a;
phi' = (u - phi) / tau_s with the last steering command u, eq (23) (a random walk when
there is no command).

Updates, each a gated measurement (Mahalanobis distance against the chi-square bound;
rejections counted per sensor):

Late measurements are compared with the state as it was when they were true. The filter
keeps the last ``max_delay_s`` of its own predicted motion (running sums of the prediction
increments of position, heading and speed, no update in them, and the yaw rate), and takes
the state back by what was predicted since (``_motion_since``): exact to the model over any
manoeuvre, where a constant-rate extrapolation is not (in a 0.3 rad/s turn 0.1 s of latency
is 0.03 rad of direction, 0.16 m/s at 5 m/s; braking at 3 m/s^2 another 0.3 m/s).

* GPS velocity (east, north) of the reference point, valid ``gps_latency_s`` before it
  arrives: heading and speed then, with the yaw rate then for the lever-arm term; R grows by
  the accelerometer and gyro noise integrated since.
* GPS position, as late: the position now less the predicted displacement since.
* Wheel speed: k_w v (the rear wheels roll at the rear axle's speed) at the time the reading
  was true: an M/T speed is the mean over its span, centred ``age_s`` ago
  (``WheelSpeed.mean_age_s``).
* The car-like constraint, a pseudo-measurement 0 = w - v tan(phi) / L: it is what makes
  phi observable from the yaw rate and the speed (and ties the gyro bias to the wheels).
  While the wheels stand still it becomes a zero-rate update: the gyro then reads its bias.
* Heading (any absolute heading), optional.
* The magnetometer (in the IMU sample): only to start the heading, while the wheels read
  slower than ``course_min_speed_mps`` (standing: the GPS gives no course). Its heading is
  ``atan2(-m_y, m_x)`` (body x forward, y right, level ground) plus ``mag_declination_rad``,
  taken as ``mag_heading_sigma_rad`` (the motors' and the frame's iron bend it by degrees);
  the GPS course refines it once the robot drives. A robot powered on, or restarted, while
  standing can then drive off.

Time: every input is taken at the time it was true, in the order given; the samples carry the
time they were taken (the MNAV driver stamps each frame with the time the device sent it), so
a backlog read at once after the robot's loop stalled, fed in the order sent, is taken as it
would have been on time, its fixes gated against the state then.

Robustness: a sample older than the last IMU sample is dropped (``out_of_order``); a gap in
the IMU stream is bridged at the new sample's rate for up to ``max_imu_gap_s`` (counted in
``imu_gaps``; a recorded F1/10 run has a 1.8 s gap that a 0.1 s cap turned into a 55 deg
heading error); a GPS fix
older than ``max_delay_s`` is dropped (``late``); after ``reacquire_s`` of rejected GPS
positions the position is reset to the fix (the filter, not the GPS, was wrong), and
after ``speed_reacquire_s`` of rejected wheel speeds the speed is reset to the wheels
(``speed_reacquisitions``); an IMU sample at the accelerometer's or gyro's full scale
(``imu_saturated``: the MNAV reads +-2 g and +-200 deg/s, the thesis's plant exceeds both in
a hard transient) adds ``saturated_*_sigma`` of process noise, so the wheels and the GPS take
over; a saturated gyro's yaw rate is replaced by the car-like model's v tan(phi) / L when that
is larger (the true rate is beyond the full scale);
covariance symmetrised after every step; a step that would produce a non-finite state is
undone and counted (``numerical_resets``). Health: ``position_ok`` (position sigma below
``position_sigma_ok_m`` and a position fix within ``dead_reckoning_limit_s``),
``heading_ok`` (heading sigma below ``heading_sigma_ok_rad``).
"""

from __future__ import annotations

import math
from collections import deque
from dataclasses import dataclass, field

import numpy as np

from firmware_py.kernel.angles import wrap_angle
from firmware_py.kernel.messages import ImuSample, VehicleState
from firmware_py.kernel import thesis_robot
from firmware_py.kernel.tables import positive, ranged

PX, PY, TH, V, PHI, BG, BA, KW = range(8)
MIN_HORIZONTAL_FIELD_T = 5e-6     # the Earth's is 1e-5..4e-5 T but at the magnetic poles: below, no magnetometer
N = 8
CHI2_999 = {1: 10.828, 2: 13.816}


@dataclass(frozen=True)
class NavConfig:
    wheelbase_m: float = positive(thesis_robot.LENGTH_M)
    lever_m: float = 0.395         # reference point ahead of the rear axle (the CG: L/2)
    steer_tau_s: float = positive(thesis_robot.STEER_TAU_S)
    steer_limit_rad: float = positive(thesis_robot.STEER_LIMIT_RAD)
    gyro_sigma_radps: float = positive(0.003)          # white noise density x sqrt(rate)
    accel_sigma_mps2: float = positive(0.2)
    gyro_bias_walk_radps2: float = ranged(2e-5, 0.0)
    accel_bias_walk_mps3: float = ranged(2e-3, 0.0)
    wheel_scale_walk_per_s: float = ranged(1e-5, 0.0)
    steer_model_sigma_radps: float = positive(0.05)
    gps_latency_s: float = ranged(0.1, 0.0)
    gps_pos_sigma_m: float = positive(1.5)
    gps_vel_sigma_mps: float = positive(0.15)
    wheel_speed_sigma_mps: float = positive(0.05)
    carlike_sigma_radps: float = positive(0.02)
    carlike_min_speed_mps: float = ranged(0.5, 0.0)
    stationary_speed_mps: float = ranged(0.02, 0.0)        # wheels this slow ...
    stationary_hold_s: float = ranged(0.0, 0.0)            # ... for this long (0: at once): the robot stands still
    stationary_rate_sigma_radps: float = positive(0.002)
    heading_sigma_rad: float = positive(0.05)
    course_min_speed_mps: float = ranged(1.0, 0.0)         # the GPS velocity gives the heading from this speed
    mag_heading_sigma_rad: float = positive(math.radians(8.0))
    mag_declination_rad: float = 0.0          # the local declination (east positive): the robot's config
    gate: bool = True
    max_imu_gap_s: float = ranged(2.0, 0.0)     # a longer gap is bridged only this far (the IMU is lost)
    imu_gap_count_s: float = ranged(0.2, 0.0)   # gaps longer than this are counted
    max_delay_s: float = ranged(1.0, 0.0)
    reacquire_s: float = ranged(5.0, 0.0)
    speed_reacquire_s: float = ranged(1.0, 0.0)     # math.inf: never (a sliding car's wheels may disagree that long)
    accel_full_scale_mps2: float = positive(19.6)      # the MNAV100CA: +-2 g, +-200 deg/s
    gyro_full_scale_radps: float = positive(3.49)
    saturated_accel_sigma_mps2: float = positive(30.0)  # what a saturated accelerometer may be hiding
    saturated_gyro_sigma_radps: float = positive(0.3)   # the car-like model's yaw rate replaces a saturated gyro
    position_sigma_ok_m: float = positive(3.0)
    heading_sigma_ok_rad: float = positive(math.radians(10.0))
    dead_reckoning_limit_s: float = ranged(15.0, 0.0)     # a 10 s outage (a tunnel) is ridden through
    initial_position_sigma_m: float = positive(3.0)
    initial_heading_sigma_rad: float = positive(math.pi)
    initial_speed_sigma_mps: float = positive(1.0)
    initial_gyro_bias_sigma_radps: float = positive(0.01)
    initial_accel_bias_sigma_mps2: float = 0.2
    initial_wheel_scale_sigma: float = 0.05


@dataclass
class NavCounters:
    imu: int = 0
    imu_gaps: int = 0
    out_of_order: int = 0
    late: int = 0
    numerical_resets: int = 0
    reacquisitions: int = 0          # position reset to a GPS fix after reacquire_s of rejections
    speed_reacquisitions: int = 0    # speed reset to the wheels after speed_reacquire_s of rejections
    mag_alignments: int = 0          # the heading started from the magnetometer (standing)
    wheels_refused: int = 0          # ... not done: the GPS's speed disagreed with the wheels
    imu_saturated: int = 0           # IMU samples at the accelerometer's or gyro's full scale
    accepted: dict[str, int] = field(default_factory=dict)
    rejected: dict[str, int] = field(default_factory=dict)


@dataclass(frozen=True)
class NavEstimate:
    """The state the controllers need, its 1-sigma uncertainties and the health flags."""

    state: VehicleState
    position_sigma_m: float
    heading_sigma_rad: float
    speed_sigma_mps: float
    steer_sigma_rad: float
    gyro_bias_radps: float
    wheel_scale: float
    position_ok: bool
    heading_ok: bool


class Ekf:
    """An extended Kalman filter's state and its two steps, as filterpy's
    ``ExtendedKalmanFilter`` computes them (``predict`` with ``predict_x`` = ``fx``, and
    ``update`` with a Jacobian and a measurement function), without its bookkeeping. The
    process noise ``Q`` is diagonal here and kept as its diagonal, ``q``."""

    def __init__(self, dim_x: int, fx) -> None:
        self.x = np.zeros(dim_x)
        self.P = np.eye(dim_x)
        self.F = np.eye(dim_x)
        self.q = np.ones(dim_x)
        self.fx = fx
        self._I = np.eye(dim_x)

    def predict(self, u) -> None:
        """x = fx(x, u), P = F P F' + diag(q): new arrays (the old ones stay as they were)."""
        self.x = self.fx(self.x, u)
        p = self.F @ self.P @ self.F.T
        p.flat[::p.shape[0] + 1] += self.q
        self.P = p

    def update(self, y: np.ndarray, h: np.ndarray, r: np.ndarray) -> None:
        """y: the innovation z - h(x); h: the measurement's Jacobian at x; r: its covariance."""
        pht = self.P @ h.T
        s = h @ pht + r
        k = pht @ np.linalg.inv(s)
        self.x = self.x + k @ y
        i_kh = self._I - k @ h
        self.P = i_kh @ self.P @ i_kh.T + k @ r @ k.T


class NavFilter:
    def __init__(self, config: NavConfig = NavConfig()) -> None:
        self.cfg = config
        self.ekf = Ekf(N, self._fx)
        self._f = np.eye(N)                   # the transition's Jacobian, its entries set by _F
        self.ekf.x[KW] = 1.0
        c = config
        self.ekf.P = np.diag([c.initial_position_sigma_m ** 2] * 2 + [c.initial_heading_sigma_rad ** 2,
                              c.initial_speed_sigma_mps ** 2, 0.3 ** 2, c.initial_gyro_bias_sigma_radps ** 2,
                              c.initial_accel_bias_sigma_mps2 ** 2, c.initial_wheel_scale_sigma ** 2])
        self.counters = NavCounters()
        self.t_us: int | None = None          # time of the state (the last IMU sample)
        self.initialised_position = False
        self.initialised_heading = False
        self.steer_cmd_rad: float | None = None
        self._w = 0.0                         # the last bias-corrected yaw rate
        self._a_meas = 0.0                    # the last measured acceleration (bias not removed)
        self._accel_saturated = self._gyro_saturated = False
        self._wheel_rejecting_since_us: int | None = None
        # (t, sum px, sum py, sum theta, sum v, w): the predictions' own motion, for late data
        self._motion: deque[tuple[int, float, float, float, float, float]] = deque()
        self._wheel_mps: float | None = None  # the last wheel speed
        self._still_since_us: int | None = None   # the wheels have read (almost) 0 since
        self._gps_speed: tuple[int, float] | None = None   # (time, |velocity|) of the last GPS fix
        self._speed_initialised = False
        self._last_position_us: int | None = None
        self._rejecting_since_us: int | None = None

    # -- the model ----------------------------------------------------------------------

    def _ref_velocity(self, x: np.ndarray, w: float) -> tuple[float, float]:
        c, s = math.cos(x[TH]), math.sin(x[TH])
        lever = self.cfg.lever_m
        return x[V] * c - lever * w * s, x[V] * s + lever * w * c

    def _fx(self, x: np.ndarray, u) -> np.ndarray:
        dt, w_meas, a_meas = u
        w = w_meas - x[BG]
        a = a_meas - x[BA]
        vx, vy = self._ref_velocity(x, w)
        out = x.copy()
        out[PX] += vx * dt
        out[PY] += vy * dt
        out[TH] = x[TH] + w * dt
        out[V] += (a + self.cfg.lever_m * w * w) * dt     # the IMU, ahead of the axle, feels v' - lever w^2
        if self.steer_cmd_rad is not None:
            out[PHI] += (self.steer_cmd_rad - x[PHI]) / self.cfg.steer_tau_s * dt
        return out

    def _F(self, x: np.ndarray, dt: float, w: float) -> np.ndarray:
        c, s = math.cos(x[TH]), math.sin(x[TH])
        lever = self.cfg.lever_m
        f = self._f                # the identity but for these entries, every one set each call
        f[PX, TH] = (-x[V] * s - lever * w * c) * dt
        f[PX, V] = c * dt
        f[PX, BG] = lever * s * dt
        f[PY, TH] = (x[V] * c - lever * w * s) * dt
        f[PY, V] = s * dt
        f[PY, BG] = -lever * c * dt
        f[TH, BG] = -dt
        f[V, BA] = -dt
        f[V, BG] = -2.0 * lever * w * dt
        f[PHI, PHI] = 1.0 - dt / self.cfg.steer_tau_s if self.steer_cmd_rad is not None else 1.0
        return f

    def _Q(self, dt: float) -> np.ndarray:
        """The process noise's diagonal (the position's is 0: it integrates the speed)."""
        c = self.cfg
        q_th = c.gyro_sigma_radps ** 2 * dt
        q_v = c.accel_sigma_mps2 ** 2 * dt
        if self._accel_saturated:
            q_v += (c.saturated_accel_sigma_mps2 * dt) ** 2
        if self._gyro_saturated:
            q_th += (c.saturated_gyro_sigma_radps * dt) ** 2
        q_phi = c.steer_model_sigma_radps ** 2 * dt if self.steer_cmd_rad is not None else 0.1 ** 2 * dt
        q = [0.0] * N
        q[TH], q[V], q[PHI] = q_th, q_v, q_phi
        q[BG], q[BA], q[KW] = c.gyro_bias_walk_radps2 ** 2 * dt, c.accel_bias_walk_mps3 ** 2 * dt, \
            c.wheel_scale_walk_per_s ** 2 * dt
        return np.array(q)

    # -- inputs -------------------------------------------------------------------------

    def imu(self, sample: ImuSample) -> None:
        """Predict to the sample's time with it as the input."""
        w_meas, a_meas = -sample.gyro_z_radps, sample.accel_x_mps2
        if not (math.isfinite(w_meas) and math.isfinite(a_meas)):
            self.counters.rejected["imu"] = self.counters.rejected.get("imu", 0) + 1
            return
        if self.t_us is None:
            self.t_us = sample.t_us
            self._w = w_meas - self.ekf.x[BG]
            self._motion.append((sample.t_us, 0.0, 0.0, 0.0, 0.0, self._w))
            return
        if sample.t_us <= self.t_us:
            self.counters.out_of_order += 1
            return
        dt = (sample.t_us - self.t_us) * 1e-6
        if dt > self.cfg.imu_gap_count_s:
            self.counters.imu_gaps += 1      # bridged at this sample's rate, the noise growing with dt
        dt = min(dt, self.cfg.max_imu_gap_s)
        x0, p0 = self.ekf.x, self.ekf.P      # predict makes new arrays: these stay as they were
        w = w_meas - self.ekf.x[BG]
        c = self.cfg
        self._accel_saturated = abs(a_meas) >= 0.999 * c.accel_full_scale_mps2
        self._gyro_saturated = abs(w_meas) >= 0.999 * c.gyro_full_scale_radps
        if self._accel_saturated or self._gyro_saturated:
            self.counters.imu_saturated += 1     # the true rate is beyond the reading: trust it less
        if self._gyro_saturated:
            # the yaw rate is at least the full scale, in the measured direction: take the
            # car-like model's v tan(phi) / L when it says more (a hard turn at speed)
            x = self.ekf.x
            w_model = abs(x[V] * math.tan(x[PHI]) / c.wheelbase_m)
            w_meas = math.copysign(max(c.gyro_full_scale_radps, w_model), w_meas) + x[BG]
            w = w_meas - x[BG]
        self.ekf.F = self._F(self.ekf.x, dt, w)
        self.ekf.q = self._Q(dt)
        self.ekf.predict(u=(dt, w_meas, a_meas))
        self._w = w_meas - self.ekf.x[BG]
        self._a_meas = a_meas
        self.t_us = sample.t_us
        self.counters.imu += 1
        if self._finish(x0, p0):
            self._remember_motion(x0)
        if not self.initialised_heading:
            self._align_to_magnetometer(sample)

    def _align_to_magnetometer(self, sample: ImuSample) -> None:
        """Start the heading from the magnetometer while the robot stands (the module docstring)."""
        still = self._wheel_mps is not None and abs(self._wheel_mps) < self.cfg.course_min_speed_mps
        if not still or not (math.isfinite(sample.mag_x_t) and math.isfinite(sample.mag_y_t)) or \
                math.hypot(sample.mag_x_t, sample.mag_y_t) < MIN_HORIZONTAL_FIELD_T:
            return
        north_cw = math.atan2(-sample.mag_y_t, sample.mag_x_t) + self.cfg.mag_declination_rad
        self.heading(wrap_angle(math.pi / 2.0 - north_cw), self.cfg.mag_heading_sigma_rad)
        self.counters.mag_alignments += 1

    def _remember_motion(self, x0: np.ndarray) -> None:
        """Add this prediction's increments (px, py, theta, v; no update enters them) to the
        running sums, with the yaw rate, for the late measurements."""
        _, spx, spy, sth, sv, _ = self._motion[-1]
        x = self.ekf.x
        self._motion.append((self.t_us, spx + x[PX] - x0[PX], spy + x[PY] - x0[PY],
                             sth + wrap_angle(x[TH] - x0[TH]), sv + x[V] - x0[V], self._w))
        horizon_us = (self.cfg.max_delay_s + 0.2) * 1e6
        while len(self._motion) > 2 and self.t_us - self._motion[1][0] >= horizon_us:
            self._motion.popleft()

    def _motion_since(self, t_us: float) -> tuple[float, float, float, float, float]:
        """(dpx, dpy, dtheta, dv) predicted from ``t_us`` to now, and the yaw rate then
        (linear between IMU samples; clamped to the oldest sample remembered)."""
        m = self._motion
        last = m[-1]
        if t_us >= last[0]:
            return 0.0, 0.0, 0.0, 0.0, last[5]
        i = len(m) - 1
        while i > 0 and m[i - 1][0] > t_us:
            i -= 1
        if i == 0:
            then = m[0]
        else:
            a, b = m[i - 1], m[i]
            f = (t_us - a[0]) / (b[0] - a[0])
            then = tuple(a[j] + f * (b[j] - a[j]) for j in range(6))
        return (last[1] - then[1], last[2] - then[2], last[3] - then[3], last[4] - then[4], then[5])

    def steering_command(self, steer_cmd_rad: float) -> None:
        """The last commanded steering angle u of (23), clipped to the limit."""
        if math.isfinite(steer_cmd_rad):
            lim = self.cfg.steer_limit_rad
            self.steer_cmd_rad = min(max(steer_cmd_rad, -lim), lim)

    def gps(self, t_rx_us: int, east_m: float, north_m: float, vel_e_mps: float | None = None,
            vel_n_mps: float | None = None, sigma_m: float | None = None) -> None:
        """A fix received at ``t_rx_us`` (already in the local frame), valid ``gps_latency_s`` earlier."""
        if self.t_us is None:
            return
        t_fix_us = t_rx_us - int(self.cfg.gps_latency_s * 1e6)
        age = (self.t_us - t_fix_us) * 1e-6
        if age > self.cfg.max_delay_s:
            self.counters.late += 1
            return
        r_pos = (sigma_m or self.cfg.gps_pos_sigma_m) ** 2
        if not self.initialised_position:
            self._reset_position(east_m, north_m, r_pos, t_fix_us)
            self.initialised_position = True
        else:
            accepted = self._update("gps_position", np.array((east_m, north_m)),
                                    lambda x: self._h_pos(x, t_fix_us), lambda x: self._H_pos(x, t_fix_us),
                                    np.eye(2) * r_pos)
            if accepted:
                self._last_position_us = self.t_us
                self._rejecting_since_us = None
            elif self.cfg.gate:
                if self._rejecting_since_us is None:
                    self._rejecting_since_us = self.t_us
                elif (self.t_us - self._rejecting_since_us) * 1e-6 > self.cfg.reacquire_s:
                    self._reset_position(east_m, north_m, r_pos, t_fix_us)
                    self.counters.reacquisitions += 1
                    self._rejecting_since_us = None
        if vel_e_mps is not None and vel_n_mps is not None and math.isfinite(vel_e_mps) and math.isfinite(vel_n_mps):
            speed = math.hypot(vel_e_mps, vel_n_mps)
            self._gps_speed = (self.t_us, speed)
            if not self.initialised_heading and speed > self.cfg.course_min_speed_mps:
                self.ekf.x[TH] = math.atan2(vel_n_mps, vel_e_mps)
                self.ekf.P[TH, :] = self.ekf.P[:, TH] = 0.0
                self.ekf.P[TH, TH] = (self.cfg.gps_vel_sigma_mps / speed) ** 2 * 4
                self.initialised_heading = True
            if self.initialised_heading:
                # plus the noise of the accelerations and turn rates integrated since the fix
                c, age_s = self.cfg, max(age, 0.0)
                r_vel = c.gps_vel_sigma_mps ** 2 + (c.accel_sigma_mps2 ** 2 + (speed * c.gyro_sigma_radps) ** 2) * age_s
                self._update("gps_velocity", np.array((vel_e_mps, vel_n_mps)),
                             lambda x: self._velocity_then(x, t_fix_us)[0], lambda x: self._velocity_then(x, t_fix_us)[1],
                             np.eye(2) * r_vel)

    def wheel_speed(self, speed_mps: float, sigma_mps: float | None = None, age_s: float = 0.0) -> None:
        """A wheel speed that is the mean over a window centred ``age_s`` before the filter's
        time (``WheelSpeed.mean_age_s``): compared with k_w v(then), v(then) = v less the
        predicted change since."""
        if self.t_us is None:
            return
        self._wheel_mps = speed_mps
        if not abs(speed_mps) < self.cfg.stationary_speed_mps:
            self._still_since_us = None
        elif self._still_since_us is None:
            self._still_since_us = self.t_us
        age = min(max(float(age_s), 0.0), self.cfg.max_delay_s) if math.isfinite(age_s) else 0.0
        dv = self._motion_since(self.t_us - age * 1e6)[3]
        # the reading's own noise, and that of the accelerations integrated since it was true
        r = (sigma_mps or self.cfg.wheel_speed_sigma_mps) ** 2 + self.cfg.accel_sigma_mps2 ** 2 * age
        if self._accel_saturated:      # the predicted change is wrong by what the reading hides
            r += (self.cfg.saturated_accel_sigma_mps2 * age) ** 2
        if not self._speed_initialised and math.isfinite(speed_mps):
            self._set_speed(speed_mps, dv, r)
            self._speed_initialised = True    # the first reading starts the speed
            return
        x = self.ekf.x
        if self._update_scalar("wheel_speed", speed_mps - x[KW] * (x[V] - dv), self._row({V: x[KW], KW: x[V] - dv}), r):
            self._wheel_rejecting_since_us = None
        elif self.cfg.gate and math.isfinite(speed_mps):
            if self._wheel_rejecting_since_us is None:
                self._wheel_rejecting_since_us = self.t_us
            elif (self.t_us - self._wheel_rejecting_since_us) * 1e-6 > self.cfg.speed_reacquire_s:
                # a glitch is one reading; this long a disagreement means the filter is wrong --
                # unless the GPS's speed, fresh, sides with the filter: then the wheels are (a
                # stuck or slipping encoder), and taking them would stop a moving robot on paper
                gps = self._gps_speed
                if gps is not None and (self.t_us - gps[0]) * 1e-6 < 2.0 and \
                        abs(gps[1] - abs(speed_mps)) > max(1.0, 0.2 * gps[1]):
                    self.counters.wheels_refused += 1
                    return
                self._set_speed(speed_mps, dv, r)
                self.counters.speed_reacquisitions += 1
                self._wheel_rejecting_since_us = None

    def _set_speed(self, wheel_mps: float, dv: float, r: float) -> None:
        """v from a wheel reading alone (its variance r), uncorrelated with the rest; ``dv``
        the predicted change since the reading's time."""
        x, p = self.ekf.x, self.ekf.P
        x[V] = wheel_mps / x[KW] + dv
        p[V, :] = p[:, V] = 0.0
        p[V, V] = r

    def carlike(self) -> None:
        """The no-side-slip constraint as a pseudo-measurement: 0 = w - v tan(phi) / L."""
        if self.t_us is None:
            return
        x = self.ekf.x
        w_meas = self._w + x[BG]
        if self._still_since_us is not None and \
                (self.t_us - self._still_since_us) * 1e-6 >= self.cfg.stationary_hold_s:
            # standing still: the true yaw rate is zero, so the gyro reads its bias
            self._update_scalar("stationary", w_meas - x[BG], self._row({BG: 1.0}),
                                self.cfg.stationary_rate_sigma_radps ** 2)
            return
        if abs(x[V]) < self.cfg.carlike_min_speed_mps:
            return
        length = self.cfg.wheelbase_m
        t = math.tan(x[PHI])
        self._update_scalar("carlike", -(w_meas - x[BG] - x[V] * t / length),
                            self._row({BG: -1.0, V: -t / length, PHI: -x[V] * (1.0 + t * t) / length}),
                            self.cfg.carlike_sigma_radps ** 2)

    def heading(self, heading_rad: float, sigma_rad: float | None = None) -> None:
        if self.t_us is None or not math.isfinite(heading_rad):
            return
        if not self.initialised_heading:
            self.ekf.x[TH] = heading_rad
            self.ekf.P[TH, TH] = (sigma_rad or self.cfg.heading_sigma_rad) ** 2
            self.initialised_heading = True
            return
        self._update_scalar("heading", wrap_angle(heading_rad - self.ekf.x[TH]), self._row({TH: 1.0}),   # no 2 pi jumps
                            (sigma_rad or self.cfg.heading_sigma_rad) ** 2)

    def set_pose(self, east_m: float, north_m: float, heading_rad: float, sigma_m: float = 0.05,
                 sigma_rad: float = 0.01) -> None:
        """A known starting pose (no GPS, e.g. an indoor run aligned to its reference)."""
        self.ekf.x[PX], self.ekf.x[PY], self.ekf.x[TH] = east_m, north_m, heading_rad
        for i, s in ((PX, sigma_m), (PY, sigma_m), (TH, sigma_rad)):
            self.ekf.P[i, :] = self.ekf.P[:, i] = 0.0
            self.ekf.P[i, i] = s * s
        self.initialised_position = self.initialised_heading = True
        self._last_position_us = self.t_us

    # -- measurement models ---------------------------------------------------------------

    @staticmethod
    def _row(entries: dict[int, float]) -> np.ndarray:
        """A one-row measurement's Jacobian (N,) from its non-zero entries."""
        h = np.zeros(N)
        for i, v in entries.items():
            h[i] = v
        return h

    def _velocity_then(self, x: np.ndarray, t_us: float) -> tuple[np.ndarray, np.ndarray]:
        """The reference point's velocity at ``t_us``: heading and speed now less the
        predicted change since, the yaw rate then; and its Jacobian."""
        _, _, dth, dv, w = self._motion_since(t_us)
        lever = self.cfg.lever_m
        th, v = x[TH] - dth, x[V] - dv
        c, s = math.cos(th), math.sin(th)
        vel = np.array((v * c - lever * w * s, v * s + lever * w * c))
        jac = np.zeros((2, N))
        jac[0, TH], jac[0, V], jac[0, BG] = -v * s - lever * w * c, c, lever * s
        jac[1, TH], jac[1, V], jac[1, BG] = v * c - lever * w * s, s, -lever * c
        return vel, jac

    def _h_pos(self, x: np.ndarray, t_us: float) -> np.ndarray:
        """The position at ``t_us``: now less the predicted displacement since."""
        dpx, dpy, _, _, _ = self._motion_since(t_us)
        return np.array((x[PX] - dpx, x[PY] - dpy))

    def _H_pos(self, x: np.ndarray, t_us: float) -> np.ndarray:
        dpx, dpy, _, _, _ = self._motion_since(t_us)
        h = np.zeros((2, N))
        h[0, PX] = h[1, PY] = 1.0
        h[0, TH], h[1, TH] = dpy, -dpx      # a heading correction turns the displacement too
        return h

    def _update(self, name: str, z: np.ndarray, hx, hjac, r: np.ndarray) -> bool:
        if not np.isfinite(z).all():
            self.counters.rejected[name] = self.counters.rejected.get(name, 0) + 1
            return False
        ekf = self.ekf
        h = hjac(ekf.x)
        y = z - hx(ekf.x)
        s = h @ ekf.P @ h.T + r
        try:
            d2 = float(y @ np.linalg.solve(s, y))
        except np.linalg.LinAlgError:
            d2 = math.inf
        if self.cfg.gate and not d2 <= CHI2_999[len(z)]:
            self.counters.rejected[name] = self.counters.rejected.get(name, 0) + 1
            return False
        x0, p0 = ekf.x, ekf.P                # update makes new arrays: these stay as they were
        ekf.update(y, h, r)
        self.counters.accepted[name] = self.counters.accepted.get(name, 0) + 1
        return self._finish(x0, p0)

    def _update_scalar(self, name: str, y: float, h: np.ndarray, r: float) -> bool:
        """A one-row measurement, its innovation ``y`` (z - h(x)), Jacobian ``h`` (N,) and
        variance ``r``: the same Kalman update as ``Ekf.update`` (the optimal gain, for which
        its Joseph form equals P - P h' h P / s), without the general matrix path: these run
        several times per tick (wheel speed, the car-like constraint). A non-finite ``y`` (the
        measurement) is rejected."""
        if not math.isfinite(y):
            self.counters.rejected[name] = self.counters.rejected.get(name, 0) + 1
            return False
        ekf = self.ekf
        ph = ekf.P @ h
        s = float(h @ ph) + r
        if not s > 0.0:
            self.counters.numerical_resets += 1
            return False
        if self.cfg.gate and not y * y / s <= CHI2_999[1]:
            self.counters.rejected[name] = self.counters.rejected.get(name, 0) + 1
            return False
        x = ekf.x + ph * (y / s)
        p = ekf.P - ph[:, None] * (ph / s)      # P - ph ph' / s
        # the new state and covariance are built aside: taken only when finite and with a
        # positive diagonal (the old ones stay otherwise, nothing to undo)
        if not math.isfinite(x.sum() + p.sum()) or p.diagonal().min() <= 0.0:
            self.counters.numerical_resets += 1
            return False
        x[TH] = wrap_angle(x[TH])
        ekf.x, ekf.P = x, p
        self.counters.accepted[name] = self.counters.accepted.get(name, 0) + 1
        return True

    def _finish(self, x0: np.ndarray, p0: np.ndarray) -> bool:
        ekf = self.ekf
        p = ekf.P = 0.5 * (ekf.P + ekf.P.T)
        if not (math.isfinite(ekf.x.sum()) and math.isfinite(p.sum())) or p.diagonal().min() <= 0.0:
            ekf.x, ekf.P = x0, p0
            self.counters.numerical_resets += 1
            return False
        ekf.x[TH] = wrap_angle(ekf.x[TH])
        return True

    def _reset_position(self, east_m: float, north_m: float, r_pos: float, t_fix_us: int) -> None:
        """The position from a fix alone: where the fix was, plus the predicted motion since
        (the fix is ``gps_latency_s`` old: at 5 m/s half a metre), uncorrelated with the rest;
        its variance also holds what the speed's own uncertainty makes of that motion."""
        dpx, dpy, _, _, _ = self._motion_since(t_fix_us)
        age_s = max((self.t_us - t_fix_us) * 1e-6, 0.0)
        var = r_pos + min(self.ekf.P[V, V], 100.0) * age_s * age_s
        self.ekf.x[PX], self.ekf.x[PY] = east_m + dpx, north_m + dpy
        for i in (PX, PY):
            self.ekf.P[i, :] = self.ekf.P[:, i] = 0.0
            self.ekf.P[i, i] = var
        self._last_position_us = self.t_us

    # -- output -------------------------------------------------------------------------

    @property
    def ready(self) -> bool:
        """Position, heading and speed have each been initialised from a measurement."""
        return self.initialised_position and self.initialised_heading and self._speed_initialised

    def estimate(self) -> NavEstimate | None:
        if self.t_us is None:
            return None
        x, p, c = self.ekf.x, self.ekf.P, self.cfg
        pos_sigma = math.sqrt(max(p[PX, PX], p[PY, PY]))
        head_sigma = math.sqrt(p[TH, TH])
        fresh = self._last_position_us is not None and (self.t_us - self._last_position_us) * 1e-6 <= c.dead_reckoning_limit_s
        state = VehicleState(self.t_us, float(x[PX]), float(x[PY]), float(x[TH]), float(x[V]), float(x[PHI]),
                             float(self._w))
        return NavEstimate(state, pos_sigma, head_sigma, math.sqrt(p[V, V]), math.sqrt(p[PHI, PHI]),
                           float(x[BG]), float(x[KW]),
                           self.initialised_position and fresh and pos_sigma <= c.position_sigma_ok_m,
                           self.initialised_heading and head_sigma <= c.heading_sigma_ok_rad)


MAX_EXTRAPOLATION_S = 0.1


def extrapolate(state: VehicleState, t_us: int) -> VehicleState:
    """``state`` carried forward to ``t_us`` at its speed and yaw rate (an arc): the estimate
    is as of the last IMU sample, and the control tick that uses it comes up to a sample
    period later (more when the MNAV's packets are late). At most ``MAX_EXTRAPOLATION_S``."""
    dt = min(max((t_us - state.t_us) * 1e-6, 0.0), MAX_EXTRAPOLATION_S)
    if dt == 0.0:
        return state
    mid = state.heading_rad + 0.5 * state.yaw_rate_radps * dt
    d = state.speed_mps * dt
    return VehicleState(t_us, state.x_m + d * math.cos(mid), state.y_m + d * math.sin(mid),
                        wrap_angle(state.heading_rad + state.yaw_rate_radps * dt), state.speed_mps, state.steer_rad,
                        state.yaw_rate_radps)
