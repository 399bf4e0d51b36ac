"""One robot's runtime: its parameters, mode, controller, leader link and base-station link.

The same object runs on the robot (the loop calls its phases from its task table) and in
HIL (the simulator calls them on its simulated clock). Per control tick:

1. ``observe(own)``: the robot's own state (the navigation filter's estimate; truth in
   truth-mode HIL), or None while it has none;
2. ``broadcast(t)``: its state to the robots that follow it, as FOLLOW_TARGET at
   ``BCAST_RATE_HZ`` on the radio port (every robot does: a follower can be followed);
3. ``receive(t)``: every port is read and every message dispatched: the followed robot's
   state (by system id, ``FOLL_SYSID``) into the leader predictor; parameter requests;
   commands (answered with COMMAND_ACK); FTP (refused);
4. ``control(t)``: the drive command of the current mode, through the command guard;
5. ``report(t)``: telemetry due, parameter values streaming, events as STATUSTEXT.

Modes (``MODES``): stop (neutral outputs), manual (the MNAV's R/C pass-through drives the
servos; the runtime commands neutral), leader (track the trajectory), follower (the
formation controller). A mode that lacks what it needs (an own state; a trajectory; a
followed robot heard from) is refused. Disarmed, every mode outputs the safe stop. Every
transition is an event (STATUSTEXT).

Time: ``t_us`` is the robot's monotonic clock, ``unix_us`` its wall clock (signing
timestamps, tlogs); both are passed in, never read here.
"""

from __future__ import annotations

import dataclasses
import math
import struct
from collections import deque
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Callable

import numpy as np

from firmware_py.controllers import CONTROLLER_NAMES, FORMATION_CONTROLLERS, PARAM_PREFIXES, leader as leader_law
from firmware_py.controllers.api import FollowerParams
from firmware_py.controllers.geometry import formation_errors
from firmware_py.controllers.trajectories import Trajectory
from firmware_py.controllers.vehicle import VehicleModel
from firmware_py.onboard.link import commands as cmd
from firmware_py.onboard.link import leader as leader_msgs
from firmware_py.onboard.link import telemetry as tm
from firmware_py.drivers.radio.mavlink import MAV, MavCodec
from firmware_py.onboard.link.params import ParamProtocol
from firmware_py.drivers.radio.tlog import TlogWriter
from firmware_py.drivers.transport import Transport
from firmware_py.estimator import leader_predictor
from firmware_py.kernel.angles import wrap_angle
from firmware_py.kernel.messages import DriveCommand, FormationSetpoint, LeaderState, VehicleState
from firmware_py.onboard.modes import MODES, FailsafeConfig, Health, Supervisor
from firmware_py.onboard.params import ParamRegistry, ParamSpec, gains_from_params, gains_params
from firmware_py.onboard.safety import SAFE_STOP, guard_command

ORIGIN = (37.9514, -91.7713, 300.0)      # Missouri S&T, the thesis's home: the default fleet origin
PARAMS_PER_TICK = 10                     # PARAM_VALUEs streamed per report (500/s at 50 Hz)
LEADER_PREFIX = leader_law.PARAM_PREFIX


@dataclass(frozen=True)
class RobotSpec:
    """What a robot's runtime is built from (the robot's config; the scenario in HIL)."""

    name: str
    system_id: int
    role: str                                    # leader | follower
    model: VehicleModel
    steer_rate_limit_radps: float = 8.0
    control_rate_hz: float = 50.0
    origin: tuple[float, float, float] = ORIGIN
    # follower
    controller: str = "backstepping_nn"
    gains: Any = None                            # the chosen controller's gains (None: its defaults)
    formation: str = "thesis"
    setpoint: FormationSetpoint = FormationSetpoint.from_degrees(4.0774, 78.8199)
    follows_system_id: int = 1
    input_noise_fraction: float = 0.0            # HIL only: the thesis's network-input noise test
    memory_seed: tuple[int, ...] = (0,)
    noise_seed: tuple[int, ...] | None = None
    predictor: leader_predictor.PredictorConfig | None = None
    # leader
    trajectory: Trajectory | None = None
    leader_gains: leader_law.LeaderGains = leader_law.LeaderGains()
    # links
    leader_rate_hz: float = 20.0
    telemetry: tm.TelemetryRates = tm.TelemetryRates()
    signing_key: bytes | None = None
    params_file: Path | None = None
    start_mode: str | None = None                # None: the role's mode
    start_armed: bool = True
    failsafe: FailsafeConfig = FailsafeConfig()


def build_params(spec: RobotSpec) -> ParamRegistry:
    """Every tunable of the robot: each controller's gains (so any can be tuned before it is
    switched to), the leader law's, the formation setpoint, the controller, the followed
    system id and the leader-state rate."""
    specs: list[ParamSpec] = []
    for name, module in FORMATION_CONTROLLERS.items():
        gains = spec.gains if (name == spec.controller and spec.gains is not None) else module.Gains()
        specs += gains_params(PARAM_PREFIXES[name], gains)
    specs += gains_params(LEADER_PREFIX, spec.leader_gains)
    specs += [
        ParamSpec("FORM_SEP_M", spec.setpoint.separation_m, 0.5, 100.0, "m", "desired separation L_LFD"),
        ParamSpec("FORM_BEAR_DEG", math.degrees(spec.setpoint.bearing_rad), -180.0, 180.0, "deg",
                  "desired bearing psi_LFD, counter-clockwise from the followed robot's heading"),
        ParamSpec("FOLL_CTRL", float(CONTROLLER_NAMES.index(spec.controller)), 0, len(CONTROLLER_NAMES) - 1, "",
                  "formation controller: " + ", ".join(f"{i}={n}" for i, n in enumerate(CONTROLLER_NAMES)),
                  integer=True),
        ParamSpec("FOLL_SYSID", float(spec.follows_system_id), 1, 255, "", "system id of the robot followed",
                  integer=True),
        ParamSpec("BCAST_RATE_HZ", spec.leader_rate_hz, 0.0, 50.0, "Hz",
                  "own-state broadcast rate (FOLLOW_TARGET); 0: off (nobody follows this robot)"),
    ]
    return ParamRegistry(specs)


@dataclass
class LinkStats:
    """The followed robot's radio link as this robot sees it."""

    arrivals_us: deque = field(default_factory=lambda: deque(maxlen=100))
    received: int = 0
    rejected: int = 0               # from the followed system id but unusable

    def rate_hz(self, t_us: int, window_s: float = 2.0) -> float:
        recent = [a for a in self.arrivals_us if t_us - a <= window_s * 1e6]
        return len(recent) / window_s


class Robot:
    def __init__(self, spec: RobotSpec, ports: dict[str, Transport] | None = None,
                 tlog: TlogWriter | None = None) -> None:
        if spec.role not in ("leader", "follower"):
            raise ValueError(f"{spec.name}: role must be leader or follower, got {spec.role!r}")
        if spec.role == "leader" and spec.trajectory is None:
            raise ValueError(f"{spec.name}: a leader needs a trajectory")
        self.spec = spec
        self.name = spec.name
        self.ports = dict(ports or {})
        self.tlog = tlog
        self.params = build_params(spec)
        if spec.params_file is not None:
            self.params.load_overrides(spec.params_file)
        # one codec per port each way: framing buffers and sequence numbers are per link
        self._encoders = {name: MavCodec(spec.system_id, key=spec.signing_key) for name in self.ports}
        self._decoders = {name: MavCodec(spec.system_id, key=spec.signing_key) for name in self.ports}
        self.param_protocol = ParamProtocol(self.params, spec.system_id, persist=self._persist)
        self.schedule = tm.Schedule(spec.telemetry)
        self.events: deque[tuple[int, str]] = deque()
        self.on_event: Callable[[int, str], None] | None = None
        self.nonfinite = 0
        self.supervisor = Supervisor(spec.failsafe, spec.start_mode or spec.role)
        self.armed = spec.start_armed
        self.out_of_range = 0
        # the formation controller
        # everything tunable is taken from the parameters (the spec's values and the overrides)
        p = self.params
        self.controller = ""
        self.setpoint = FormationSetpoint.from_degrees(p.get("FORM_SEP_M"), p.get("FORM_BEAR_DEG"))
        self._gains: dict[str, Any] = {}
        self._memory: Any = None
        self._follower_params: FollowerParams | None = None
        self._noise_rng = np.random.default_rng(spec.noise_seed) if spec.noise_seed is not None else None
        self._select(CONTROLLER_NAMES[int(p.get("FOLL_CTRL"))])
        self.leader_gains = gains_from_params(p, LEADER_PREFIX, spec.leader_gains)
        self._leader_memory = leader_law.LeaderMemory()
        # the trajectory's own time: runs only while the leader mode drives, so the reference
        # starts where the robot starts (whatever the clock reads) and waits through a stop
        self._trajectory_us = 0
        self._trajectory_last_us: int | None = None
        # the followed robot
        self.follows = int(p.get("FOLL_SYSID"))
        self._predictor_config = spec.predictor or leader_predictor.PredictorConfig(spec.model.length_m)
        self.predictor = leader_predictor.PredictorState(self._predictor_config)
        self.link = LinkStats()
        self._gpi = leader_msgs.GlobalPositionTracker(spec.origin, spec.model.length_m)
        self._direct: LeaderState | None = None        # the ideal link (HIL without a radio)
        self._follow_target_seen = False
        self.followed: LeaderState | None = None       # what the controller used last tick
        # per tick
        self.own: VehicleState | None = None
        self.ground_speed_mps: float | None = None
        self.command = SAFE_STOP
        self.internals: dict[str, float] = {}
        self._applied_steer: float | None = None
        self._last_control_us: int | None = None
        self._next_broadcast_us = 0
        self._reverts: list[tuple[str, float]] = []
        self.unencodable: dict[str, int] = {}          # messages dropped: a field out of its type's range
        self.overspeed = 0                              # ticks whose drive torque the speed limit cut
        self.params.subscribe(self._on_param)

    # -- parameters ---------------------------------------------------------------------------

    def _persist(self) -> None:
        if self.spec.params_file is not None:
            self.params.save_overrides(self.spec.params_file)

    def _on_param(self, name: str, value: float) -> None:
        for controller in FORMATION_CONTROLLERS:
            prefix = PARAM_PREFIXES[controller]
            if name.startswith(prefix):
                self._gains[controller] = gains_from_params(self.params, prefix, self._gains_template(controller))
                if controller == self.controller:
                    self._follower_params = dataclasses.replace(self._follower_params, gains=self._gains[controller])
                return
        if name.startswith(LEADER_PREFIX):
            self.leader_gains = gains_from_params(self.params, LEADER_PREFIX, self.spec.leader_gains)
        elif name in ("FORM_SEP_M", "FORM_BEAR_DEG"):
            self.setpoint = FormationSetpoint.from_degrees(self.params.get("FORM_SEP_M"), self.params.get("FORM_BEAR_DEG"))
        elif name == "FOLL_CTRL":
            wanted = CONTROLLER_NAMES[int(value)]
            if wanted != self.controller and not self._select(wanted):
                self._reverts.append((name, float(CONTROLLER_NAMES.index(self.controller))))
        elif name == "FOLL_SYSID":
            self.follows = int(value)
            self.predictor = leader_predictor.PredictorState(self._predictor_config)
            self.event(f"following system {self.follows}")

    def _gains_template(self, controller: str):
        if controller == self.spec.controller and self.spec.gains is not None:
            return self.spec.gains
        return FORMATION_CONTROLLERS[controller].Gains()

    def _select(self, controller: str) -> bool:
        """Switch the formation controller (fresh memory); False if it cannot run here."""
        module = FORMATION_CONTROLLERS[controller]
        if controller not in self._gains:
            self._gains[controller] = gains_from_params(self.params, PARAM_PREFIXES[controller],
                                                        self._gains_template(controller))
        s = self.spec
        params = FollowerParams(s.model, self._gains[controller], s.formation, s.input_noise_fraction,
                                nominal_dt_s=1.0 / s.control_rate_hz)
        try:
            memory = module.init(params, s.memory_seed)
        except ValueError as exc:             # e.g. the SDRE designs and the front_point formation
            if not self.controller:
                raise
            self.event(f"{controller} refused: {exc}", MAV.MAV_SEVERITY_WARNING)
            return False
        self._follower_params, self._memory = params, memory
        if self.controller:
            self.event(f"controller {controller}")
        self.controller = controller
        return True

    # -- modes --------------------------------------------------------------------------------

    def why_not(self, mode: str) -> str | None:
        """Why ``mode`` cannot run now (None: it can)."""
        if mode == "leader" and self.spec.trajectory is None:
            return "no trajectory"
        if mode in ("leader", "follower") and self.own is None:
            return "no position estimate"
        if mode == "follower" and self._direct is None and self.predictor.last is None:
            return f"nothing heard from system {self.follows}"
        return None

    @property
    def mode(self) -> str:
        """The requested mode (what runs is ``self.supervisor.decision``)."""
        return self.supervisor.requested

    def set_mode(self, mode: str) -> str | None:
        """Request ``mode``; the reason it was refused, or None."""
        why = self.why_not(mode)
        if why is not None:
            self.event(f"mode {mode} refused: {why}", MAV.MAV_SEVERITY_WARNING)
            return why
        if mode != self.mode:
            self.event(f"mode {self.mode} -> {mode}")
        self.supervisor.request(mode)
        return None

    def event(self, text: str, severity: int = MAV.MAV_SEVERITY_INFO) -> None:
        """Logged (``on_event``: the recorder) and sent to the base station as STATUSTEXT."""
        self.events.append((severity, f"{self.name}: {text}"))
        if self.on_event is not None:
            self.on_event(severity, text)

    # -- the tick -----------------------------------------------------------------------------

    def observe(self, own: VehicleState | None, ground_speed_mps: float | None = None) -> None:
        """This robot's estimate, and a fresh GPS ground speed if there is one: the speed
        limit's second opinion, independent of the filter (which a long run of bad wheel or
        IMU data can fool)."""
        self.own = own
        self.ground_speed_mps = ground_speed_mps

    def hear_direct(self, followed: LeaderState | None) -> None:
        """The followed robot's state without a radio (HIL's ideal link)."""
        self._direct = followed

    def broadcast(self, t_us: int, unix_us: int) -> None:
        rate = self.params.get("BCAST_RATE_HZ")
        if self.own is None or rate <= 0.0 or t_us < self._next_broadcast_us:
            return
        period = int(1e6 / rate)
        self._next_broadcast_us += period                 # absolute deadlines; no burst after a stall
        if self._next_broadcast_us <= t_us:
            self._next_broadcast_us = t_us + period
        msg = leader_msgs.follow_target(LeaderState.from_vehicle(self.own), self.spec.origin, self.spec.model.d_m)
        self._send("radio", msg, unix_us)

    def receive(self, t_us: int, unix_us: int) -> None:
        for name, port in self.ports.items():
            data = port.read()
            if not data:
                continue
            decoder = self._decoders[name]
            decoder.set_time(unix_us)
            for msg in decoder.feed(data, t_us):
                if self.tlog is not None:
                    self.tlog.write(unix_us, bytes(msg.get_msgbuf()))
                self._dispatch(name, msg, t_us, unix_us)
        for name, value in self._reverts:
            self.params.set(name, value)
        self._reverts.clear()

    def _dispatch(self, port: str, msg, t_us: int, unix_us: int) -> None:
        kind = msg.get_type()
        src = msg.get_srcSystem()
        if kind in ("FOLLOW_TARGET", "GLOBAL_POSITION_INT"):
            if src == self.follows:
                state = (leader_msgs.from_follow_target(msg, self.spec.origin, self.spec.model.length_m)
                         if kind == "FOLLOW_TARGET" else self._gpi.update(msg))
                if state is None:
                    self.link.rejected += 1
                    return
                if kind == "FOLLOW_TARGET":
                    self._follow_target_seen = True
                elif self._follow_target_seen:
                    return                   # our robots send both: FOLLOW_TARGET is the one to use
                self.predictor = leader_predictor.update(self.predictor, state, t_us)
                self.link.received += 1
                self.link.arrivals_us.append(t_us)
            return
        if kind.startswith("PARAM_"):
            for reply in self.param_protocol.handle(msg):
                self._send(port, reply, unix_us)
            return
        if kind == "FILE_TRANSFER_PROTOCOL":
            reply = cmd.ftp_refusal(msg, self.spec.system_id)
            if reply is not None:
                self._send(port, reply, unix_us)
            return
        if kind in ("COMMAND_LONG", "SET_MODE"):
            self._command(port, msg, unix_us)

    def _command(self, port: str, msg, unix_us: int) -> None:
        request = cmd.decode(msg, self.spec.system_id)
        if request is None:
            if msg.get_type() == "COMMAND_LONG" and cmd.for_us(msg, self.spec.system_id):
                self._send(port, cmd.ack(msg, MAV.MAV_RESULT_UNSUPPORTED), unix_us)
            return
        result = MAV.MAV_RESULT_ACCEPTED
        if isinstance(request, cmd.Invalid):
            self.event(f"command refused: {request.why}", MAV.MAV_SEVERITY_WARNING)
            result = MAV.MAV_RESULT_DENIED
        elif isinstance(request, cmd.Arm):
            if request.arm != self.armed:
                self.armed = request.arm
                self.event("armed" if request.arm else "disarmed")
        elif isinstance(request, cmd.SetMode):
            if self.set_mode(request.mode) is not None:
                result = MAV.MAV_RESULT_DENIED
        elif isinstance(request, cmd.SetFormation):
            self.params.set("FORM_SEP_M", request.separation_m)
            self.params.set("FORM_BEAR_DEG", request.bearing_deg)
            self._persist()
            self.event(f"formation {request.separation_m:.2f} m, {request.bearing_deg:.1f} deg")
        elif isinstance(request, cmd.SelectController):
            if request.controller != self.controller:
                if self._select(request.controller):
                    self.params.set("FOLL_CTRL", float(CONTROLLER_NAMES.index(self.controller)))
                    self._persist()
                else:
                    result = MAV.MAV_RESULT_DENIED
        elif isinstance(request, cmd.RequestVersion):
            self._send(port, cmd.autopilot_version(), unix_us)
        reply = cmd.ack(msg, result)
        if reply is not None:
            self._send(port, reply, unix_us)

    def health(self, t_us: int) -> Health:
        """The health of what this robot knows by itself (truth-mode HIL: all well); the
        runtime passes the sensors' and actuators' own health instead."""
        return Health(own_ok=self.own is not None, leader_age_s=self.leader_age_s(t_us),
                      leader_distance_m=self.leader_distance_m(t_us))

    def leader_distance_m(self, t_us: int) -> float | None:
        """How far the followed robot is (its predicted position), None when unknown."""
        if self.own is None or self.spec.role != "follower":
            return None
        followed = self._followed_state(t_us)
        return None if followed is None else math.hypot(followed.x_m - self.own.x_m, followed.y_m - self.own.y_m)

    def _followed_state(self, t_us: int) -> LeaderState | None:
        """The followed robot at ``t_us``: the ideal link's state, else the predictor's."""
        if self._direct is not None:
            return self._direct
        prediction = leader_predictor.predict(self.predictor, t_us)
        return None if prediction is None else prediction.state

    def leader_age_s(self, t_us: int) -> float | None:
        if self._direct is not None:
            return 0.0
        if self.predictor.last is None:
            return None
        return leader_predictor.age_s(self.predictor, t_us)

    def control(self, t_us: int, health: Health | None = None, noise: np.ndarray | None = None) -> tuple[float, float]:
        """The guarded (drive torque N m, steering command rad) of what the supervisor lets run."""
        decision = self.supervisor.update(health or self.health(t_us))
        for text in self.supervisor.events:
            self.event(text, MAV.MAV_SEVERITY_WARNING if text.startswith("failsafe") else MAV.MAV_SEVERITY_INFO)
        self.supervisor.events.clear()
        command = DriveCommand(t_us, *SAFE_STOP)
        self.internals = {}
        self.followed = None
        running = self.armed and self.own is not None and decision.action in ("run", "predict")
        leading = running and decision.mode == "leader"
        if not leading:
            self._trajectory_last_us = None
        elif self._trajectory_last_us is not None:
            self._trajectory_us += t_us - self._trajectory_last_us
        if self.armed and decision.action == "controlled_stop" and self.own is not None:
            command = self._controlled_stop(t_us)
        elif leading:
            self._trajectory_last_us = t_us
            ref = self.spec.trajectory.reference(self._trajectory_us * 1e-6, self.spec.model.steer_tau_s)
            out = leader_law.step(self.own, ref, self.spec.model, self.leader_gains, self._leader_memory,
                                  nominal_dt_s=1.0 / self.spec.control_rate_hz)
            self._leader_memory = out.memory
            command = out.command
        elif running and decision.mode == "follower":
            followed = self._followed_state(t_us)
            self.followed = followed
            if followed is not None:
                module = FORMATION_CONTROLLERS[self.controller]
                if noise is None and self._noise_rng is not None and module.N_NOISE_INPUTS:
                    noise = self._noise_rng.standard_normal(module.N_NOISE_INPUTS)
                step = module.step(self.own, followed, self.setpoint, self._follower_params, self._memory, noise)
                command = step.command
                if step.command.is_finite():
                    self._memory = step.memory     # a non-finite step must not poison what was learned
                self.internals = dict(step.internals)
        self.command = self._guard(t_us, command)
        return self.command

    def _controlled_stop(self, t_us: int) -> DriveCommand:
        """Brake at ``stop_decel_mps2`` (proportionally below 0.5 m/s), wheels straight."""
        m = self.spec.model
        v = self.own.speed_mps
        decel = self.spec.failsafe.stop_decel_mps2 * max(-1.0, min(1.0, v / 0.5))
        return DriveCommand(t_us, -m.mass_kg * m.wheel_radius_m * decel, 0.0)

    def _guard(self, t_us: int, command: DriveCommand) -> tuple[float, float]:
        m = self.spec.model
        dt = 1.0 / self.spec.control_rate_hz if self._last_control_us is None else (t_us - self._last_control_us) * 1e-6
        tau, u = command.tau_drive_n_m, command.steer_cmd_rad
        sanity = self.spec.failsafe.command_sanity_factor
        if math.isfinite(tau) and math.isfinite(u) and (abs(tau) > sanity * m.drive_torque_limit_n_m
                                                         or abs(u) > sanity * m.steer_limit_rad):
            self.out_of_range += 1              # not saturation: a fault; the safe stop instead
            if self.out_of_range == 1 or self.out_of_range % 100 == 0:
                self.event(f"command out of range ({tau:.3g} N m, {u:.3g} rad): safe stop", MAV.MAV_SEVERITY_WARNING)
            tau, u = SAFE_STOP
        tau, u, finite = guard_command(tau, u, m.drive_torque_limit_n_m, m.steer_limit_rad, self._applied_steer, dt,
                                       self.spec.steer_rate_limit_radps)
        a_max = self.spec.failsafe.max_accel_mps2
        if math.isfinite(a_max):
            cap = m.mass_kg * m.wheel_radius_m * a_max
            tau = min(max(tau, -cap), cap)
        vmax = self.spec.failsafe.max_speed_mps
        v = None if self.own is None else self.own.speed_mps
        ground = self.ground_speed_mps
        if (v is not None and abs(v) > vmax and tau * v > 0.0) or \
                (ground is not None and ground > vmax and tau > 0.0 and (v is None or v >= 0.0)):
            # beyond the speed limit no law may push further (a follower chasing a leader far
            # ahead after a long outage; an estimate that lags the truth); braking stays allowed
            self.overspeed += 1
            if self.overspeed == 1 or self.overspeed % 500 == 0:
                seen = max(abs(v or 0.0), ground or 0.0)
                self.event(f"speed {seen:.1f} m/s above {vmax:g}: drive torque cut", MAV.MAV_SEVERITY_WARNING)
            tau = 0.0
        self.nonfinite += not finite
        self._applied_steer = u
        self._last_control_us = t_us
        return tau, u

    def start_steer(self, steer_rad: float) -> None:
        """Where the steering servo is at start (the guard's slew limit starts from it)."""
        self._applied_steer = steer_rad

    # -- to the base station ------------------------------------------------------------------

    def status(self, t_us: int) -> tm.Status:
        own, followed = self.own, self.followed
        formation = None
        if own is not None and followed is not None:
            sp = self.setpoint
            err = formation_errors(followed.x_m, followed.y_m, followed.heading_rad, own.x_m, own.y_m,
                                   own.heading_rad, sp.separation_m, sp.bearing_rad, self.spec.model.d_m,
                                   self.spec.formation)
            formation = (err.separation_m - sp.separation_m,
                         math.degrees(wrap_angle(err.bearing_rad - sp.bearing_rad)),
                         err.e1_m, err.e2_m, err.e3_rad)
        link = None
        if self.spec.role == "follower" and self._direct is None:
            stats = self._decoders.get("radio") and self._decoders["radio"].streams.get((self.follows, 1))
            lost = stats.lost if stats else 0
            got = stats.received if stats else 0
            link = (leader_predictor.age_s(self.predictor, t_us), self.link.rate_hz(t_us),
                    100.0 * lost / max(lost + got, 1))
        decision = self.supervisor.decision
        if decision.cause not in (None, "rc_override"):
            state = MAV.MAV_STATE_CRITICAL
        elif self.armed and decision.mode in ("leader", "follower"):
            state = MAV.MAV_STATE_ACTIVE
        else:
            state = MAV.MAV_STATE_STANDBY
        sensors = tm.SENSOR_GYRO | tm.SENSOR_ACCEL | tm.SENSOR_GPS | tm.SENSOR_MOTORS | tm.SENSOR_AHRS | tm.SENSOR_XY_CONTROL
        healthy = sensors if own is not None else sensors & ~(tm.SENSOR_GPS | tm.SENSOR_AHRS)
        return tm.Status(t_us, decision.mode, self.armed, state,
                         sensors, sensors, healthy, state=own, formation=formation, command=self.command,
                         internal=self.internals.get("w_norm", math.nan), leader_link=link)

    def report(self, t_us: int, unix_us: int) -> None:
        port = "gcs" if "gcs" in self.ports else "radio"
        if port not in self.ports:
            return
        due = self.schedule.due(t_us)
        if due:
            status = self.status(t_us)
            for stream in due:
                for msg in tm.messages(stream, status, self.spec.origin):
                    self._send(port, msg, unix_us)
        for msg in self.param_protocol.pending(PARAMS_PER_TICK):
            self._send(port, msg, unix_us)
        while self.events:
            severity, text = self.events.popleft()
            self._send(port, tm.statustext(text, severity), unix_us)

    def _send(self, port: str, msg, unix_us: int) -> None:
        if port not in self.ports:
            port = "radio" if "radio" in self.ports else "gcs"
            if port not in self.ports:
                return
        encoder = self._encoders[port]
        encoder.set_time(unix_us)
        try:
            frame = encoder.encode(msg)
        except (struct.error, ValueError, OverflowError, TypeError):
            # a value the message cannot carry (a position beyond int32 degE7, a NaN in an
            # integer field): that message is dropped and counted, the loop goes on
            self.unencodable[msg.get_type()] = self.unencodable.get(msg.get_type(), 0) + 1
            return
        self.ports[port].write(frame)
        if self.tlog is not None:
            self.tlog.write(unix_us, frame)

    def close(self) -> None:
        if self.tlog is not None:
            self.tlog.close()
