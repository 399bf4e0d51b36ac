"""Closed-loop replay through a simulated plant (``replay LOG --through-plant``): the
customer's HIL mode. A follower's log gives what the world did to the robot; a simulated
plant takes the robot's place, so that another controller, or other gains, can be tried
against the robot's real sensors and the real leader. The log's inputs are rebuilt as they
were on the robot's clock, however late its loop ran:

* The runtime is the robot's own, rebuilt from the log's configuration (``controller`` and
  ``overrides`` change it), started where the log starts and run at the recorded task times
  (every task run that read a byte or wrote a command left a record then; where there is
  none, the loop did not run). So its TIMESYNC requests go out when, and stamped as, the
  recorded answers expect, and it finds the followed robot's clock as it did live.
* The recorded leader stream (every byte the radio received, at its time) drives the
  formation: the follower hears exactly what it heard.
* The sensors are the simulated truth plus the *recorded sensor errors*, each taken at the
  time the sample was true, not when it was read: an MNAV frame at the time the robot's
  driver gave it (when the device sent it; its recorded ``ImuSample``), a GPS fix at its time
  of validity, an encoder report at its own stamp (the edge's time). Each error is the
  recorded measurement minus what a perfect sensor would have read on the *reference*: the
  truth where the log has one (a HIL log's ``NAME.truth`` beside it, or an importer's
  ``Truth`` topic), else the recorded own estimate at the time it held for (what it got wrong
  then stays in the replay's truth). The samples are re-encoded into the MNAV's frames and the
  encoder's evdev records, delivered at the recorded reads, and pass through the drivers.
* The plant: a HIL log's world where its truth log says (the plant's parameters, this
  robot's ESC and servo as they were, the pulse widths the hardware's, whatever the robot's
  calibration believed), else the robot's body from its configuration with the
  thesis's friction and an exact actuator map. It starts where the reference starts, from
  the reference's state then; the PWM bytes go through the Maestro emulator into it,
  integrated between the loop's task times with the pulses of the moment.

Scores: separation and bearing of the replayed plant against the followed robot's truth
where its truth log is there (the truth logs' world time relates the two robots' clocks;
comparable with the live run's figures), else against its recorded broadcast states; and the
replayed plant's pose against the recorded truth (``pose_error_vs_truth_*``), over the run,
which is what ``reproduces`` judges.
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
from firmware_py.drivers.transport import SimDevices
from firmware_py.estimator import leader_predictor
from firmware_py.onboard import config as config_mod
from firmware_py.kernel.clock import SimClock
from firmware_py.kernel.angles import wrap_angle
from firmware_py.kernel.messages import DriveCommand, GpsFix, ImuSample, RcInput
from firmware_py.hil.world import plant as plant_model
from firmware_py.hil.world.devices import sensed
from firmware_py.hil.world.emulators.maestro import MaestroEmulator
from firmware_py.hil.world.emulators.mnav import Truth, ideal_imu
from firmware_py.hil.replay.open_loop import Log, RecordedPort, ReplayError, _runtime_config
from firmware_py.hil.run.fullstack import TRUTH_SUFFIX
from firmware_py.hil.world.actuators import ActuatorErrors, Actuators
from firmware_py.onboard.recorder.format import HEADER, TOPIC, log_names
from firmware_py.onboard.recorder.reader import ReadStats, read_log
from firmware_py.hil.run.results import formation_figures

PLANT_STEP_S = 0.001
# a replay reproduces the run its log recorded when the replayed plant's poses keep this close
# to the recorded truth over the run (RMS; ``reproduces``)
REPRODUCE_POSITION_M = 0.02
REPRODUCE_HEADING_DEG = 0.2
MAX_STEP = 64
EDGE_STAMP_WINDOW_US = 1_000_000     # an encoder stamp this close before its read is on the log's clock


class Track:
    """A robot's motion as functions of time (linear between the samples): the world's truth
    of a HIL run, or the robot's recorded own estimate. The accelerations a perfect IMU felt
    are the truth's own where it recorded them (a HIL run's), else the derivatives of its
    speed and yaw rate smoothed over ~0.4 s (Savitzky-Golay), or the samples' own
    tick-to-tick noise would be taken for the accelerometer's error and come back amplified;
    a truth without yaw rates gets them from its headings the same way."""

    def __init__(self, t: np.ndarray, x, y, th, v, w: np.ndarray | None, phi, source: str,
                 a: np.ndarray | None = None, dw: np.ndarray | None = None, slip: np.ndarray | None = None) -> None:
        if t.size < 2:
            raise ReplayError(f"the log holds fewer than two {source} samples: nothing to replay against")
        self.t, self.x, self.y, self.th, self.v, self.phi, self.source = t, x, y, np.unwrap(th), v, phi, source
        dt = float(np.median(np.diff(self.t))) * 1e-6
        window = min(21, self.v.size - (1 - self.v.size % 2))

        def derivative(a: np.ndarray) -> np.ndarray:
            if window >= 5:
                return savgol_filter(a, window, 2, deriv=1, delta=dt)
            return np.gradient(a, self.t * 1e-6)
        self.w = derivative(self.th) if w is None else w
        self.a = derivative(self.v) if a is None else a
        self.dw = derivative(self.w) if dw is None else dw
        self.slip = np.zeros_like(self.v) if slip is None else slip
        self.distance = np.concatenate(([0.0], np.cumsum(0.5 * (self.v[1:] + self.v[:-1]) * np.diff(self.t) * 1e-6)))

    @classmethod
    def from_estimates(cls, states: list[tuple[int, dict[str, Any]]]) -> "Track":
        """The recorded own estimates (``VehicleState``), each at the time it holds for."""
        col = {k: np.array([s[k] for _, s in states], float)
               for k in ("t_us", "x_m", "y_m", "heading_rad", "speed_mps", "yaw_rate_radps", "steer_rad")}
        return cls(col["t_us"], col["x_m"], col["y_m"], col["heading_rad"], col["speed_mps"], col["yaw_rate_radps"],
                   col["steer_rad"], "own estimate (VehicleState)")

    @classmethod
    def from_truth(cls, truth: list[dict[str, Any]]) -> "Track":
        col = {k: np.array([f[k] if f.get(k) is not None else np.nan for f in truth], float)
               for k in ("t_us", "x_m", "y_m", "heading_rad", "speed_mps", "steer_rad", "accel_mps2", "yaw_rate_radps",
                         "yaw_accel_radps2", "slip_rad")}

        def felt(key: str) -> np.ndarray | None:         # what the world's IMU felt, where the truth has it
            return col[key] if np.isfinite(col[key]).all() else None
        return cls(col["t_us"], col["x_m"], col["y_m"], col["heading_rad"], col["speed_mps"], felt("yaw_rate_radps"),
                   col["steer_rad"], "truth", felt("accel_mps2"), felt("yaw_accel_radps2"), felt("slip_rad"))

    def at(self, t_us: float, lever_m: float) -> Truth:
        f = [float(np.interp(t_us, self.t, arr)) for arr in (self.x, self.y, self.th, self.v, self.a, self.w, self.dw,
                                                              self.slip)]
        x, y, th, v, a, w, dw, slip = f
        return Truth(int(t_us), x, y, th, v, a, w, v * math.cos(th + slip) - lever_m * w * math.sin(th),
                     v * math.sin(th + slip) + lever_m * w * math.cos(th), lever_m, dw)

    def pose_at(self, t_us: float) -> tuple[float, float, float]:
        return (float(np.interp(t_us, self.t, self.x)), float(np.interp(t_us, self.t, self.y)),
                float(np.interp(t_us, self.t, self.th)))

    def distance_at(self, t_us: float) -> float:
        return float(np.interp(t_us, self.t, self.distance))


@dataclass
class PlantTruth:
    """The simulated robot: its state and distance history (the sensors read it at the times
    their samples were true, which are before the loop's time)."""

    params: plant_model.PlantParams
    lever_m: float
    history_t: list[int] = field(default_factory=list)
    history: list[tuple] = field(default_factory=list)
    history_d: list[float] = field(default_factory=list)

    def _index(self, t_us: float) -> int:
        return max(0, bisect.bisect_right(self.history_t, t_us) - 1)

    def truth(self, t_us: int, last_cmd: tuple[float, float]) -> Truth:
        """At ``t_us``: the state of the last step begun by then, carried on to ``t_us`` at
        its rates (a few milliseconds at most; the inputs ``last_cmd`` of the step being
        integrated)."""
        i = self._index(t_us)
        s = self.history[i]
        inputs = plant_model.clip_inputs(*last_cmd, self.params)
        d = plant_model.derivative(s, *inputs, self.params)
        dt = max(t_us - self.history_t[i], 0) * 1e-6
        now = tuple(a + b * dt for a, b in zip(s, d))
        return sensed(int(t_us), now, plant_model.derivative(now, *inputs, self.params), self.lever_m,
                      self.params.length_m)

    def distance_at(self, t_us: float) -> float:
        i = self._index(t_us)
        t, d = self.history_t, self.history_d
        if i + 1 < len(t) and t[i + 1] > t[i]:
            return d[i] + (d[i + 1] - d[i]) * (t_us - t[i]) / (t[i + 1] - t[i])
        return d[i] + self.history[i][3] * max(t_us - t[i], 0) * 1e-6


class MnavReplay:
    """The MNAV: the recorded packets at their recorded reads, with the recorded R/C, each
    sample the simulated truth at the time it was true plus the recorded sensor's error then
    (against ``ref``: the truth where the log has it, else the recorded estimate)."""

    def __init__(self, samples: list[tuple[int, int, Any]], ref: Track, lever_m: float, origin, latency_s: float,
                 clock: SimClock, plant: PlantTruth, last_cmd) -> None:
        self.samples, self.ref, self.lever, self.origin = samples, ref, lever_m, origin
        self.latency_us = int(latency_s * 1e6)
        self.clock, self.plant, self.last_cmd = clock, plant, last_cmd
        self._i = 0
        self._gps = codec.GpsFields(0, 0, 0, 0, 0, 0, 0)
        # the R/C as first recorded (before it, the channels the device had: no override)
        self._rc = next((tuple(m.channels) for _, _, m in samples if isinstance(m, RcInput)),
                        (32768,) * 4 + (8000,) + (32768,) * 3)
        self.frames = 0

    def device_output(self) -> bytes:
        now, out = self.clock.now_us(), bytearray()
        while self._i < len(self.samples) and self.samples[self._i][0] <= now:
            # one frame's messages (the decoder yields its IMU before its GPS and R/C): the
            # GPS and R/C first, so the re-encoded frame carries them as the original did
            read, sent = self.samples[self._i][:2]
            j = self._i
            while j < len(self.samples) and self.samples[j][:2] == (read, sent):
                j += 1
            frame = [m for _, _, m in self.samples[self._i:j]]
            self._i = j
            for msg in frame:
                if isinstance(msg, RcInput):
                    self._rc = tuple(msg.channels)
                elif isinstance(msg, GpsFix) and msg.fresh:
                    self._gps = self._gps_fields(sent, msg)
            for msg in frame:
                if isinstance(msg, ImuSample):
                    out += codec.encode_frame("N", codec.imu_counts(self._imu(sent, msg)), self._rc, 0, self._gps)
                    self.frames += 1
        return bytes(out)

    def device_input(self, data: bytes) -> None:
        return None                                        # the start-up commands: nothing to do

    def _imu(self, t: int, rec: ImuSample) -> ImuSample:
        a_ref, w_ref = ideal_imu(self.ref.at(t, self.lever))
        a_sim, w_sim = ideal_imu(self.plant.truth(t, self.last_cmd[0]))
        rec_a = np.array((rec.accel_x_mps2, rec.accel_y_mps2, rec.accel_z_mps2))
        rec_w = np.array((rec.gyro_x_radps, rec.gyro_y_radps, rec.gyro_z_radps))
        a, w = a_sim + (rec_a - a_ref), w_sim + (rec_w - w_ref)
        return ImuSample(t, *a, *w, rec.mag_x_t, rec.mag_y_t, rec.mag_z_t, rec.temp_x_degc, rec.temp_y_degc,
                         rec.temp_z_degc, rec.pressure_alt_m, rec.airspeed_mps)

    def _gps_fields(self, t_sent: int, fix: GpsFix) -> codec.GpsFields:
        t_fix = t_sent - self.latency_us
        e, n, _ = pymap3d.geodetic2enu(fix.lat_deg, fix.lon_deg, fix.alt_m, *self.origin)
        ref = self.ref.at(t_fix, self.lever)
        sim = self.plant.truth(t_fix, self.last_cmd[0])
        lat, lon, alt = pymap3d.enu2geodetic(sim.x_m + (float(e) - ref.x_m), sim.y_m + (float(n) - ref.y_m), 0.0,
                                             *self.origin)
        vn = sim.vel_n_mps + (fix.vel_n_mps - ref.vel_n_mps)
        ve = sim.vel_e_mps + (fix.vel_e_mps - ref.vel_e_mps)
        return codec.gps_fields(GpsFix(t_sent, float(lat), float(lon), float(alt), vn, ve, fix.vel_d_mps, fix.itow_ms, True))


class EncoderReplay:
    """The wheel encoder: every recorded report again, at its recorded read and with its
    recorded stamp (the edge's time), its count the simulated wheel's distance at that stamp
    plus the recorded count's error there (against ``ref``'s distance)."""

    def __init__(self, reads: list[tuple[int, list[tuple[int, int]]]], ref: Track, counts_per_m: float,
                 clock: SimClock, plant: PlantTruth) -> None:
        self.reads, self.ref, self.cpm, self.clock, self.plant = reads, ref, counts_per_m, clock, plant
        self._i = 0
        self._count: int | None = None
        self._count0: int | None = None

    def device_output(self) -> bytes:
        now, events = self.clock.now_us(), []
        while self._i < len(self.reads) and self.reads[self._i][0] <= now:
            read, reports = self.reads[self._i]
            self._i += 1
            for stamp, count in reports:
                at = stamp if read - EDGE_STAMP_WINDOW_US <= stamp <= read else read   # a stamp on another clock: the read
                if self._count0 is None:
                    self._count0 = count - round(self.ref.distance_at(at) * self.cpm)
                error = (count - self._count0) - self.ref.distance_at(at) * self.cpm
                target = round(self.plant.distance_at(at) * self.cpm + error)
                if self._count is None:
                    self._count = target
                    continue
                delta = target - self._count
                while delta:
                    step = max(-MAX_STEP, min(MAX_STEP, delta))
                    events += [InputEvent.at(stamp, EV_REL, REL_X, step), InputEvent.at(stamp, EV_SYN, SYN_REPORT, 0)]
                    delta -= step
                self._count = target
        return encode_events(events) if events else b""

    def device_input(self, data: bytes) -> None:
        return None


def _decode_streams(log: Log, itow_bytes: int = 2):
    """The recorded MNAV frames as ``(read, sent, message)``, ``sent`` the time the robot's
    driver gave the frame (its recorded ``ImuSample``'s: when the device sent it, however late
    it was read), and the encoder's reads as ``(read, [(stamp, count), ...])``."""
    mnav = codec.MnavDecoder(itow_bytes)
    recorded = [f for _, f in log.topics.get("ImuSample", [])]
    k = 0
    samples = []
    for t, chunk in log.raw_in.get("mnav", []):
        for frame, _ in mnav.split(chunk):
            messages = mnav.decode(frame, t)
            sent = t
            imu = next((m for m in messages if isinstance(m, ImuSample)), None)
            if imu is not None and k < len(recorded) and recorded[k]["accel_x_mps2"] == imu.accel_x_mps2 and \
                    recorded[k]["gyro_z_radps"] == imu.gyro_z_radps:
                sent = min(int(recorded[k]["t_us"]), t)
                k += 1
            samples += [(t, sent, m) for m in messages]
    enc = EvdevDecoder()
    reads = [(t, [(w.t_us, w.count) for w in enc.feed(chunk, t)]) for t, chunk in log.raw_in.get("encoder", [])]
    return samples, reads


def recorded_truth(log: Log, robot: str | None = None,
                   stats: ReadStats | None = None) -> tuple[list[dict[str, Any]], dict[str, Any]] | None:
    """``robot``'s truth (default the log's): the log's own ``Truth`` topic (the importers'),
    or the real-time HIL's ``ROBOT.truth`` log beside it, with that log's metadata (the
    world's plant and actuators); None when there is none (a real robot's log)."""
    robot = robot or log.robot
    if robot == log.robot and "Truth" in log.topics:
        return [f for _, f in log.topics["Truth"]], {}
    if log.directory is None or f"{robot}{TRUTH_SUFFIX}" not in log_names(log.directory):
        return None
    # the truth log, too, holds every run: the records of this one's time (the robot's clock
    # runs on from one boot to the next; the followed robot's, its own: the world's time)
    if robot == log.robot:
        lo, hi, key = log.loop_t0_us - 1_000_000, log.end_us + 1_000_000, "t_us"
    else:
        own = recorded_truth(log)
        if own is None or own[0][0].get("world_t_us") is None:
            return None
        lo, hi, key = own[0][0]["world_t_us"] - 1_000_000, own[0][-1]["world_t_us"] + 1_000_000, "world_t_us"
    meta: dict[str, Any] = {}
    header: dict[str, Any] = {}
    truth = []
    for rec in read_log(log.directory, f"{robot}{TRUTH_SUFFIX}", ReadStats() if stats is None else stats):
        if rec.kind == HEADER:
            header = rec.json().get("metadata") or {}
        elif rec.kind == TOPIC and rec.name.rsplit(".", 1)[-1] == "Truth":
            fields = rec.json()
            if fields.get(key) is not None and lo <= fields[key] <= hi:
                meta = meta or header
                truth.append(fields)
    return (truth, meta) if len(truth) >= 2 else None


def _followed_robot(log: Log, system_id: int) -> str | None:
    """The name of the robot with ``system_id`` among the logs beside ``log`` (None: not there)."""
    if log.directory is None:
        return None
    for name in log_names(log.directory):
        if name.endswith(TRUTH_SUFFIX) or name == log.robot:
            continue
        for rec in read_log(log.directory, name, ReadStats()):
            if rec.kind == HEADER:
                robot = ((rec.json().get("metadata") or {}).get("config") or {}).get("robot", {})
                if robot.get("system_id") == system_id:
                    return name
                break
    return None


class LeaderTruth:
    """The followed robot's truth at a time on the follower's clock: both truth logs carry the
    world's time of each plant tick, which relates the two robots' clocks."""

    def __init__(self, own: list[dict[str, Any]], leader: list[dict[str, Any]]) -> None:
        self.own_t = np.array([f["t_us"] for f in own], float)
        self.own_world = np.array([f["world_t_us"] for f in own], float)
        self.track = Track.from_truth([{**f, "t_us": f["world_t_us"]} for f in leader])

    def pose_at(self, t_us: float) -> tuple[float, float, float]:
        return self.track.pose_at(float(np.interp(t_us, self.own_t, self.own_world)))


class DamagedLog(ReplayError):
    """A log whose damage (a record or chunk left out, not only a torn tail) would change what
    the replay through the plant finds (the command line's exit status 4)."""

    exit_status = 4


def damage_of(log: Log, truth_stats: ReadStats) -> dict[str, Any]:
    """What the reader left out of the robot's log and of its truth log."""
    return {"log": {**log.stats.as_dict(), "damage": log.stats.damage()},
            "truth": {**truth_stats.as_dict(), "damage": truth_stats.damage()}}


def _check_damage(log: Log, truth_stats: ReadStats, accept: bool) -> None:
    """Refuse (``DamagedLog``) a log with records left out in its middle: the replay would run
    on data with a gap and print figures as if it were whole. A torn tail only shortens it."""
    gaps = [f"{what}: {st.damage()}" for what, st in ((f"{log.robot}'s log", log.stats),
                                                       (f"{log.robot}'s truth log", truth_stats))
            if st.corrupt_records or st.empty_segments]
    if gaps and not accept:
        raise DamagedLog(f"{'; '.join(gaps)}: the replay would run on data with gaps; "
                         "`log recover` shows what is left, --accept-damage replays it anyway")


def run(log: Log, controller: str | None = None, overrides: dict[str, float] | None = None,
        key_file: str | None = None, accept_damage: bool = False) -> dict[str, Any]:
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
    est = Track.from_estimates(log.topics["VehicleState"])
    truth_stats = ReadStats()
    truth = recorded_truth(log, stats=truth_stats)
    _check_damage(log, truth_stats, accept_damage)
    damage = {"log_damage": damage_of(log, truth_stats)}
    ref = Track.from_truth(truth[0]) if truth is not None else est
    world = truth[1].get("world", {}) if truth is not None else {}
    v = cfg.vehicle
    body = dict(mass_kg=v.mass_kg, length_m=v.length_m, wheel_radius_m=v.wheel_radius_m, steer_tau_s=v.steer_tau_s,
                steer_limit_rad=v.steer_limit_rad, drive_torque_limit_n_m=v.drive_torque_limit_n_m,
                steer_rate_limit_radps=v.steer_rate_limit_radps)
    # the world the log came from where it says (a HIL run's truth log), else the robot's body
    # from its configuration and the thesis's friction
    params = plant_model.PlantParams(**{**body, **world.get("plant", {})})
    lever = 0.5 * v.length_m
    # the runtime starts where the log does, so each of its tasks runs when it ran live (its
    # TIMESYNC requests then carry the stamps the recorded answers echo); the plant starts
    # where the reference does (a HIL plant starts once every robot is READY) and stands before
    t_begin, t_plant = log.loop_t0_us, int(ref.t[0])
    plant = PlantTruth(params, lever)
    x0, y0, th0 = ref.pose_at(t_plant)
    steer0 = float(np.interp(t_plant, ref.t, ref.phi)) if np.isfinite(ref.phi).all() else float(est.phi[0])
    plant.history_t.append(min(t_begin, t_plant))
    plant.history.append(plant_model.start_state(x0, y0, th0, float(np.interp(t_plant, ref.t, ref.v)), steer0, params))
    plant.history_d.append(0.0)
    clock = SimClock(t_begin)
    last_cmd = [(0.0, steer0)]
    # what the ESC and servo act on: the pulses' inputs, the world's actuation delay later
    acting = plant_model.DelayedInputs(0.0, steer0, int(round(world.get("actuation_delay_s", 0.0) * 1e6)))
    samples, reads = _decode_streams(log)
    cal = cfg.calibration
    # the wheels turn and the pulses mean what they did in the world: its wheel radius, and the
    # hardware's pulse widths on its body (a HIL world's); a real robot's log: what its
    # configuration says, the best there is
    counts_per_m = cal.encoder_counts_per_rev / (2.0 * math.pi * params.wheel_radius_m)
    if world:
        hardware = config_mod.CalibrationTable()
        actuator_map = ActuatorMap.for_vehicle(params.nominal_model(), hardware.drive, hardware.steering)
    else:
        actuator_map = ActuatorMap.for_vehicle(cfg.model, cal.drive, cal.steering)
    maestro = MaestroEmulator(actuator_map)
    actuators = Actuators(actuator_map, ActuatorErrors(**world.get("actuator_errors", {})))
    leader_truth = None
    if truth is not None and truth[0][0].get("world_t_us") is not None:
        name = _followed_robot(log, cfg.controller.follows_system_id)
        lead = recorded_truth(log, name) if name is not None else None
        if lead is not None:
            leader_truth = LeaderTruth(truth[0], lead[0])
    sims = SimDevices("plantreplay")
    devices = {"mnav": MnavReplay(samples, ref, lever, cfg.robot.origin,
                                  world.get("gps_latency_s", cfg.estimator.gps_latency_s), clock, plant,
                                  last_cmd),
               "encoder": EncoderReplay(reads, ref, counts_per_m, clock, plant),
               "radio": RecordedPort(log.raw_in.get("radio", []), clock),
               "pwm": maestro}
    commands: list[DriveCommand] = []
    try:
        urls = {name: sims.add(name, dev) for name, dev in devices.items()}
        cfg = config_mod.from_dict({**cfg.raw, "devices": {**cfg.raw["devices"], **urls, "gcs": ""}}, cfg.source)
        unix0 = int(log.header.get("unix_us", 0)) - int(log.header.get("open_t_us", log.loop_t0_us))
        runtime = Runtime(cfg, clock, lambda: unix0 + clock.now_us(), on_command=commands.append)
        for name, value in {**log.params, **(overrides or {})}.items():
            if controller and name == "FOLL_CTRL":
                continue
            runtime.robot.params.set(name, value)
        # the loop runs at the recorded task times: every run that read a byte or wrote a
        # command left a record then, as late as it was live; where the log has none the loop
        # did not run (a stall is the robot's, and is replayed as one)
        times = [t for t in log.times if t >= t_begin]
        trace = {k: [] for k in ("t", "sep", "bear", "tau", "u", "x", "y", "est_dx", "est_dy", "est_dth",
                                 "truth_dx", "truth_dy", "truth_dth")}
        wall0 = time.perf_counter()
        t_prev = min(t_begin, t_plant)              # the plant runs from its start, the loop from its own
        n_cmd = 0
        for t in times:
            if t <= t_plant:                                  # the plant stands until it starts
                t_prev = max(t_prev, t)
                clock.set_us(max(clock.now_us(), t))
                runtime.loop.run_due(t)
                n_cmd = len(commands)
                continue
            t_prev = max(t_prev, t_plant)
            # the plant from the last task time to this one, split where the servo reads a new
            # pulse (its frames), with the pulses of each moment
            while True:
                frame = actuators.next_frame_us
                t_next = frame if frame is not None and t_prev < frame < t else t
                steps = int(round((t_next - t_prev) * 1e-6 / PLANT_STEP_S))
                if steps > 0:
                    maestro.advance_to(t_prev)
                    cmd = actuators.inputs(maestro.pulses())
                    acting.push(t_prev, cmd.tau_drive_n_m, cmd.steer_cmd_rad)
                    last_cmd[0] = acting.acting(t_prev)
                    s0 = s1 = plant.history[-1]
                    failed = None
                    try:
                        for a_us, b_us, tau, u in acting.pieces(t_prev, t_next):
                            n = max(1, int(round((b_us - a_us) * 1e-6 / PLANT_STEP_S)))
                            s1 = plant_model.integrate(s1, tau, u, params, (b_us - a_us) * 1e-6 / n, n)
                    except (ValueError, OverflowError, ZeroDivisionError) as exc:     # its arithmetic failed
                        failed = f" ({exc})"
                    if failed is not None or not all(math.isfinite(c) for c in s1) or abs(s1[3]) > 50.0:
                        return damage | _result(log, runtime, trace, commands, time.perf_counter() - wall0,
                                       aborted={"t_s": (t - t_plant) * 1e-6,
                                                "reason": f"the simulated plant ran away{failed or ''}"},
                                       controller=cfg.controller.name, devices=devices, ref=ref, leader_truth=leader_truth)
                    plant.history_d.append(plant.history_d[-1] + 0.5 * (s0[3] + s1[3]) * (t_next - t_prev) * 1e-6)
                    plant.history_t.append(t_next)
                    plant.history.append(s1)
                elif t_next != t:                  # a frame within a plant step: read it, integrate on
                    maestro.advance_to(t_next)
                    actuators.inputs(maestro.pulses())
                t_prev = t_next
                if t_next == t:
                    break
            clock.set_us(t)
            runtime.loop.run_due(t)
            if len(commands) > n_cmd:
                n_cmd = len(commands)
                own = plant.history[-1]
                est_now = runtime.nav.estimate() if runtime.nav.ready else None
                if est_now is not None:                   # against the plant when the estimate holds
                    then = plant.truth(est_now.state.t_us, last_cmd[0])
                    trace["est_dx"].append(est_now.state.x_m - then.x_m)
                    trace["est_dy"].append(est_now.state.y_m - then.y_m)
                    trace["est_dth"].append(wrap_angle(est_now.state.heading_rad - then.heading_rad))
                if leader_truth is not None:                # within the truth's span (the world's run)
                    lead_pose = leader_truth.pose_at(t) if t <= leader_truth.own_t[-1] else None
                else:                                       # as the replayed robot's predictor has it
                    prediction = leader_predictor.predict(runtime.robot.predictor, t)
                    lead_pose = None if prediction is None else \
                        (prediction.state.x_m, prediction.state.y_m, prediction.state.heading_rad)
                if lead_pose is not None:
                    sp = runtime.robot.setpoint
                    err = formation_errors(*lead_pose, own[0], own[1], own[2],
                                           sp.separation_m, sp.bearing_rad, 0.5 * v.length_m, cfg.controller.formation)
                    trace["t"].append((t - t_plant) * 1e-6)
                    trace["sep"].append(err.separation_m - sp.separation_m)
                    trace["bear"].append(math.degrees(wrap_angle(err.bearing_rad - sp.bearing_rad)))
                    trace["tau"].append(commands[-1].tau_drive_n_m)
                    trace["u"].append(commands[-1].steer_cmd_rad)
                    trace["x"].append(own[0])
                    trace["y"].append(own[1])
                    if truth is not None:
                        tx, ty, tth = ref.pose_at(t)
                        trace["truth_dx"].append(own[0] - tx)
                        trace["truth_dy"].append(own[1] - ty)
                        trace["truth_dth"].append(wrap_angle(own[2] - tth))
        return damage | _result(log, runtime, trace, commands, time.perf_counter() - wall0, None, cfg.controller.name, devices,
                       ref=ref, leader_truth=leader_truth)
    finally:
        sims.close()


def _result(log, runtime, trace, commands, wall_s, aborted, controller, devices, ref, leader_truth) -> dict[str, Any]:
    summary = runtime.summary()
    runtime.close()
    t = np.asarray(trace["t"])
    sep, bear = np.asarray(trace["sep"]), np.asarray(trace["bear"])
    n = t.size

    def rms(a):
        a = np.asarray(a)
        return float(np.sqrt(np.mean(np.square(a)))) if a.size else None
    truth_pos = np.hypot(trace["truth_dx"], trace["truth_dy"])
    return {"robot": log.robot, "mode": "through_plant", "controller": controller,
            "log_duration_s": log.duration_s, "wall_s": wall_s,
            "realtime_factor": log.duration_s / wall_s if wall_s > 0 else None,
            "sensor_errors_against": ref.source,
            "formation_scored_against": "the followed robot's truth" if leader_truth is not None
            else "the followed robot's broadcast states, as the replayed robot's predictor has them",
            "commands": len(commands), "nonfinite_commands": summary["nonfinite_commands"],
            **formation_figures(t, sep, bear, stopped=aborted is not None),
            "drive_torque_max_abs_n_m": float(np.max(np.abs(trace["tau"]))) if n else None,
            "aborted": aborted, "mnav_frames": devices["mnav"].frames,
            "estimate_error_rms_m": rms(np.hypot(trace["est_dx"], trace["est_dy"])[len(trace["est_dx"]) // 4:])
            if trace["est_dx"] else None,
            # the replayed plant against the truth the log came from (a HIL log's)
            "pose_error_vs_truth_rms_m": rms(truth_pos) if truth_pos.size else None,
            "pose_error_vs_truth_max_m": float(truth_pos.max()) if truth_pos.size else None,
            "heading_error_vs_truth_rms_deg": float(np.degrees(rms(trace["truth_dth"]))) if trace["truth_dth"] else None,
            "runtime": {k: summary.get(k) for k in ("decision", "nav", "mnav", "encoder", "events", "followed_clock_offset_us")},
            "trace": {k: [float(x) for x in v] for k, v in trace.items()}}


def reproduces(replayed: dict[str, Any]) -> bool | None:
    """Whether a replay reproduces the run its log recorded: the replayed plant's position and
    heading against the recorded truth, RMS over the run, within ``REPRODUCE_POSITION_M`` and
    ``REPRODUCE_HEADING_DEG``, and the plant did not run away. None where the log has no
    truth to compare with (a real robot's log). Only a replay with the controller and gains
    the robot flew can reproduce its run; one with others is a what-if."""
    pos, heading = replayed.get("pose_error_vs_truth_rms_m"), replayed.get("heading_error_vs_truth_rms_deg")
    if pos is None or heading is None:
        return None
    return replayed["aborted"] is None and pos <= REPRODUCE_POSITION_M and heading <= REPRODUCE_HEADING_DEG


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
