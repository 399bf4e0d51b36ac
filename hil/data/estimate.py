"""``python -m firmware_py estimate DATASET --format comma2k19|f1tenth --result R.json``:
the navigation filter over a real recording, scored against the recording's own reference.

The estimate is sampled at every reference time (carried from the filter's last IMU sample
to that time along its velocity). Errors are horizontal position, heading (wrapped) and
speed; a GPS outage drops every fix inside [start, start + duration] (seconds from the start
of the recording) and reports the horizontal error at its end. A recording without GPS
(F1/10) starts from the reference's first pose, and its own odometry is aligned the same way
(rotated and translated onto that pose) and scored with the same metric as the baseline.
"""

from __future__ import annotations

import dataclasses
import math
from dataclasses import dataclass
from typing import Any

import numpy as np
import pymap3d

from firmware_py.estimator.nav_filter import NavConfig, NavFilter
from firmware_py.kernel.messages import GpsFix, ImuSample
from firmware_py.hil.data.datasets import Recording, Reference, SteerSample, WheelSample


@dataclass
class Track:
    t_us: np.ndarray
    east_m: np.ndarray
    north_m: np.ndarray
    heading_rad: np.ndarray
    speed_mps: np.ndarray
    steer_rad: np.ndarray


def config_for(rec: Recording, **overrides: float) -> NavConfig:
    v = rec.vehicle
    base = dict(wheelbase_m=v["wheelbase_m"], lever_m=v["lever_m"], steer_tau_s=v["steer_tau_s"],
                steer_limit_rad=v["steer_limit_rad"])
    if rec.origin is not None:          # a car with a u-blox (comma2k19)
        base.update(gps_pos_sigma_m=1.0, gps_vel_sigma_mps=0.3, gps_latency_s=0.1, wheel_speed_sigma_mps=0.1,
                    carlike_sigma_radps=0.05, accel_sigma_mps2=0.5)
    else:                               # a sliding 1/10 car: trust the wheels less, the gyro more
        base.update(wheel_speed_sigma_mps=0.2, carlike_sigma_radps=0.5, accel_sigma_mps2=1.0,
                    initial_wheel_scale_sigma=1e-3, initial_gyro_bias_sigma_radps=0.003, speed_reacquire_s=math.inf)
    base.update(overrides)
    return NavConfig(**base)


def run(rec: Recording, config: NavConfig | None = None, outage: tuple[float, float] | None = None,
        carlike_every: int = 4) -> tuple[Track, NavFilter]:
    cfg = config or config_for(rec)
    nav = NavFilter(cfg)
    ref = rec.reference
    t0 = int(min(rec.events[0].t_us, ref.t_us[0]))
    if rec.origin is None:                # no GPS: start from the reference's first pose
        first = ImuSample(int(ref.t_us[0]), *([0.0] * 14))
        nav.imu(first)
        nav.set_pose(float(ref.east_m[0]), float(ref.north_m[0]), float(ref.heading_rad[0]))
        events = [m for m in rec.events if m.t_us > ref.t_us[0]]
    else:
        events = rec.events
    out = {k: [] for k in ("t", "e", "n", "h", "v", "phi")}
    i_ref = 0
    n_imu = 0
    for msg in events:
        while i_ref < ref.t_us.size and ref.t_us[i_ref] <= msg.t_us:
            est = nav.estimate()
            if est is not None and nav.initialised_position:
                dt = (ref.t_us[i_ref] - est.state.t_us) * 1e-6
                s = est.state
                out["t"].append(ref.t_us[i_ref])
                out["e"].append(s.x_m + s.speed_mps * math.cos(s.heading_rad) * dt)
                out["n"].append(s.y_m + s.speed_mps * math.sin(s.heading_rad) * dt)
                out["h"].append(s.heading_rad + s.yaw_rate_radps * dt)
                out["v"].append(s.speed_mps)
                out["phi"].append(s.steer_rad)
            i_ref += 1
        if isinstance(msg, ImuSample):
            nav.imu(msg)
            n_imu += 1
            if n_imu % carlike_every == 0:
                nav.carlike()
        elif isinstance(msg, WheelSample):
            nav.wheel_speed(msg.speed_mps)
        elif isinstance(msg, SteerSample):
            nav.steering_command(msg.steer_rad)
        elif isinstance(msg, GpsFix):
            t_s = (msg.t_us - t0) * 1e-6
            if outage and outage[0] <= t_s <= outage[0] + outage[1]:
                continue
            e, n, _ = pymap3d.geodetic2enu(msg.lat_deg, msg.lon_deg, msg.alt_m, *rec.origin)
            nav.gps(msg.t_us, float(e), float(n), msg.vel_e_mps, msg.vel_n_mps)
    arr = {k: np.asarray(v, dtype=float) for k, v in out.items()}
    return Track(arr["t"].astype(np.int64), arr["e"], arr["n"], arr["h"], arr["v"], arr["phi"]), nav


def _at(ref: Reference, t_us: np.ndarray) -> tuple[np.ndarray, ...]:
    return (np.interp(t_us, ref.t_us, ref.east_m), np.interp(t_us, ref.t_us, ref.north_m),
            np.interp(t_us, ref.t_us, np.unwrap(ref.heading_rad)), np.interp(t_us, ref.t_us, ref.speed_mps))


def aligned_odometry(rec: Recording) -> Track:
    """The recording's own odometry, rotated and translated onto the reference's first pose."""
    odo, ref = rec.odometry, rec.reference
    t = ref.t_us[(ref.t_us >= odo.t_us[0]) & (ref.t_us <= odo.t_us[-1])]
    oe, on, oh, ov = _at(odo, t)
    re0, rn0, rh0, _ = (a[0] for a in _at(ref, t[:1]))
    rot = rh0 - oh[0]
    c, s = math.cos(rot), math.sin(rot)
    de, dn = oe - oe[0], on - on[0]
    return Track(t, re0 + c * de - s * dn, rn0 + s * de + c * dn, oh + rot, ov, np.zeros(t.size))


def horizontal_errors(track: Track, ref: Reference) -> np.ndarray:
    re, rn, _, _ = _at(ref, track.t_us)
    return np.hypot(track.east_m - re, track.north_m - rn)


def score(rec: Recording, track: Track, nav: NavFilter, outage: tuple[float, float] | None = None) -> dict[str, Any]:
    ref = rec.reference
    re, rn, rh, rv = _at(ref, track.t_us)
    err = np.hypot(track.east_m - re, track.north_m - rn)
    head = np.angle(np.exp(1j * (track.heading_rad - rh)))
    dist = float(np.sum(np.hypot(np.diff(ref.east_m), np.diff(ref.north_m))))
    result: dict[str, Any] = {
        "dataset": rec.name,
        "samples": int(track.t_us.size),
        "duration_s": float((track.t_us[-1] - track.t_us[0]) * 1e-6) if track.t_us.size else 0.0,
        "position_error_rms_m": float(np.sqrt(np.mean(err ** 2))),
        "position_error_max_m": float(err.max()),
        "heading_error_rms_deg": float(np.degrees(np.sqrt(np.mean(head ** 2)))),
        "speed_error_rms_mps": float(np.sqrt(np.mean((track.speed_mps - rv) ** 2))),
        "distance_travelled_m": dist,
        "final_position_error_m": float(err[-1]),
        "filter": {"gyro_bias_radps": float(nav.ekf.x[5]), "wheel_scale": float(nav.ekf.x[7]),
                   **dataclasses.asdict(nav.counters)},
        "notes": rec.notes,
    }
    if outage:
        t_end = int(track.t_us[0] + (outage[0] + outage[1]) * 1e6)
        i = int(np.searchsorted(track.t_us, t_end))
        result["outage"] = {"start_s": outage[0], "duration_s": outage[1]}
        result["outage_end_error_m"] = float(err[min(i, err.size - 1)])
    if rec.odometry is not None:
        odo = aligned_odometry(rec)
        result["odometry_error_rms_m"] = float(np.sqrt(np.mean(horizontal_errors(odo, ref) ** 2)))
    return result


def plots(rec: Recording, track: Track, out_dir: str) -> None:
    from pathlib import Path

    import matplotlib
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    ref = rec.reference
    fig, ax = plt.subplots(figsize=(7, 7))
    ax.plot(ref.east_m, ref.north_m, "k-", lw=1, label="reference")
    ax.plot(track.east_m, track.north_m, "-", lw=1, label="filter")
    if rec.odometry is not None:
        odo = aligned_odometry(rec)
        ax.plot(odo.east_m, odo.north_m, "--", lw=1, label="recording's odometry")
    ax.set_aspect("equal", adjustable="datalim")
    ax.legend(fontsize=8)
    ax.set_title(f"{rec.name}: trajectories")
    fig.tight_layout()
    fig.savefig(out / "trajectory.png", dpi=90)
    plt.close(fig)
    err = horizontal_errors(track, ref)
    fig, ax = plt.subplots(figsize=(8, 3))
    ax.plot((track.t_us - track.t_us[0]) * 1e-6, err)
    ax.set_xlabel("t (s)")
    ax.set_ylabel("horizontal error (m)")
    fig.tight_layout()
    fig.savefig(out / "position_error.png", dpi=90)
    plt.close(fig)
