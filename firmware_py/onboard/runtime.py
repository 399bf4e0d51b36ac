"""The on-board runtime: one robot's whole stack on its loop, the same on the robot and in HIL.

    devices (by URL) -> drivers -> navigation filter -> robot core (modes and failsafes,
    controller, leader link, telemetry) -> actuator map -> PWM bytes; every port's bytes,
    the decoded topics and the events -> the recorder.

Tasks (``firmware_py.onboard.loop``):

| task | rate | does |
|---|---|---|
| sensors | ``[loop] sensor_rate_hz`` (210) | read the MNAV as it arrives: IMU -> predict, GPS -> update, R/C -> manual override; read the radio and base-station links (TIMESYNC answered, the followed robot's states taken) |
| control | ``[loop] control_rate_hz`` (50) | encoder -> wheel speed -> update; the estimate and the devices' health -> the robot core (broadcast, receive, supervisor, controller) -> actuators; telemetry; recorder |
| housekeeping | 4 Hz | systemd watchdog (only the loop pings it: a stalled loop stops the pings), status, recorder flush |

Time: the loop's clock (monotonic on the robot, simulated in HIL) and an injected wall clock
for signing timestamps and logs. Nothing else reads time.
"""

from __future__ import annotations

import collections
import dataclasses
import gc
import math
import time
from collections import deque
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Callable

import numpy as np

from firmware_py.kernel import geodesy
from firmware_py.drivers.encoder.sources import EvdevSource
from firmware_py.drivers.encoder.speed import SpeedEstimator
from firmware_py.drivers.mnav.driver import DEFAULT_SEQUENCE, MnavDriver
from firmware_py.drivers.pwm.actuator import ActuatorMap, ActuatorOutput
from firmware_py.drivers.radio.mavlink import MAV
from firmware_py.drivers.radio.tlog import TLOG_SUFFIXES, TlogWriter
from firmware_py.drivers.transport import Transport, open_transport
from firmware_py.estimator.actuator_id import ActuatorEstimate, ActuatorIdConfig, ActuatorIdentifier
from firmware_py.estimator.nav_filter import NavFilter, extrapolate
from firmware_py.estimator import time_sync
from firmware_py.kernel.clock import Clock
from firmware_py.onboard import commissioning as comm
from firmware_py.onboard.config import RobotConfig
from firmware_py.onboard.loop import Loop, Samples, Task, apply_realtime, percentile
from firmware_py.kernel.messages import DriveCommand, GpsFix, ImuSample, RcInput
from firmware_py.onboard.modes import DeviceHealth
from firmware_py.onboard import robot_params
from firmware_py.onboard.robot import Robot

EVENTS_KEPT = 200               # the last transitions and notes, for the summary
WINDOW_S = 60.0                 # the loop's statistics are also kept per window of this length
ACTUATOR_TIMEOUT_S = 0.5        # writes failing for this long: the PWM link is lost
ACTUATOR_LATENCY_CHANGE_S = 0.005   # an identified latency this far from the one in use replaces it
ACTUATOR_TAU_CHANGE = 0.1           # an identified servo time constant this far (log ratio) replaces it
PHASES = ("drivers", "estimator", "controller", "actuators", "telemetry", "recorder")


def proc_status_kib(field: str) -> int | None:
    """A memory figure of this process from /proc/self/status (``VmRSS`` now, ``VmHWM`` its
    peak), KiB; None where /proc is not there."""
    try:
        with open("/proc/self/status") as fh:
            for line in fh:
                if line.startswith(field + ":"):
                    return int(line.split()[1])
    except OSError:
        pass
    return None


def _servo_codec(protocol: str):
    if protocol == "maestro":
        from firmware_py.drivers.pwm.maestro import MaestroCodec
        return MaestroCodec()
    if protocol == "ssc32":
        from firmware_py.drivers.pwm.ssc32 import Ssc32Codec
        return Ssc32Codec()
    from firmware_py.drivers.pwm.mnav_ss import SsCodec
    return SsCodec()


class RecordedTransport:
    """A transport whose bytes, both ways, also go to the recorder, stamped with the time the
    running task was given (``now``): what a replay hands the same task back at."""

    def __init__(self, name: str, transport: Transport, recorder, now: Callable[[], int]) -> None:
        self.name, self._t, self._recorder, self._now = name, transport, recorder, now

    def __getattr__(self, item: str) -> Any:            # url, counters, connected, reconfigure, ...
        return getattr(self._t, item)

    @property
    def connected(self) -> bool:
        return self._t.connected

    def read(self) -> bytes:
        data = self._t.read()
        if data and self._recorder is not None:
            self._recorder.raw_in(self._now(), self.name, data)
        return data

    def write(self, data: bytes) -> bool:
        ok = self._t.write(data)
        if self._recorder is not None:
            self._recorder.raw_out(self._now(), self.name, data)
        return ok

    def close(self) -> None:
        self._t.close()


@dataclass
class PhaseCosts:
    """Time spent per phase of the control path, ns (for the benchmark and the status), and
    each control period's whole cost: the control tick's phases plus the sensor task's reads
    since the previous tick (the last ``SAMPLES`` periods, for the percentiles)."""

    ns: dict[str, int] = field(default_factory=lambda: dict.fromkeys(PHASES, 0))
    ticks: int = 0
    pending_ns: int = 0            # the sensor task's work since the last control tick
    period_ns: Samples = field(default_factory=Samples)

    def per_tick_us(self) -> dict[str, float]:
        return {k: v / max(self.ticks, 1) / 1000.0 for k, v in self.ns.items()}

    def period_us(self) -> dict[str, float | None]:
        """The whole cost of a control period: median and p99, us."""
        a = np.asarray(self.period_ns, float) / 1000.0
        return {"p50": percentile(a, 50), "p99": percentile(a, 99)}


class Runtime:
    def __init__(self, config: RobotConfig, clock: Clock, wall_us: Callable[[], int] | None = None,
                 notifier=None, recorder_metadata: dict | None = None,
                 on_command: Callable[[DriveCommand], None] | None = None,
                 cost_ns: Callable[[], int] = time.perf_counter_ns, t0_us: int | None = None) -> None:
        self.cfg = config
        self._cost_ns = cost_ns       # what the phases and run times are measured by (Loop's)
        self.clock = clock
        # the loop's t0: its deadlines are t0 + k / rate; the loop starts now (a robot that boots
        # at a later instant of a simulated clock: that instant, ``t0_us``, on its clock)
        self.started_us = clock.now_us() if t0_us is None else int(t0_us)
        self._task_us: int | None = None          # the running task's time
        self.on_command = on_command
        self.wall_us = wall_us or (lambda: time.time_ns() // 1000)
        self.notifier = notifier
        self.notes: list[str] = []
        self.events: deque[tuple[int, int, str]] = deque(maxlen=EVENTS_KEPT)   # (t_us, severity, text)
        self.recorder = None
        spec = config.robot_spec()
        params = robot_params.load_params(spec)    # the defaults and the file's overrides: the robot's
        if config.recorder.enabled:
            from firmware_py.onboard.recorder.writer import Recorder
            r = config.recorder
            # the parameters in force at start: the log's firmware_py.parameters record, what a
            # third-party tool shows
            params_at_start = params.values()
            self.recorder = Recorder(r.directory, config.robot.name, flush_interval_s=r.flush_interval_s,
                                     fsync_interval_s=r.fsync_interval_s, rotate_bytes=int(r.rotate_mb * 2 ** 20),
                                     # the wall and own clocks, together, at the loop's start
                                     unix_us=self.wall_us() + self.started_us - clock.now_us(), t_us=self.started_us,
                                     metadata={"source": config.source, "config": config.raw,
                                               "parameters": params_at_start, "loop_t0_us": self.started_us,
                                               **(recorder_metadata or {})})
        d = config.devices

        def port(name: str, url: str) -> RecordedTransport:
            return RecordedTransport(name, open_transport(url, clock), self.recorder, self._now_us)

        mnav_port = port("mnav", d.mnav)
        self.mnav = MnavDriver(mnav_port, initial_baud=getattr(mnav_port._t, "baud", 38400) or 38400,
                               run_baud=d.mnav_run_baud, startup=DEFAULT_SEQUENCE if d.mnav_startup else ())
        self.encoder = EvdevSource(port("encoder", d.encoder))
        cal, model = config.calibration, config.model
        self.speed = SpeedEstimator(cal.encoder_counts_per_rev, model.wheel_radius_m, cal.speed_window_s,
                                    edge_latency_s=cal.encoder_edge_latency_s)
        self.actuators = ActuatorOutput(port("pwm", d.pwm), _servo_codec(d.pwm_protocol),
                                        ActuatorMap.for_vehicle(model, cal.drive, cal.steering))
        ports = {"radio": port("radio", d.radio)}
        if d.gcs:
            ports["gcs"] = port("gcs", d.gcs)
        # what the modem sent and received, NAME.tlog; the base station's link apart, NAME.gcs.tlog
        tlogs = {port: TlogWriter(Path(config.link.tlog_dir) / f"{config.robot.name}{TLOG_SUFFIXES[port]}")
                 for port in ports} if config.link.tlog_dir else {}
        self.robot = Robot(spec, ports, tlogs, params)
        self.robot.on_event = self._on_event
        if self.recorder is not None:             # what the parameters were at start (the file's overrides)
            self.recorder.event(self.started_us, "runtime_start", loop_t0_us=self.started_us,
                                params=self.robot.params.changed())
        self.nav = NavFilter(config.estimator)
        # the steering's latency and servo as measured while driving ([vehicle] identify_actuation)
        self.actuator_id = (ActuatorIdentifier(ActuatorIdConfig(), config.vehicle.length_m)
                            if config.vehicle.identify_actuation else None)
        self.costs = PhaseCosts()
        self.last_imu_us: int | None = None
        self.imu_age_us = Samples()          # the newest IMU sample's age at each control tick
        self.encoder_report_age_us: int | None = None   # the newest edge's age when its report was read
        # steering commands on their way to the wheels ([vehicle] actuation_latency_s): the
        # filter's steering model takes each when it acts, (t_us it acts, rad)
        self._steer_in_flight: collections.deque[tuple[int, float]] = collections.deque()
        self.last_fix_us: int | None = None
        self._ground_speed_mps: float | None = None     # the last fix's, for the speed limit
        self.last_actuator_failure_us: int | None = None
        self._failures_seen = 0
        self._wheel_readings = 0
        self._first_imu_us: int | None = None
        self.windows: deque[dict[str, Any]] = deque(maxlen=24 * 60)   # a day of one-minute windows
        # commissioning: what the sensors measure while the drive runs, and its outcome
        self._commissioning: tuple[comm.Program, comm.Record] | None = None
        self.commissioned: dict[str, Any] | None = None      # the last drive's report
        self._window_us, self._window_runs, self._window_overruns, self._window_skipped = self.started_us, 0, 0, 0
        self._start_pose = tuple(config.robot.start_pose) if config.robot.start_pose else None
        self.first_control_us: int | None = None
        lp = config.loop
        self.loop = Loop([Task("sensors", lp.sensor_rate_hz, 1000.0, self.sensors),
                          Task("control", lp.control_rate_hz, 3000.0, self.control),
                          Task("housekeeping", 4.0, 2000.0, self.housekeeping)], t0_us=self.started_us,
                         cost_ns=cost_ns)

    # -- tasks --------------------------------------------------------------------------------

    def _now_us(self) -> int:
        return self.clock.now_us() if self._task_us is None else self._task_us

    def sensors(self, t_us: int) -> None:
        self._task_us = t_us
        t0 = self._cost_ns()
        messages = self.mnav.poll(t_us)
        t1 = self._cost_ns()
        origin = self.cfg.robot.origin
        # each message carries the time its frame was sent (a backlog read after a stall keeps
        # its samples' times): the filter takes them in that order, a fix as received then
        record = self._commissioning[1] if self._commissioning is not None else None
        for msg in messages:
            if isinstance(msg, ImuSample):
                if record is not None:
                    record.imu_sample(msg.t_us, -msg.gyro_z_radps, msg.accel_x_mps2)
                self._steering_acting_by(msg.t_us)
                self.nav.imu(msg)
                if self._start_pose is not None and self.nav.t_us is not None:
                    self.nav.set_pose(*self._start_pose)          # a known start: no GPS here
                    self._start_pose = None
                self.nav.carlike()
                self.last_imu_us = msg.t_us
            elif isinstance(msg, RcInput) and msg.manual_override:
                # a human drives through the R/C: its steering is what the wheels are told
                fraction = self.mnav.rc_steer_fraction()
                if fraction is not None:
                    self._steer_in_flight.clear()
                    self.nav.steering_command(fraction * self.cfg.vehicle.steer_limit_rad)
            elif isinstance(msg, GpsFix) and msg.fresh:
                e, n, _ = geodesy.geodetic2enu(msg.lat_deg, msg.lon_deg, msg.alt_m, *origin)
                self.nav.gps(msg.t_us, float(e), float(n), msg.vel_e_mps, msg.vel_n_mps)
                self.last_fix_us = msg.t_us
                self.robot.gps_fix(msg)
                self._ground_speed_mps = math.hypot(msg.vel_e_mps, msg.vel_n_mps)
                if record is not None:
                    record.fix(msg.t_us, float(e), float(n), self._ground_speed_mps)
        t2 = self._cost_ns()
        # the links too, as they arrive: a TIMESYNC request is answered within a sensor period
        # of its arrival, and the followed robot's states are taken then
        self.robot.receive(t_us, self.wall_us())
        t3 = self._cost_ns()
        if self.recorder is not None:
            for msg in messages:
                if not isinstance(msg, RcInput):
                    self.recorder.topic(t_us, msg)
        t4 = self._cost_ns()
        c = self.costs
        c.ns["drivers"] += t1 - t0
        c.ns["estimator"] += t2 - t1
        c.ns["controller"] += t3 - t2
        c.ns["recorder"] += t4 - t3
        c.pending_ns += t4 - t0

    def control(self, t_us: int) -> None:
        self._task_us = t_us
        unix_us = self.wall_us()
        c = self.costs
        t0 = self._cost_ns()
        edge_before = self.encoder.last_edge_t_us
        ticks = self.encoder.poll(t_us)
        if self.encoder.last_edge_t_us is not None and self.encoder.last_edge_t_us != edge_before:
            self.encoder_report_age_us = t_us - self.encoder.last_edge_t_us
        wheel = self.speed.update(t_us, ticks.count, self.encoder.last_edge_t_us, self.encoder.quality)
        t1 = self._cost_ns()
        self._wheel_readings += 1
        if self._wheel_usable(t_us):
            # the reading's span is centred mean_age_s before now; the filter's state is as of
            # its last IMU sample (up to a sensor period before now, or more): its age then
            lag_s = 0.0 if self.nav.t_us is None else (t_us - self.nav.t_us) * 1e-6
            self.nav.wheel_speed(wheel.speed_mps, age_s=wheel.mean_age_s - lag_s)
        est = self.nav.estimate()
        own = extrapolate(est.state, t_us) if est is not None and self.nav.ready else None
        t2 = self._cost_ns()
        robot = self.robot
        if self.last_imu_us is not None:
            self.imu_age_us.append(t_us - self.last_imu_us)
        fresh = self._age(self.last_fix_us, t_us) <= self.cfg.failsafe.gps_timeout_s
        robot.observe(own, self._ground_speed_mps if fresh else None)
        robot.broadcast(t_us, unix_us)
        robot.receive(t_us, unix_us)
        devices = DeviceHealth(own_ok=own is not None and est.position_ok and est.heading_ok,
                               imu_age_s=self._age(self.last_imu_us, t_us), gps_age_s=self._age(self.last_fix_us, t_us),
                               actuator_ok=self._actuator_ok(t_us), manual_override=self.mnav.manual_override)
        command = robot.control(t_us, devices)
        self._commissioning_tick(t_us, ticks.count, command, own)
        t3 = self._cost_ns()
        self.actuators.send(command)
        if self.on_command is not None:
            self.on_command(command)
        if not devices.manual_override:         # under R/C the sensors task gives the steering
            latency_us = int(round(robot.spec.actuation_latency_s * 1e6))   # configured, or measured
            if latency_us:
                self._steer_in_flight.append((t_us + latency_us, command.steer_cmd_rad))
            else:
                self.nav.steering_command(command.steer_cmd_rad)
        if self.actuator_id is not None:
            # the yaw rate as of the filter's last IMU sample, at that sample's time (a 50 Hz
            # MNAV packet is up to a period old at the tick: read as the tick's, it is latency)
            if devices.manual_override or own is None:
                fitted = self.actuator_id.tick(t_us, command.steer_cmd_rad, None, None)
            else:
                s = est.state
                fitted = self.actuator_id.tick(t_us, command.steer_cmd_rad, s.speed_mps, s.yaw_rate_radps, s.t_us)
            if fitted:
                self._actuators_identified(self.actuator_id.estimate)
        t4 = self._cost_ns()
        robot.report(t_us, unix_us)
        t5 = self._cost_ns()
        if self.recorder is not None:
            if own is not None:
                self.recorder.topic(t_us, own)
            self.recorder.topic(t_us, command)
            formation = robot.formation_error(t_us)
            if formation is not None:
                self.recorder.topic(t_us, formation)
            self.recorder.poll(t_us)
        t6 = self._cost_ns()
        for phase, dt in zip(PHASES, (t1 - t0, t2 - t1, t3 - t2, t4 - t3, t5 - t4, t6 - t5)):
            c.ns[phase] += dt
        c.ticks += 1
        c.period_ns.append(t6 - t0 + c.pending_ns)
        c.pending_ns = 0
        if self.first_control_us is None:
            self.first_control_us = t_us
            if self.notifier is not None:
                self.notifier.ready(self.status_text())

    def _commissioning_tick(self, t_us: int, counts: int, command: DriveCommand, own) -> None:
        """Record the drive while it runs; when it has ended, identify and write the results."""
        program = self.robot.program
        if program is None:
            return
        if self._commissioning is None or self._commissioning[0] is not program:
            self._commissioning = (program, comm.Record())
        record = self._commissioning[1]
        if not program.finished and own is not None:
            record.tick(t_us, counts, command, own)
        elif program.finished and self.robot.supervisor.decision.mode != "commission":
            self._commissioning = None
            self.robot.program = None
            self.commissioned = self._identify(program, record)

    def _identify(self, program: comm.Program, record: comm.Record) -> dict[str, Any]:
        """The drive's record -> the findings, the fragment, the report (the robot stands: the
        loop waits for the fit, about a second)."""
        cfg = self.cfg
        record.phases = list(program.phases)
        report: dict[str, Any] = {"robot": cfg.robot.name, "config": cfg.source, "outcome": program.phase,
                                  "reason": program.reason, "area": dataclasses.asdict(program.area),
                                  "plan": dataclasses.asdict(program.plan), "phases_t_us": list(program.phases),
                                  "configured": {k: getattr(cfg.model, k) for k in
                                                 ("length_m", "wheel_radius_m", "mass_kg", "drive_torque_limit_n_m")}}
        if program.phase == "done":
            findings = comm.identify(record, cfg.model, cfg.calibration.encoder_counts_per_rev, cfg.estimator.lever_m,
                                     cfg.estimator.gps_latency_s, cfg.estimator.gps_pos_sigma_m)
            tables, verdict = comm.fragment(findings, cfg.vehicle, cfg.calibration.steering, cfg.calibration.drive)
            report.update(findings.as_dict(), written=tables, verdict=verdict)
        else:
            tables = {}
        if cfg.commissioning.fragment:
            header = (f"Commissioning of {cfg.robot.name} ({cfg.source}), loaded over its configuration at start.\n"
                      f"Written by the robot; the report beside it says how each value was found.")
            try:
                comm.write_results(cfg.commissioning.fragment, tables, report, record, header)
            except OSError as exc:
                self.robot.event(f"commissioning results not written: {exc}", MAV.MAV_SEVERITY_WARNING)
        if program.phase == "done":
            n_ok = sum(v == "written" or v.startswith("measured again") for v in report["verdict"].values())
            self.robot.event(f"commissioning done: {n_ok} values written, "
                             f"{len(report['verdict']) - n_ok} not (the report says why); in force at the next start")
        return report

    def _actuators_identified(self, est: ActuatorEstimate) -> None:
        """A new measurement of the steering: taken by the robot (its laws, its prediction) and
        the filter (its steering model) when it moved by a step of the identifier's grid."""
        robot_spec = self.robot.spec
        if (abs(est.latency_s - robot_spec.actuation_latency_s) < ACTUATOR_LATENCY_CHANGE_S
                and abs(math.log(est.steer_tau_s / robot_spec.model.steer_tau_s)) < ACTUATOR_TAU_CHANGE):
            return
        if self.robot.actuators_identified(est.latency_s, est.steer_tau_s, f" (fit R2 {est.r2:.3f})"):
            self.nav.cfg = dataclasses.replace(self.nav.cfg, steer_tau_s=est.steer_tau_s)

    def _steering_acting_by(self, t_us: int) -> None:
        """Hand the filter the steering commands that have reached the wheels by ``t_us``."""
        while self._steer_in_flight and self._steer_in_flight[0][0] <= t_us:
            self.nav.steering_command(self._steer_in_flight.popleft()[1])

    def housekeeping(self, t_us: int) -> None:
        self._task_us = t_us
        if self.notifier is not None:
            self.notifier.watchdog()
            self.notifier.status(self.status_text())
        if self.recorder is not None:
            self.recorder.poll(t_us)
        if t_us - self._window_us >= WINDOW_S * 1e6:
            self._close_window(t_us)

    def _close_window(self, t_us: int) -> None:
        """The control task over the last ``WINDOW_S``: run-time percentiles, overruns, skipped
        periods and resident memory (the summary's ``windows``, a recorder event): what a soak
        reads its trends from."""
        st = self.loop.stats["control"]
        n = st.runs - self._window_runs
        recent = st.run_us.last(max(n, 0))
        window = {"t_s": (t_us - self.started_us) * 1e-6, "runs": n,
                  "overruns": st.overruns - self._window_overruns, "skipped": st.skipped - self._window_skipped,
                  "run_us_p50": percentile(recent, 50), "run_us_p99": percentile(recent, 99),
                  "rss_kib": proc_status_kib("VmRSS")}
        self.windows.append(window)
        if self.recorder is not None:
            self.recorder.event(t_us, "loop_window", **window)
        # on the grid of WINDOW_S from the start: a housekeeping tick's lateness does not add up
        window_us = int(WINDOW_S * 1e6)
        self._window_us, self._window_runs = t_us - (t_us - self._window_us) % window_us, st.runs
        self._window_overruns, self._window_skipped = st.overruns, st.skipped

    def _wheel_usable(self, t_us: int) -> bool:
        """A reading the filter may use: not the first (no time base), not before the IMU has
        started the filter, and not a "stopped" reading from an encoder that has shown no
        edge yet within the stop timeout of the filter's start: a robot that boots moving (a
        restart on the road) reads no edges in its first ticks, which must not start the
        speed at 0."""
        if self._wheel_readings < 2 or self.last_imu_us is None or not self.speed.timed:
            return False
        if self._first_imu_us is None:
            self._first_imu_us = t_us
        return self.encoder.last_edge_t_us is not None or \
            (t_us - self._first_imu_us) * 1e-6 >= self.speed.stop_timeout_s

    # -- health -------------------------------------------------------------------------------

    @staticmethod
    def _age(last_us: int | None, t_us: int) -> float:
        return math.inf if last_us is None else (t_us - last_us) * 1e-6

    def _actuator_ok(self, t_us: int) -> bool:
        failures = self.actuators.counters.write_failures
        if failures != self._failures_seen:
            self._failures_seen = failures
            self.last_actuator_failure_us = t_us
        recent = self.last_actuator_failure_us is not None and \
            (t_us - self.last_actuator_failure_us) * 1e-6 < ACTUATOR_TIMEOUT_S
        return self.actuators.transport.connected and not recent

    def _on_event(self, severity: int, text: str) -> None:
        self.events.append((self.clock.now_us(), severity, text))
        if self.recorder is not None:
            self.recorder.event(self.clock.now_us(), "event", severity=severity, text=text)

    def status_text(self) -> str:
        d = self.robot.supervisor.decision
        return f"{self.cfg.robot.name}: {d.mode} ({d.action}{', ' + d.cause if d.cause else ''})"

    # -- running ------------------------------------------------------------------------------

    def run(self, stop: Callable[[], bool], sleep: Callable[[float], None] = time.sleep) -> None:
        """The robot's loop, until ``stop()``; the actuators are left at neutral however it ends."""
        self.notes = apply_realtime(self.cfg.realtime)
        for note in self.notes:
            self.robot.event(note)
        self.discard_stale_input()
        # everything built so far lives as long as the process: out of the collector's sight,
        # so a collection in the loop only walks what the loop itself allocated
        gc.collect()
        gc.freeze()
        try:
            self.loop.run(self.clock, stop, sleep)
        finally:
            self.close()

    def discard_stale_input(self) -> dict[str, int]:
        """Drop what the devices sent while no process read them: after a restart, a second
        of MNAV packets (the filter would start a second in the past and work through them)
        and of encoder edges queued in the ports. Before the first tick; the bytes dropped per
        port."""
        stale = {name: len(t.read()) for name, t in (("mnav", self.mnav.transport), ("encoder", self.encoder.transport),
                                                      *self.robot.session.ports.items())}
        if any(stale.values()):
            self.robot.event("discarded stale input at start: " + ", ".join(f"{n} {b} B" for n, b in stale.items() if b))
        return stale

    def close(self) -> None:
        self._task_us = None                       # what close writes is stamped with the clock
        self.actuators.close()
        self.robot.close()
        for p in self.robot.session.ports.values():
            p.close()
        if self.recorder is not None:
            self.recorder.close()
        if self.notifier is not None:
            self.notifier.stopping()

    def summary(self) -> dict[str, Any]:
        """Loop statistics, per-phase costs, counters: for the result file and the benchmark."""
        d = self.robot.supervisor.decision
        now_us = self.clock.now_us()
        ages = np.asarray(self.imu_age_us, float)
        return {"loop": self.loop.summary(), "phase_us_per_tick": self.costs.per_tick_us(),
                "period_us": self.costs.period_us(),
                # how old the newest IMU sample the filter has taken is when a control tick runs
                "imu_age_at_control_us": {"p50": percentile(ages, 50), "p99": percentile(ages, 99),
                                          "max": percentile(ages, 100)},
                "decision": {"mode": d.mode, "action": d.action, "cause": d.cause},
                "windows": list(self.windows),
                "events": [{"t_s": (t - self.started_us) * 1e-6, "severity": sev, "text": text}
                           for t, sev, text in self.events],
                "startup_to_first_control_s": None if self.first_control_us is None
                else (self.first_control_us - self.started_us) * 1e-6,
                "nonfinite_commands": self.robot.nonfinite, "nonfinite_states": self.robot.nonfinite_states,
                "law_errors": self.robot.law_errors, "out_of_range_commands": self.robot.out_of_range,
                # the followed robot's clock minus this one's, as TIMESYNC finds it (None: not synced)
                "clock_us": now_us, "followed_clock_offset_us": self.robot.session.peer_offset_us(now_us),
                "followed_clock": time_sync.report(self.robot.session.time_sync),
                "overspeed_ticks": self.robot.overspeed, "unencodable_messages": dict(self.robot.session.unencodable),
                "nav": {"rejected": dict(self.nav.counters.rejected), "reacquisitions": self.nav.counters.reacquisitions,
                        "imu_saturated": self.nav.counters.imu_saturated,
                        "mag_alignments": self.nav.counters.mag_alignments},
                "mnav": {**self.mnav.decoder.counters.as_dict(), "no_fix_frames": self.mnav.decoder.no_fix_frames}, "encoder": {**self.encoder.counters.as_dict(), "edge_latency_s": self.speed.latency_s},
                "actuators": self.actuators.counters.as_dict(),
                "recorder": None if self.recorder is None else self.recorder.counters.__dict__.copy()}
