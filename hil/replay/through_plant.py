"""Closed-loop replay through a simulated plant (``replay LOG --through-plant``): the
customer's HIL mode. A follower's log gives what the world did to the robot; a simulated
plant takes the robot's place, so that another controller, or other gains, can be tried
against the robot's real sensors and the real leader.

* The plant starts from the log's first own estimate (the best knowledge of the true state
  the log has), with the robot's body from its configuration and the thesis's friction.
* The recorded leader stream (every byte the radio received, at its time) drives the
  formation: the follower hears exactly what it heard.
* The sensors are the simulated truth plus the *recorded sensor errors*: each recorded
  measurement minus what a perfect sensor would have read on the recorded estimate (IMU
  specific force and yaw rate; GPS position and velocity at the fix's time of validity;
  the encoder's count), at the recorded times, so noise, bias, dropouts and latency are the
  recording's. They are re-encoded into the MNAV's packets and the encoder's evdev records
  and pass through the drivers like the originals.
* The runtime is the robot's own, rebuilt from the log's configuration (``controller`` and
  ``overrides`` change it); its PWM bytes go through the Maestro emulator into the plant,
  integrated between the loop's task times with the pulses of the moment.

The errors are against the recorded estimate, not the unknown truth: what the estimate got
wrong stays in the truth of the replay. The separation and bearing are scored from the
simulated truth against the recorded leader states (its own broadcast estimate).
"""

from __future__ import annotations

import bisect
import copy
import math
import time
from dataclasses import dataclass, field
from typing import Any

import numpy as np
import pymap3d
from scipy.signal import savgol_filter

from firmware_py.controllers.geometry import formation_errors
from firmware_py.drivers.encoder.evdev import EV_REL, EV_SYN, REL_X, SYN_REPORT, EvdevDecoder, InputEvent, encode_events
from firmware_py.drivers.mnav import codec
from firmware_py.drivers.pwm.actuator import ActuatorMap
from firmware_py.onboard.link import leader as leader_msgs
from firmware_py.drivers.radio.mavlink import MavCodec
from firmware_py.drivers.transport import SimDevices
from firmware_py.estimator import leader_predictor
from firmware_py.onboard import config as config_mod
from firmware_py.kernel.clock import SimClock
from firmware_py.kernel.angles import wrap_angle
from firmware_py.kernel.messages import DriveCommand, GpsFix, ImuSample, RcInput
from firmware_py.hil.world import plant as plant_model
from firmware_py.hil.world.emulators.maestro import MaestroEmulator
from firmware_py.hil.world.emulators.mnav import Truth, ideal_imu
from firmware_py.hil.replay.open_loop import Log, RecordedPort, ReplayError, _runtime_config
from firmware_py.hil.run.results import converged, settling_time

PLANT_STEP_S = 0.001
MAX_STEP = 64


class EstimateTrack:
    """The recorded own estimate as functions of time (linear between the control ticks)."""

    def __init__(self, states: list[tuple[int, dict[str, Any]]]) -> None:
        if len(states) < 2:
            raise ReplayError("the log holds fewer than two own estimates (VehicleState): nothing to replay against")
        self.t = np.array([t for t, _ in states], float)
        self.x = np.array([s["x_m"] for _, s in states])
        self.y = np.array([s["y_m"] for _, s in states])
        self.th = np.unwrap([s["heading_rad"] for _, s in states])
        self.v = np.array([s["speed_mps"] for _, s in states])
        self.phi = np.array([s["steer_rad"] for _, s in states])
        self.w = np.array([s["yaw_rate_radps"] for _, s in states])
        # the accelerations a perfect IMU felt, from the estimate's speed and yaw rate: their
        # derivatives smoothed over ~0.4 s (Savitzky-Golay), or the estimate's own tick-to-tick
        # noise would be taken for the accelerometer's error and come back amplified
        dt = float(np.median(np.diff(self.t))) * 1e-6
        window = min(21, self.v.size - (1 - self.v.size % 2))
        if window >= 5:
            self.a = savgol_filter(self.v, window, 2, deriv=1, delta=dt)
            self.dw = savgol_filter(self.w, window, 2, deriv=1, delta=dt)
        else:
            self.a, self.dw = np.gradient(self.v, self.t * 1e-6), np.gradient(self.w, self.t * 1e-6)
        dist = np.concatenate(([0.0], np.cumsum(0.5 * (self.v[1:] + self.v[:-1]) * np.diff(self.t) * 1e-6)))
        self.distance = dist

    def at(self, t_us: float, lever_m: float) -> Truth:
        f = [float(np.interp(t_us, self.t, arr)) for arr in (self.x, self.y, self.th, self.v, self.a, self.w, self.dw)]
        x, y, th, v, a, w, dw = f
        return Truth(int(t_us), x, y, th, v, a, w, v * math.cos(th) - lever_m * w * math.sin(th),
                     v * math.sin(th) + lever_m * w * math.cos(th), lever_m, dw)

    def distance_at(self, t_us: float) -> float:
        return float(np.interp(t_us, self.t, self.distance))


@dataclass
class PlantTruth:
    """The simulated robot: its state history (for the GPS's time of validity) and distance."""

    params: plant_model.PlantParams
    lever_m: float
    history_t: list[int] = field(default_factory=list)
    history: list[tuple] = field(default_factory=list)
    distance_m: float = 0.0

    def truth(self, t_us: int, last_cmd: tuple[float, float]) -> Truth:
        i = max(0, bisect.bisect_right(self.history_t, t_us) - 1)
        s = self.history[i]
        d = plant_model.derivative(s, *plant_model.clip_inputs(*last_cmd, self.params), self.params)
        x, y, th, v, _ = s
        w, lever = d[2], self.lever_m
        return Truth(int(t_us), x, y, th, v, d[3], w, v * math.cos(th) - lever * w * math.sin(th),
                     v * math.sin(th) + lever * w * math.cos(th), lever, 0.0)


class MnavReplay:
    """The MNAV: the recorded packets' timing, R/C and the recorded sensor errors, on the
    simulated truth."""

    def __init__(self, samples: list[tuple[int, Any]], est: EstimateTrack, lever_m: float, origin, latency_s: float,
                 clock: SimClock, plant: PlantTruth, last_cmd) -> None:
        self.samples, self.est, self.lever, self.origin = samples, est, lever_m, origin
        self.latency_us = int(latency_s * 1e6)
        self.clock, self.plant, self.last_cmd = clock, plant, last_cmd
        self._i = 0
        self._gps = codec.GpsFields(0, 0, 0, 0, 0, 0, 0)
        # the R/C as first recorded (before it, the channels the device had: no override)
        self._rc = next((tuple(m.channels) for _, m in samples if isinstance(m, RcInput)), (32768,) * 4 + (8000,) + (32768,) * 3)
        self.frames = 0

    def device_output(self) -> bytes:
        now, out = self.clock.now_us(), bytearray()
        while self._i < len(self.samples) and self.samples[self._i][0] <= now:
            # one packet's messages (the decoder yields its IMU before its GPS and R/C): the
            # GPS and R/C first, so the re-encoded packet carries them as the original did
            t = self.samples[self._i][0]
            j = self._i
            while j < len(self.samples) and self.samples[j][0] == t:
                j += 1
            packet = [m for _, m in self.samples[self._i:j]]
            self._i = j
            for msg in packet:
                if isinstance(msg, RcInput):
                    self._rc = tuple(msg.channels)
                elif isinstance(msg, GpsFix) and msg.fresh:
                    self._gps = self._gps_fields(t, msg)
            for msg in packet:
                if isinstance(msg, ImuSample):
                    out += codec.encode_frame("N", codec.imu_counts(self._imu(t, msg)), self._rc, 0, self._gps)
                    self.frames += 1
        return bytes(out)

    def device_input(self, data: bytes) -> None:
        return None                                        # the start-up commands: nothing to do

    def _imu(self, t: int, rec: ImuSample) -> ImuSample:
        a_est, w_est = ideal_imu(self.est.at(t, self.lever))
        a_sim, w_sim = ideal_imu(self.plant.truth(t, self.last_cmd[0]))
        rec_a = np.array((rec.accel_x_mps2, rec.accel_y_mps2, rec.accel_z_mps2))
        rec_w = np.array((rec.gyro_x_radps, rec.gyro_y_radps, rec.gyro_z_radps))
        a, w = a_sim + (rec_a - a_est), w_sim + (rec_w - w_est)
        return ImuSample(t, *a, *w, rec.mag_x_t, rec.mag_y_t, rec.mag_z_t, rec.temp_x_degc, rec.temp_y_degc,
                         rec.temp_z_degc, rec.pressure_alt_m, rec.airspeed_mps)

    def _gps_fields(self, t_rx: int, fix: GpsFix) -> codec.GpsFields:
        t_fix = t_rx - self.latency_us
        e, n, _ = pymap3d.geodetic2enu(fix.lat_deg, fix.lon_deg, fix.alt_m, *self.origin)
        ref = self.est.at(t_fix, self.lever)
        sim = self.plant.truth(t_fix, self.last_cmd[0])
        lat, lon, alt = pymap3d.enu2geodetic(sim.x_m + (float(e) - ref.x_m), sim.y_m + (float(n) - ref.y_m), 0.0,
                                             *self.origin)
        vn = sim.vel_n_mps + (fix.vel_n_mps - ref.vel_n_mps)
        ve = sim.vel_e_mps + (fix.vel_e_mps - ref.vel_e_mps)
        return codec.gps_fields(GpsFix(t_rx, float(lat), float(lon), float(alt), vn, ve, fix.vel_d_mps, fix.itow_ms, True))


class EncoderReplay:
    """The wheel encoder: at each recorded read, the simulated distance's count plus the
    recorded count's error against the recorded estimate's distance."""

    def __init__(self, reads: list[tuple[int, int, int | None]], est: EstimateTrack, counts_per_m: float,
                 clock: SimClock, plant: PlantTruth) -> None:
        self.reads, self.est, self.cpm, self.clock, self.plant = reads, est, counts_per_m, clock, plant
        self._i = 0
        self._count = None
        self._count0 = reads[0][1] if reads else 0

    def device_output(self) -> bytes:
        now, events = self.clock.now_us(), []
        while self._i < len(self.reads) and self.reads[self._i][0] <= now:
            t, count, edge = self.reads[self._i]
            self._i += 1
            error = (count - self._count0) - self.est.distance_at(t) * self.cpm
            target = round(self.plant.distance_m * self.cpm + error)
            if self._count is None:
                self._count = target
                continue
            delta, stamp = target - self._count, edge if edge is not None else t
            while delta:
                step = max(-MAX_STEP, min(MAX_STEP, delta))
                events += [InputEvent.at(stamp, EV_REL, REL_X, step), InputEvent.at(stamp, EV_SYN, SYN_REPORT, 0)]
                delta -= step
            self._count = target
        return encode_events(events) if events else b""

    def device_input(self, data: bytes) -> None:
        return None


def _decode_streams(log: Log, itow_bytes: int = 2):
    mnav = codec.MnavDecoder(itow_bytes)
    samples = [(t, m) for t, chunk in log.raw_in.get("mnav", []) for m in mnav.feed(chunk, t)]
    enc = EvdevDecoder()
    reads = []
    for t, chunk in log.raw_in.get("encoder", []):
        enc.feed(chunk, t)
        reads.append((t, enc.count, enc.last_edge_t_us))
    return samples, reads


def _leader_states(log: Log, follows: int, origin, length_m: float, latency_floor_s: float) -> list:
    """The followed robot's broadcast states as (arrival time, predictor state): scored at t,
    the leader is its last state carried to t on its own clock (the clock offset as the
    follower's predictor estimates it) -- the best truth of the leader the log has."""
    dec = MavCodec(255)
    pred = leader_predictor.PredictorState(leader_predictor.PredictorConfig(length_m, latency_floor_s=latency_floor_s))
    out = []
    for t, chunk in log.raw_in.get("radio", []):
        for msg in dec.feed(chunk, t):
            if msg.get_type() == "FOLLOW_TARGET" and msg.get_srcSystem() == follows:
                state = leader_msgs.from_follow_target(msg, origin, length_m)
                if state is not None:
                    pred = leader_predictor.update(pred, state, t)
                    out.append((t, pred))
    return out


def run(log: Log, controller: str | None = None, overrides: dict[str, float] | None = None,
        key_file: str | None = None) -> dict[str, Any]:
    from firmware_py.onboard.runtime import Runtime
    raw = copy.deepcopy(log.config_raw)
    if raw.get("robot", {}).get("role", "follower") != "follower":
        raise ReplayError(f"{log.robot}: --through-plant replays a follower's log (this robot is the leader)")
    if controller:
        raw.setdefault("controller", {})["name"] = controller
        raw["controller"].pop("gains", None)              # gains are the controller's own
    log = Log(**{**log.__dict__, "config_raw": raw})
    cfg = _runtime_config(log, key_file)
    if "VehicleState" not in log.topics:
        raise ReplayError(f"{log.robot}: the log holds no own estimates (VehicleState topics)")
    est = EstimateTrack(log.topics["VehicleState"])
    v = cfg.vehicle
    params = plant_model.PlantParams(mass_kg=v.mass_kg, length_m=v.length_m, wheel_radius_m=v.wheel_radius_m,
                                     steer_tau_s=v.steer_tau_s, steer_limit_rad=v.steer_limit_rad,
                                     drive_torque_limit_n_m=v.drive_torque_limit_n_m,
                                     steer_rate_limit_radps=v.steer_rate_limit_radps)
    lever = 0.5 * v.length_m
    t_start = int(est.t[0])
    plant = PlantTruth(params, lever)
    plant.history_t.append(t_start)
    plant.history.append((est.x[0], est.y[0], est.th[0], est.v[0], est.phi[0]))
    clock = SimClock(log.loop_t0_us)
    last_cmd = [(0.0, float(est.phi[0]))]
    samples, reads = _decode_streams(log)
    samples = [(t, m) for t, m in samples if t >= t_start]
    reads = [r for r in reads if r[0] >= t_start]
    cal = cfg.calibration
    counts_per_m = cal.encoder_counts_per_rev / (2.0 * math.pi * v.wheel_radius_m)
    maestro = MaestroEmulator(ActuatorMap.for_vehicle(cfg.model, cal.drive, cal.steering))
    sims = SimDevices("plantreplay")
    devices = {"mnav": MnavReplay(samples, est, lever, cfg.robot.origin, cfg.estimator.gps_latency_s, clock, plant,
                                  last_cmd),
               "encoder": EncoderReplay(reads, est, counts_per_m, clock, plant),
               "radio": RecordedPort([c for c in log.raw_in.get("radio", []) if c[0] >= t_start], clock),
               "pwm": maestro}
    commands: list[DriveCommand] = []
    try:
        urls = {name: sims.add(name, dev) for name, dev in devices.items()}
        cfg = config_mod.from_dict({**cfg.raw, "devices": {**cfg.raw["devices"], **urls, "gcs": ""}}, cfg.source)
        clock.set_us(t_start)
        unix0 = int(log.header.get("unix_us", 0)) - int(log.header.get("open_t_us", log.loop_t0_us))
        runtime = Runtime(cfg, clock, lambda: unix0 + clock.now_us(), on_command=commands.append)
        runtime.robot.start_steer(float(est.phi[0]))
        for name, value in {**log.params, **(overrides or {})}.items():
            if controller and name == "FOLL_CTRL":
                continue
            runtime.robot.params.set(name, value)
        times = sorted({t for t in log.times if t >= t_start} |
                       set(range(t_start, log.end_us + 1, int(round(1e6 / cfg.loop.control_rate_hz)))))
        leader = _leader_states(log, cfg.controller.follows_system_id, cfg.robot.origin, v.length_m,
                                cfg.link.latency_floor_s)
        lt = [t for t, _ in leader]
        trace = {k: [] for k in ("t", "sep", "bear", "tau", "u", "x", "y", "est_dx", "est_dy", "est_dth")}
        wall0 = time.perf_counter()
        t_prev = t_start
        n_cmd = 0
        for t in times:
            steps = int(round((t - t_prev) * 1e-6 / PLANT_STEP_S))
            if steps > 0:
                cmd = maestro.plant_inputs(t_prev)
                tau, u = cmd.tau_drive_n_m, cmd.steer_cmd_rad
                s0 = plant.history[-1]
                s1 = plant_model.integrate(s0, tau, u, params, PLANT_STEP_S, steps)
                if not all(math.isfinite(c) for c in s1) or abs(s1[3]) > 50.0:
                    return _result(log, runtime, trace, commands, time.perf_counter() - wall0,
                                   aborted={"t_s": (t - t_start) * 1e-6, "reason": "the simulated plant ran away"},
                                   controller=cfg.controller.name, devices=devices)
                plant.distance_m += 0.5 * (s0[3] + s1[3]) * (t - t_prev) * 1e-6
                plant.history_t.append(t)
                plant.history.append(s1)
                last_cmd[0] = (tau, u)
            t_prev = t
            clock.set_us(t)
            runtime.loop.run_due(t)
            if len(commands) > n_cmd:
                n_cmd = len(commands)
                est_now = runtime.nav.estimate() if runtime.nav.ready else None
                if est_now is not None:
                    own = plant.history[-1]
                    trace["est_dx"].append(est_now.state.x_m - own[0])
                    trace["est_dy"].append(est_now.state.y_m - own[1])
                    trace["est_dth"].append(wrap_angle(est_now.state.heading_rad - own[2]))

                i = bisect.bisect_right(lt, t) - 1
                prediction = leader_predictor.predict(leader[i][1], t) if i >= 0 else None
                if prediction is not None:
                    lead = prediction.state
                    own = plant.history[-1]
                    sp = runtime.robot.setpoint
                    err = formation_errors(lead.x_m, lead.y_m, lead.heading_rad, own[0], own[1], own[2],
                                           sp.separation_m, sp.bearing_rad, 0.5 * v.length_m, cfg.controller.formation)
                    trace["t"].append((t - t_start) * 1e-6)
                    trace["sep"].append(err.separation_m - sp.separation_m)
                    trace["bear"].append(math.degrees(wrap_angle(err.bearing_rad - sp.bearing_rad)))
                    trace["tau"].append(commands[-1].tau_drive_n_m)
                    trace["u"].append(commands[-1].steer_cmd_rad)
                    trace["x"].append(own[0])
                    trace["y"].append(own[1])
        return _result(log, runtime, trace, commands, time.perf_counter() - wall0, None, cfg.controller.name, devices)
    finally:
        sims.close()


def _result(log, runtime, trace, commands, wall_s, aborted, controller, devices) -> dict[str, Any]:
    summary = runtime.summary()
    runtime.close()
    t = np.asarray(trace["t"])
    sep, bear = np.asarray(trace["sep"]), np.asarray(trace["bear"])
    n = t.size
    tail = slice(int(0.75 * n), n)

    def rms(a):
        return float(np.sqrt(np.mean(np.square(a)))) if a.size else None
    settle = settling_time(t, sep, bear) if n and aborted is None else None
    return {"robot": log.robot, "mode": "through_plant", "controller": controller,
            "log_duration_s": log.duration_s, "wall_s": wall_s,
            "realtime_factor": log.duration_s / wall_s if wall_s > 0 else None,
            "commands": len(commands), "nonfinite_commands": summary["nonfinite_commands"],
            "separation_error_rms_m": rms(sep[tail]), "bearing_error_rms_deg": rms(bear[tail]),
            "separation_error_max_m": float(np.max(np.abs(sep[tail]))) if n else None,
            "settling_time_s": settle, "converged": converged(t, settle),
            "drive_torque_max_abs_n_m": float(np.max(np.abs(trace["tau"]))) if n else None,
            "aborted": aborted, "mnav_frames": devices["mnav"].frames,
            "estimate_error_rms_m": rms(np.hypot(trace["est_dx"], trace["est_dy"])[len(trace["est_dx"]) // 4:])
            if trace["est_dx"] else None,
            "runtime": {k: summary.get(k) for k in ("decision", "nav", "mnav", "encoder", "events")},
            "trace": {k: [float(x) for x in v] for k, v in trace.items()}}


def plot(trace: dict[str, list[float]], result: dict[str, Any], out_dir) -> list:
    """Separation and bearing errors, commands and the track of a closed-loop replay."""
    from pathlib import Path

    from matplotlib.figure import Figure
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    t = trace["t"]
    fig = Figure(figsize=(8, 7))
    axes = fig.subplots(3, 1, sharex=True)
    axes[0].plot(t, trace["sep"], lw=1)
    axes[0].set_ylabel("separation error (m)")
    axes[1].plot(t, trace["bear"], lw=1)
    axes[1].set_ylabel("bearing error (deg)")
    axes[2].plot(t, trace["tau"], lw=1, label="drive torque (N m)")
    axes[2].plot(t, [10 * u for u in trace["u"]], lw=1, label="steering command x10 (rad)")
    axes[2].legend(fontsize=8)
    axes[2].set_xlabel("time (s)")
    fig.suptitle(f"{result['robot']} through a simulated plant: {result['controller']}")
    paths = [out / f"{result['robot']}_{result['controller']}_errors.png"]
    fig.savefig(paths[0], dpi=90)
    fig = Figure(figsize=(7, 7))
    ax = fig.subplots()
    ax.plot(trace["x"], trace["y"], lw=1)
    ax.set_aspect("equal", adjustable="datalim")
    ax.set_xlabel("x (m)")
    ax.set_ylabel("y (m)")
    paths.append(out / f"{result['robot']}_{result['controller']}_track.png")
    fig.savefig(paths[1], dpi=90)
    return paths
