"""Real vehicle recordings (``hil/data/recordings``, their sources and licences in its README) as time-ordered streams of the drivers' messages
plus their own reference trajectory, so the navigation filter meets the world.

* ``comma2k19``: a Toyota RAV4 on a highway, 60 s. IMU [forward, right, down] at ~104 Hz (the
  bias-corrected gyro), CAN speed at ~83 Hz, u-blox fixes at ~10 Hz [lat, lon, speed, utc,
  alt, bearing], the steering-wheel angle (a "command" through the steering ratio); the
  reference is the tightly coupled INS/GNSS/vision pose (``global_pose``, ECEF, 20 Hz),
  compared in the local frame of the first fix; its heading is the direction of its velocity
  (the direction of travel, like the filter's).
* ``f1tenth``: the F1/10 DS1..DS5, indoors, no GPS. The IMU's columns claim m/s^2 and rad/s
  but hold g and deg/s (checked: az ~ 1.0 at rest, the integrated wz matches the
  particle-filter heading in deg); the VESC odometry's speed is the wheel speed; the reference
  is the particle-filter pose; the recording's own odometry pose is the baseline.

Every sample becomes a message of ``firmware_py.kernel.messages`` (``ImuSample``, ``GpsFix``) or a
``WheelSample`` / ``SteerSample``, stamped on the recording's clock in microseconds.
"""

from __future__ import annotations

import csv
import math
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
import pymap3d

from firmware_py.kernel.messages import GpsFix, ImuSample

DATA = Path(__file__).resolve().parent / "recordings"
G = 9.80665


@dataclass(frozen=True, slots=True)
class WheelSample:
    t_us: int
    speed_mps: float


@dataclass(frozen=True, slots=True)
class SteerSample:
    t_us: int
    steer_rad: float


@dataclass
class Reference:
    t_us: np.ndarray
    east_m: np.ndarray
    north_m: np.ndarray
    heading_rad: np.ndarray
    speed_mps: np.ndarray


@dataclass
class Recording:
    name: str
    events: list[Any]                       # time-ordered messages
    reference: Reference
    origin: tuple[float, float, float] | None    # geodetic origin of the local frame (GPS runs)
    vehicle: dict[str, float]               # wheelbase_m, lever_m, steer_tau_s, steer_limit_rad
    odometry: Reference | None = None       # the recording's own odometry pose (baseline)
    notes: list[str] = field(default_factory=list)


def _us(t_s: np.ndarray | float) -> np.ndarray:
    return np.round(np.asarray(t_s) * 1e6).astype(np.int64)


def load_comma2k19(path: str | Path | None = None, steering_ratio: float = 14.8) -> Recording:
    base = Path(path) if path else DATA / "comma2k19-example"

    def stream(name: str) -> tuple[np.ndarray, np.ndarray]:
        return np.load(base / name / "t"), np.load(base / name / "value")

    t_imu, acc = stream("processed_log/IMU/accelerometer")
    t_gy, gyro = stream("processed_log/IMU/gyro")
    t_sp, speed = stream("processed_log/CAN/speed")
    t_st, steer = stream("processed_log/CAN/steering_angle")
    t_gn, gnss = stream("processed_log/GNSS/live_gnss_ublox")
    f_t = np.load(base / "global_pose" / "frame_times")
    f_p = np.load(base / "global_pose" / "frame_positions")
    f_v = np.load(base / "global_pose" / "frame_velocities")
    origin = (float(gnss[0, 0]), float(gnss[0, 1]), float(gnss[0, 4]))
    events: list[Any] = []
    gyro_at = np.stack([np.interp(t_imu, t_gy, gyro[:, i]) for i in range(3)], axis=1)
    for t, a, w in zip(_us(t_imu), acc, gyro_at):
        events.append(ImuSample(int(t), float(a[0]), float(a[1]), float(a[2]), float(w[0]), float(w[1]), float(w[2]),
                                0.0, 0.0, 0.0, 25.0, 25.0, 25.0, 0.0, 0.0))
    events += [WheelSample(int(t), float(v)) for t, v in zip(_us(t_sp), speed[:, 0])]
    events += [SteerSample(int(t), math.radians(float(s)) / steering_ratio) for t, s in zip(_us(t_st), steer)]
    for t, g in zip(_us(t_gn), gnss):
        bearing = math.radians(float(g[5]))            # clockwise from north
        events.append(GpsFix(int(t), float(g[0]), float(g[1]), float(g[4]), float(g[2]) * math.cos(bearing),
                             float(g[2]) * math.sin(bearing), 0.0, int(g[3]) % (1 << 32), True))
    events.sort(key=lambda m: m.t_us)
    e, n, _ = pymap3d.ecef2enu(f_p[:, 0], f_p[:, 1], f_p[:, 2], *origin)
    ve, vn, _ = pymap3d.ecef2enuv(f_v[:, 0], f_v[:, 1], f_v[:, 2], origin[0], origin[1])
    ref = Reference(_us(f_t), np.asarray(e), np.asarray(n), np.arctan2(vn, ve), np.hypot(ve, vn))
    return Recording("comma2k19", events, ref, origin,
                     {"wheelbase_m": 2.66, "lever_m": 1.5, "steer_tau_s": 0.05, "steer_limit_rad": 0.6},
                     notes=["u-blox fixes lag the reference by about 0.1 s (data README): gps_latency_s = 0.1"])


def _csv(path: Path) -> tuple[np.ndarray, np.ndarray]:
    with path.open() as fh:
        rows = list(csv.reader(fh))
    data = np.array([[float(x) for x in r] for r in rows[1:]])
    return data[:, 1] + data[:, 2] * 1e-9, data


def _yaw(qz: np.ndarray, qw: np.ndarray) -> np.ndarray:
    return 2.0 * np.arctan2(qz, qw)                 # planar quaternion (x = y = 0)


def load_f1tenth(name: str = "DS1", path: str | Path | None = None) -> Recording:
    base = Path(path) if path else DATA / "f1tenth-frictionmaps" / name
    t_imu, imu = _csv(base / "imuData.csv")
    t_od, od = _csv(base / "odomData.csv")
    t_cmd, cmd = _csv(base / "commandData.csv")
    t_pf, pf = _csv(base / "pfPoseData.csv")
    events: list[Any] = []
    for t, r in zip(_us(t_imu), imu):
        # columns: ax ay az (g), wx wy wz (deg/s, z up); our convention: z down
        events.append(ImuSample(int(t), float(r[6]) * G, -float(r[7]) * G, -float(r[8]) * G,
                                math.radians(r[9]), -math.radians(r[10]), -math.radians(r[11]),
                                0.0, 0.0, 0.0, 25.0, 25.0, 25.0, 0.0, 0.0))
    events += [WheelSample(int(t), float(r[3])) for t, r in zip(_us(t_od), od)]
    events += [SteerSample(int(t), float(r[4])) for t, r in zip(_us(t_cmd), cmd)]
    events.sort(key=lambda m: m.t_us)
    ref = Reference(_us(t_pf), pf[:, 3], pf[:, 4], np.unwrap(_yaw(pf[:, 7], pf[:, 8])),
                    np.r_[0.0, np.hypot(np.diff(pf[:, 3]), np.diff(pf[:, 4])) / np.maximum(np.diff(t_pf), 1e-3)])
    odo = Reference(_us(t_od), od[:, 9], od[:, 10], np.unwrap(_yaw(od[:, 13], od[:, 14])), od[:, 3])
    return Recording(f"f1tenth-{name}", events, ref, None,
                     {"wheelbase_m": 0.3302, "lever_m": 0.0, "steer_tau_s": 0.1, "steer_limit_rad": 0.42},
                     odometry=odo,
                     notes=["IMU units checked: accelerations in g, rates in deg/s (despite the column notes)"])
