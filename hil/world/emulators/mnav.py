"""MNAV100CA emulator: the simulated robot's motion -> the exact bytes the device sends, and
the bytes the host sends -> the device's state (mode, baud, rate, servo outputs).

Sensor model (all draws from the seed; the estimator issue refines the GPS error model):

* Accelerometers measure specific force in the sensor axes (x forward, y right, z down) of a
  level robot, at the device ``lever_m`` ahead of the rear axle: (v' - lever w^2,
  -(v w + lever w'), -g), plus white noise and a constant bias.
* Gyros: (0, 0, -w) (yaw rate about the down axis), plus white noise and a constant bias.
* Magnetometer: the local Earth field (``field_ned_t``) rotated into the body axes by the heading.
* GPS: content refreshes at ``gps_rate_hz`` (4 Hz) inside the 50 Hz packets, ``gps_latency_s``
  late, with white position and velocity noise, or the error of a ``firmware_py.hil.world.gps_error`` model
  (white plus the part shared by all robots); position from the local ENU frame to geodetic
  by pymap3d about ``origin``; ITOW in milliseconds of the fix.
* Quantisation and saturation are the device's own (``codec.imu_counts``).

The host side: the three documented commands are recognised (and counted), the baud switch
is remembered (``baud``), and 'SS' servo packets give ``servo_pulses_us``.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
import pymap3d

from firmware_py.drivers.mnav import codec
from firmware_py.kernel.messages import GpsFix, ImuSample

G = 9.80665
# the local Earth field, north-east-down (T): 22 uT horizontal, 1 deg west of true north (the
# robots are not told the declination: their config's default is 0)
FIELD_NED_T = (2.2e-5 * math.cos(math.radians(-1.0)), 2.2e-5 * math.sin(math.radians(-1.0)), 4.5e-5)


@dataclass(frozen=True)
class MnavNoise:
    accel_sigma_mps2: float = 0.05
    accel_bias_mps2: float = 0.05        # each axis drawn once, uniform in +-this
    gyro_sigma_radps: float = 0.002
    gyro_bias_radps: float = 0.005
    mag_sigma_t: float = 2e-7
    gps_pos_sigma_m: float = 1.0
    gps_vel_sigma_mps: float = 0.1


def ideal_imu(truth: "Truth") -> tuple[np.ndarray, np.ndarray]:
    """What perfect accelerometers and gyros (sensor axes x forward, y right, z down) read on
    the planar robot: specific force (v' - lever w^2, -(v w + lever w'), -g) and rate (0, 0, -w)."""
    w, lever = truth.yaw_rate_radps, truth.lever_m
    a = np.array((truth.accel_mps2 - lever * w * w, -(truth.speed_mps * w + lever * truth.yaw_accel_radps2), -G))
    return a, np.array((0.0, 0.0, -w))


@dataclass(frozen=True)
class Truth:
    """What the emulator needs of the simulated robot at one instant."""

    t_us: int
    x_m: float            # east, local frame
    y_m: float            # north
    heading_rad: float    # counter-clockwise from east
    speed_mps: float
    accel_mps2: float     # dv/dt
    yaw_rate_radps: float
    vel_e_mps: float      # the device's velocity, world frame
    vel_n_mps: float
    lever_m: float = 0.0            # the device this far ahead of the rear axle
    yaw_accel_radps2: float = 0.0


def _between(a: Truth, b: Truth, t_us: int) -> Truth:
    """The truth at ``t_us``, linearly between ``a`` and ``b`` (``a`` itself at or before it)."""
    if t_us <= a.t_us or b.t_us <= a.t_us:
        return a
    w = min((t_us - a.t_us) / (b.t_us - a.t_us), 1.0)
    return Truth(int(t_us), *(x + w * (y - x) for x, y in zip(
        (a.x_m, a.y_m, a.heading_rad, a.speed_mps, a.accel_mps2, a.yaw_rate_radps, a.vel_e_mps, a.vel_n_mps),
        (b.x_m, b.y_m, b.heading_rad, b.speed_mps, b.accel_mps2, b.yaw_rate_radps, b.vel_e_mps, b.vel_n_mps))),
                 a.lever_m, a.yaw_accel_radps2)


class MnavEmulator:
    def __init__(self, seed: int = 0, packet: str = "N", gps_rate_hz: float = 4.0, gps_latency_s: float = 0.1,
                 origin: tuple[float, float, float] = (37.9514, -91.7713, 300.0),
                 field_ned_t: tuple[float, float, float] = FIELD_NED_T,
                 noise: MnavNoise = MnavNoise(), manual_override: bool = False, itow_bytes: int = 2,
                 gps_error=None, gps_phase_us: int = 0) -> None:
        self.packet = packet
        self.rng = np.random.default_rng(seed)
        self.noise = noise
        self.origin = origin
        self.field_ned_t = field_ned_t
        self.gps_period_us = int(round(1e6 / gps_rate_hz))
        self.gps_latency_us = int(round(gps_latency_s * 1e6))
        self.itow_bytes = itow_bytes
        self.gps_error = gps_error          # firmware_py.hil.world.gps_error.GpsErrorModel: replaces the white GPS noise
        self.accel_bias = self.rng.uniform(-noise.accel_bias_mps2, noise.accel_bias_mps2, 3)
        self.gyro_bias = self.rng.uniform(-noise.gyro_bias_radps, noise.gyro_bias_radps, 3)
        self.manual_override = manual_override
        self._history: list[Truth] = []           # for the GPS latency
        self._gps: codec.GpsFields | None = None
        if not 0 <= gps_phase_us < self.gps_period_us:
            raise ValueError(f"gps_phase_us must be in [0, {self.gps_period_us}), got {gps_phase_us}")
        self._next_gps_us = gps_phase_us    # this receiver's fix epochs: phase + k / gps_rate_hz
        self.gps_available = True
        self.no_fix_frames = 0              # frames sent without a fix while the GPS was unavailable
        self.manual_frames = 0              # frames sent with the R/C switch on manual
        # host side
        self.baud = 38400
        self.commands_seen: list[bytes] = []
        self.servo_pulses_us: tuple[float, ...] | None = None
        self._host = bytearray()

    # -- device -> host -------------------------------------------------------------------

    def imu(self, truth: Truth) -> ImuSample:
        n = self.noise
        a, w = ideal_imu(truth)
        a = a + self.accel_bias + self.rng.normal(0.0, n.accel_sigma_mps2, 3)
        w = w + self.gyro_bias + self.rng.normal(0.0, n.gyro_sigma_radps, 3)
        psi = math.pi / 2.0 - truth.heading_rad           # heading from north, clockwise
        fn, fe, fd = self.field_ned_t
        m = np.array((fn * math.cos(psi) + fe * math.sin(psi), -fn * math.sin(psi) + fe * math.cos(psi), fd))
        m = m + self.rng.normal(0.0, n.mag_sigma_t, 3)
        return ImuSample(truth.t_us, *a, *w, *m, 25.0, 25.0, 25.0, self.origin[2], 0.0)

    def _gps_fields(self, truth: Truth, itow_ms: int, sent_us: int) -> codec.GpsFields:
        """The fix of ``truth`` (where the robot was), sent at ``sent_us``. The scenario's GPS
        error process is asked at the sending time: the robots' receivers have latencies of
        their own, and the process, shared by them and queried in time order, moves over tens
        of seconds (the difference of a fraction of a second is far inside its noise)."""
        n = self.noise
        if self.gps_error is not None:
            dx, dy = self.gps_error.error_m(sent_us)
            dve, dvn = self.gps_error.velocity_error_mps()
        else:
            dx, dy = self.rng.normal(0.0, n.gps_pos_sigma_m, 2)
            dve, dvn = self.rng.normal(0.0, n.gps_vel_sigma_mps, 2)
        lat, lon, alt = pymap3d.enu2geodetic(truth.x_m + dx, truth.y_m + dy, 0.0, *self.origin)
        vn, ve = truth.vel_n_mps + dvn, truth.vel_e_mps + dve
        return codec.gps_fields(GpsFix(truth.t_us, float(lat), float(lon), float(alt), float(vn), float(ve), 0.0,
                                       itow_ms, True))

    def frame(self, truth: Truth) -> bytes:
        """The packet the device sends at ``truth.t_us``."""
        self._history.append(truth)
        if not self.gps_available:          # no fix (an outage, a tunnel): the receiver sends zeros
            self._gps = codec.GpsFields(0, 0, 0, 0, 0, 0, 0)
            self.no_fix_frames += 1
        elif self.packet.upper() in ("N", "I") and truth.t_us >= self._next_gps_us:
            # the fix describes where the robot was gps_latency_s ago (between two frames' truths:
            # linearly between them)
            t_fix = truth.t_us - self.gps_latency_us
            while len(self._history) > 1 and self._history[1].t_us <= t_fix:
                self._history.pop(0)
            then = _between(self._history[0], self._history[1], t_fix) if len(self._history) > 1 else self._history[0]
            self._gps = self._gps_fields(then, (then.t_us // 1000) % (1 << 32), truth.t_us)
            self._next_gps_us += self.gps_period_us * max(1, (truth.t_us - self._next_gps_us) // self.gps_period_us + 1)
        elif len(self._history) > 4096:
            del self._history[:2048]
        self.manual_frames += self.manual_override
        channels = (32768,) * 4 + ((20000,) if self.manual_override else (8000,)) + (32768,) * 3
        counts = codec.imu_counts(self.imu(truth))
        attitude = None
        if self.packet == "I":
            attitude = (0, 0, codec._clip16((math.pi / 2.0 - truth.heading_rad) / codec.ATTITUDE_RAD))
        gps = self._gps if self._gps is not None else codec.GpsFields(0, 0, 0, 0, 0, 0, 0)
        return codec.encode_frame(self.packet, counts, channels, 0, gps if self.packet.upper() != "S" else None,
                                  attitude, self.itow_bytes)

    # -- host -> device -------------------------------------------------------------------

    def receive(self, data: bytes) -> None:
        """Bytes from the host: the documented commands, and 'SS' servo packets."""
        buf = self._host
        buf += data
        while True:
            start = buf.find(codec.SYNC)
            if start < 0:
                del buf[:max(0, len(buf) - 1)]
                return
            del buf[:start]
            if len(buf) < 4:
                return
            if buf[3] == ord("S") and buf[2] == ord("S"):
                from firmware_py.drivers.pwm import mnav_ss
                if len(buf) < mnav_ss.PACKET_LENGTH:
                    return
                pulses = mnav_ss.decode_packet(bytes(buf[:mnav_ss.PACKET_LENGTH]))
                if pulses is not None:
                    self.servo_pulses_us = pulses
                    del buf[:mnav_ss.PACKET_LENGTH]
                else:
                    del buf[:1]
                continue
            if len(buf) < 11:
                return
            frame = bytes(buf[:11])
            if frame in (codec.CMD_SCALED_MODE, codec.CMD_SAMPLE_RATE, codec.CMD_CHANGE_BAUD):
                self.commands_seen.append(frame)
                if frame == codec.CMD_CHANGE_BAUD:
                    self.baud = 57600
                del buf[:11]
            else:
                del buf[:1]
