"""Real vehicle recordings (``firmware_py.hil.data.datasets``) as this project's recorder logs, their
measurements encoded in the devices' byte formats, so that they replay through the robot's
own drivers and filter (``python -m firmware_py import comma2k19|f1tenth OUT_DIR``):

* IMU (and GPS, when the recording has it) -> MNAV100CA 'N' packets, one per IMU sample, at
  its time; a GPS fix enters the packets from its own time on (the device repeats the last
  fix; the driver takes a changed one as fresh), ITOW from the fix's time.
* wheel speed -> the wheel encoder's evdev REL_X records, counts from the integrated speed
  at 2000 counts per revolution (the thesis robot's encoder), stamped at their edge times.
* steering -> the MNAV's R/C channel 0, with the manual-override switch (channel 4) on: a
  human drove, and the runtime, in manual mode, takes the R/C steering as the filter's
  steering input. Scale (protocols.md gives none): 32768 is the centre and +-32767 counts
  are +-``steer_limit_rad``.
* the recording's reference -> a ``Truth`` topic, against which replay scores its estimate.

The log's header carries a robot configuration for the vehicle (``deploy/robot.toml``'s
layout: the body, the filter's settings of ``firmware_py.hil.data.estimate.config_for``, the fleet origin at
the first fix), so ``replay`` rebuilds the runtime from it like any other log. A recording
without GPS (F1/10) starts from the reference's first pose (``[robot] start_pose``), as
``estimate`` does.
"""

from __future__ import annotations

import dataclasses
import math
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from firmware_py.drivers.mnav import codec
from firmware_py.drivers.mnav.driver import RC_CENTRE, RC_STEER_CHANNEL
from firmware_py.kernel.messages import GpsFix, ImuSample
from firmware_py.onboard.recorder.format import log_names, segment_files
from firmware_py.onboard.recorder.writer import Recorder
from firmware_py.hil.data.datasets import Recording, SteerSample, WheelSample, load_comma2k19, load_f1tenth
from firmware_py.hil.world.devices import EncoderDevice
from firmware_py.hil.data.estimate import config_for

RC_MANUAL_ON = 20000
START_MARGIN_US = 100_000            # the log starts this long before the first sample


@dataclass(frozen=True)
class Truth:
    """The recording's reference pose (not a measurement: what replay scores against). In
    HIL run's ``NAME.truth`` log (``firmware_py.hil.run.fullstack.Fleet.record_truth``) also
    the world's time of the plant tick (``world_t_us``: it relates the robots' clocks), the
    steering angle, and what a perfect IMU at the device felt then (the plant's acceleration,
    yaw rate and yaw acceleration), so that a replay rebuilds the sensors' errors exactly."""

    t_us: int
    x_m: float
    y_m: float
    heading_rad: float
    speed_mps: float
    world_t_us: int | None = None
    steer_rad: float | None = None
    accel_mps2: float | None = None
    yaw_rate_radps: float | None = None
    yaw_accel_radps2: float | None = None
    slip_rad: float | None = None          # the CG's velocity off its heading (a tire-slip plant's)


def _wheel_period_s(rec: Recording) -> float:
    import numpy as np
    t = np.array([m.t_us for m in rec.events if isinstance(m, WheelSample)], float)
    return float(np.median(np.diff(t))) * 1e-6 if t.size > 1 else 0.02


def robot_config(rec: Recording, wheel_radius_m: float, mass_kg: float) -> dict[str, Any]:
    nav, default = config_for(rec), type(config_for(rec))()
    estimator = {}
    for f in dataclasses.fields(nav):
        value = getattr(nav, f.name)
        if f.name in ("wheelbase_m", "lever_m", "steer_tau_s", "steer_limit_rad") or value == getattr(default, f.name):
            continue
        estimator[f.name] = 1e9 if value == math.inf else value       # JSON has no inf: "never"
    v = rec.vehicle
    raw: dict[str, Any] = {
        "robot": {"name": rec.name.replace("/", "-"), "system_id": 1, "role": "leader", "start_mode": "stop",
                  "start_armed": False},
        "devices": {"mnav": "sim://mnav", "mnav_startup": False, "encoder": "sim://encoder", "pwm": "sim://pwm",
                    "radio": "sim://radio"},
        "vehicle": {"mass_kg": mass_kg, "length_m": v["wheelbase_m"], "wheel_radius_m": wheel_radius_m,
                    "steer_tau_s": v["steer_tau_s"], "steer_limit_rad": v["steer_limit_rad"],
                    "drive_torque_limit_n_m": 100.0},
        # the "encoder" is the recording's wheel speed: its edges arrive in batches at that
        # stream's rate (CAN at 83 Hz, odometry at ~50 Hz), so they may be that late
        "calibration": {"speed_window_s": 0.05, "encoder_edge_latency_s": 2.0 * _wheel_period_s(rec)},
        "estimator": estimator,
        "link": {"broadcast_rate_hz": 20.0},
        "loop": {"control_rate_hz": 50.0, "sensor_rate_hz": 210.0},
        "recorder": {"enabled": False},
        "params": {"file": ""},
    }
    if rec.origin is not None:
        raw["robot"]["origin"] = list(rec.origin)
    else:
        ref = rec.reference
        raw["robot"]["start_pose"] = [float(ref.east_m[0]), float(ref.north_m[0]), float(ref.heading_rad[0])]
    return raw


def write_log(rec: Recording, out_dir: str | Path, wheel_radius_m: float, mass_kg: float,
              replace: bool = False) -> Path:
    """The recording as a recorder log in ``out_dir``; the segment's path. A folder that
    holds a log of the same name already is refused (a second import would add a second run
    to it), unless ``replace``: then that log's segments are removed first."""
    raw = robot_config(rec, wheel_radius_m, mass_kg)
    name = raw["robot"]["name"]
    out = Path(out_dir)
    if out.is_dir() and name in log_names(out):
        if not replace:
            raise ValueError(f"{out}: holds a log of {name!r} already; import into an empty folder, "
                             f"or give --replace to overwrite it")
        for _, segment in segment_files(out, name):
            segment.unlink()
    t_first = min(rec.events[0].t_us, int(rec.reference.t_us[0]))
    t0 = t_first - START_MARGIN_US
    rx = Recorder(out_dir, name, flush_interval_s=1.0, fsync_interval_s=None, unix_us=0,
                  metadata={"config": raw, "loop_t0_us": t0, "imported_from": rec.name, "notes": rec.notes}, t_us=t0)
    rx.event(t0, "runtime_start", loop_t0_us=t0, params={})
    encoder = EncoderDevice(wheel_radius_m)
    steer_limit = rec.vehicle["steer_limit_rad"]
    gps = codec.GpsFields(0, 0, 0, 0, 0, 0, 0)
    rc = [RC_CENTRE] * 8
    rc[4] = RC_MANUAL_ON
    ref = rec.reference
    i_ref = 0
    for msg in rec.events:
        while i_ref < ref.t_us.size and ref.t_us[i_ref] <= msg.t_us:
            rx.topic(int(ref.t_us[i_ref]), Truth(int(ref.t_us[i_ref]), float(ref.east_m[i_ref]),
                                                 float(ref.north_m[i_ref]), float(ref.heading_rad[i_ref]),
                                                 float(ref.speed_mps[i_ref])))
            i_ref += 1
        if isinstance(msg, ImuSample):
            frame = codec.encode_frame("N", codec.imu_counts(msg), tuple(rc), 0, gps)
            rx.raw_in(msg.t_us, "mnav", frame)
        elif isinstance(msg, GpsFix):
            gps = codec.gps_fields(dataclasses.replace(msg, itow_ms=(msg.t_us // 1000) & 0xFFFF))
        elif isinstance(msg, WheelSample):
            encoder.update(msg.t_us, msg.speed_mps)
            data = encoder.device_output()
            if data:
                rx.raw_in(msg.t_us, "encoder", data)
        elif isinstance(msg, SteerSample):
            rc[RC_STEER_CHANNEL] = max(1, min(65535, RC_CENTRE + round(msg.steer_rad / steer_limit * 32767)))
        rx.poll(msg.t_us)
    rx.close()
    return next(Path(out_dir).glob(f"{name}.*.mcap"))


def import_dataset(kind: str, out_dir: str | Path, dataset: str | None = None, path: str | Path | None = None,
                   replace: bool = False) -> Path:
    if kind == "comma2k19":
        return write_log(load_comma2k19(path), out_dir, wheel_radius_m=0.36, mass_kg=1600.0, replace=replace)
    if kind == "f1tenth":
        return write_log(load_f1tenth(dataset or "DS1", path), out_dir, wheel_radius_m=0.05, mass_kg=3.5,
                         replace=replace)
    raise ValueError(f"unknown dataset kind {kind!r}: comma2k19 or f1tenth")


__all__ = ["Truth", "import_dataset", "write_log"]
