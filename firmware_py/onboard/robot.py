"""One robot's core: its parameters, modes, controller and command guard, and its link.

The same object runs on the robot (the runtime calls its phases from its task table) and
in HIL (the simulator calls them on its simulated clock). Per control tick:

1. ``observe(own)``: the robot's own state (the navigation filter's estimate; truth in
   truth-mode HIL), or None while it has none;
2. ``broadcast(t)``: its state to the robots that follow it, as FOLLOW_TARGET at
   ``BCAST_RATE_HZ`` on the radio port (every robot does: a follower can be followed); with the
   predictor's ``"timesync"`` timing, TIMESYNC requests to the followed robot at
   ``timesync_rate_hz`` (its clock's offset from ours maps its states' times);
3. ``receive(t)``: every port read, every message dispatched (``link.session``): the
   followed robot's state (by system id, ``FOLL_SYSID``) into the leader predictor;
   parameter requests; commands, carried out here and answered with COMMAND_ACK;
4. ``control(t, devices)``: the followed robot's terms (its state, direct or predicted; their
   age; its distance) once, with the runtime's device health to the supervisor; the drive
   command of the mode it lets run (``modes.MODES``), through the command guard;
5. ``report(t)``: telemetry due, parameter values streaming, events as STATUSTEXT.

A requested mode that lacks what it needs (``modes.Mode``: an own state; a trajectory; a
followed robot heard from) is refused. Disarmed, every mode outputs the safe stop. Every
transition is an event (STATUSTEXT).

Time: ``t_us`` is the robot's monotonic clock, ``unix_us`` its wall clock (signing
timestamps, tlogs); both are passed in, never read here.
"""

from __future__ import annotations

import collections
import dataclasses
import functools
import json
import math
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Callable

import numpy as np

from firmware_py.controllers import FORMATION_CONTROLLERS, PARAM_PREFIXES, leader as leader_law
from firmware_py.controllers.api import FollowerParams
from firmware_py.kernel import geodesy
from firmware_py.kernel.files import write_atomic
from firmware_py.controllers import geometry
from firmware_py.controllers.geometry import formation_errors, leashed_setpoint
from firmware_py.controllers import trajectories
from firmware_py.controllers.trajectories import Trajectory, TrajectorySpec
from firmware_py.controllers.vehicle import VehicleModel, predict_state
from firmware_py.drivers.radio.mavlink import MAV
from firmware_py.drivers.radio.stats import LinkStats
from firmware_py.drivers.radio.tlog import TlogWriter
from firmware_py.drivers.transport import Transport
from firmware_py.estimator import leader_predictor
from firmware_py.kernel.angles import wrap_angle
from firmware_py.kernel.messages import DriveCommand, FormationError, FormationSetpoint, GpsFix, LeaderState, VehicleState
from firmware_py.onboard import commissioning as comm
from firmware_py.onboard import robot_params
from firmware_py.onboard.params import ParamRegistry
from firmware_py.onboard.link import commands as cmd
from firmware_py.onboard.link import telemetry as tm
from firmware_py.onboard.link.mission import MissionItem, MissionProtocol
from firmware_py.onboard.link.session import LinkSession
from firmware_py.onboard.modes import MODES, DeviceHealth, FailsafeConfig, Mode, Supervisor, mode_named
from firmware_py.onboard.safety import SAFE_STOP, guard_command

PERIOD_SMOOTHING = 0.02                 # the control interval's running mean: about a second of ticks
HOLD_TORQUE_SMOOTHING = 0.01            # the torque that holds the speed: the commands' running mean, ~2 s
ORIGIN = (37.9514, -91.7713, 300.0)      # Missouri S&T, the thesis's home: the default fleet origin


VIRTUAL_RESTART_S = 1.0     # a virtual_leader heading older than this starts afresh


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
    # a command acts this long after it is computed, plus half the control period it is held
    # for: the formation law is given both robots as they will be then (0: as they are now)
    actuation_latency_s: float = 0.0
    # follower
    controller: str = "backstepping_nn"
    gains: Any = None                            # the chosen controller's gains (None: its defaults)
    formation: str = "thesis"
    setpoint: FormationSetpoint = FormationSetpoint.from_degrees(4.0774, 78.8199)
    # the farthest point from the follower the laws are asked to reach (0: no leash): a
    # follower far from its place chases the point this far on the way (``FORM_LEASH_M``)
    leash_m: float = 5.0
    follows_system_id: int = 1
    input_noise_fraction: float = 0.0            # HIL only: the thesis's network-input noise test
    memory_seed: tuple[int, ...] = (0,)
    noise_seed: tuple[int, ...] | None = None
    predictor: leader_predictor.PredictorConfig | None = None
    # leader
    trajectory: Trajectory | None = None
    route_spec: TrajectorySpec | None = None     # a mission's legs take its speed, corner radius and stop
    mission_file: Path | None = None             # where an uploaded mission is kept (None: not kept)
    leader_gains: leader_law.LeaderGains = leader_law.LeaderGains()
    # links
    leader_rate_hz: float = 20.0
    timesync_rate_hz: float = 1.0                # TIMESYNC requests to the followed robot (predictor timing "timesync")
    telemetry: tm.TelemetryRates = tm.TelemetryRates()
    telemetry_budget_bytes_per_s: float = tm.TELEMETRY_BUDGET_BYTES_PER_S
    signing_key: bytes | None = None
    params_file: Path | None = None
    start_mode: str | None = None                # None: the role's mode
    start_armed: bool = True
    failsafe: FailsafeConfig = FailsafeConfig()
    commissioning: comm.CommissioningTable = comm.CommissioningTable()

    @functools.cached_property
    def law_model(self) -> VehicleModel:
        """The body the laws work with: the vehicle, its drive torque limited to what the
        command guard lets through, so that the laws' anti-windup and saturation see the
        robot's real limit. The guard caps the acceleration at ``[failsafe] max_accel_mps2``:
        the torque that gives it against the robot's rolling resistance as its configuration
        says, which always opposes the motion (a robot on a draggier floor keeps its speed; on
        a slicker one it can reach at most that resistance / mass more)."""
        m, a_max = self.model, self.failsafe.max_accel_mps2
        rolling_n = m.rolling_resistance_n
        cap = m.wheel_radius_m * (m.mass_kg * a_max + rolling_n)
        return dataclasses.replace(m, drive_torque_limit_n_m=cap) if cap < m.drive_torque_limit_n_m else m


@dataclass(frozen=True, slots=True)
class LeaderTerms:
    """The followed robot as one control tick sees it."""

    state: LeaderState | None = None            # the ideal link's, else the predictor's
    age_s: float | None = None                  # of what was heard; None: nothing yet
    distance_m: float | None = None             # followers with an own state: to ``state``


GLOBAL_FRAMES = (MAV.MAV_FRAME_GLOBAL, MAV.MAV_FRAME_GLOBAL_RELATIVE_ALT, MAV.MAV_FRAME_GLOBAL_INT,
                 MAV.MAV_FRAME_GLOBAL_RELATIVE_ALT_INT)     # a mission waypoint's frames (its altitude unused)
# the most any field of a robot's state may be (a state beyond: no robot's, taken as none)
PLAUSIBLE = (("x_m", 1e7), ("y_m", 1e7), ("heading_rad", 1e6), ("speed_mps", 1e3), ("steer_rad", math.pi / 2),
             ("yaw_rate_radps", 1e3))


class Robot:
    def __init__(self, spec: RobotSpec, ports: dict[str, Transport] | None = None,
                 tlogs: dict[str, TlogWriter] | None = None, params: ParamRegistry | None = None) -> None:
        if spec.role not in ("leader", "follower"):
            raise ValueError(f"{spec.name}: role must be leader or follower, got {spec.role!r}")
        if spec.role == "leader" and spec.trajectory is None:
            raise ValueError(f"{spec.name}: a leader needs a trajectory")
        self.spec = spec
        self.name = spec.name
        # everything tunable is taken from the parameters (the spec's values and the overrides)
        self.params = p = params if params is not None else robot_params.load_params(spec)   # (the spec's, loaded)
        self.session = LinkSession(spec.system_id, ports or {}, p, origin=spec.origin, length_m=spec.model.length_m,
                                   lever_m=spec.model.d_m, signing_key=spec.signing_key, telemetry=spec.telemetry,
                                   telemetry_budget_bytes_per_s=spec.telemetry_budget_bytes_per_s,
                                   tlogs=tlogs, persist=self._persist)
        self.on_event: Callable[[int, str], None] | None = None
        self.nonfinite = 0
        self.nonfinite_states = 0           # own or followed states no robot can be in (non-finite, ...): used as none
        self.law_errors = 0                 # law steps that raised (a math domain error): the safe stop instead
        self.supervisor = Supervisor(spec.failsafe, spec.start_mode or spec.role)
        self.armed = spec.start_armed
        self._health = None                 # what the supervisor was last told (the pre-arm checks')
        self.out_of_range = 0
        # the formation controller
        self.controller = ""
        self.setpoint = robot_params.setpoint(p)
        self.leash_m = p.get("FORM_LEASH_M")
        self._gains: dict[str, Any] = {}
        self._memory: Any = None
        self._follower_params: FollowerParams | None = None
        self._noise_rng = np.random.default_rng(spec.noise_seed) if spec.noise_seed is not None else None
        self._select(robot_params.controller_named(p.get("FOLL_CTRL")))
        self.leader_gains = robot_params.leader_gains(p, spec)
        self._leader_memory = leader_law.LeaderMemory()
        # the trajectory's own time (``modes.Auto``): runs only while the leader mode drives
        self._trajectory_us = 0
        self._trajectory_last_us: int | None = None
        # the followed robot
        self.follows = int(p.get("FOLL_SYSID"))
        self._predictor_config = spec.predictor or leader_predictor.PredictorConfig(spec.model.length_m)
        self.predictor = leader_predictor.PredictorState(self._predictor_config)
        # the followed robot's link: leader states received (rejected: from it but unusable),
        # their rate over 2 s, at most the 100 newest counted (2 s at the 50 Hz broadcast limit)
        self.link = LinkStats(2.0, max_kept=100)
        self._direct: LeaderState | None = None        # the ideal link (HIL without a radio)
        self._leader = LeaderTerms()                   # this tick's
        self.followed: LeaderState | None = None       # what the formation controller used last tick
        # per tick
        self.own: VehicleState | None = None
        self.ground_speed_mps: float | None = None
        self.command = DriveCommand(0, *SAFE_STOP)
        self.internals: dict[str, float] = {}
        self._driving: Mode | None = None              # the mode whose update runs
        self._applied_steer: float | None = None
        self._last_control_us: int | None = None
        self._period_s = 1.0 / spec.control_rate_hz   # the control ticks' mean interval, as they come
        self._sent: collections.deque[tuple[int, float, float]] = collections.deque()   # (t_us, tau, steer) on their way
        self._hold_torque_n_m: float | None = None     # what holds the speed against the friction it does not know
        self._reverts: list[tuple[str, float]] = []
        self.overspeed = 0                              # ticks whose drive torque the speed limit cut
        # commissioning: the operator's area (radius, speed cap, who asked), the drive running,
        # and the last one's end (the runtime identifies from it)
        self._area_request: cmd.Commission | None = None
        self.program: comm.Program | None = None
        self._devices: DeviceHealth | None = None
        self.gps: GpsFix | None = None                  # the receiver's last fresh fix (GPS_RAW_INT)
        self.home: tuple[float, float, float] | None = None   # lat deg, lon deg, alt m: the first fix's, or set
        self.params.subscribe(self._on_param)
        for name in FORMATION_CONTROLLERS:             # a gain a law cannot run with is refused before it is stored
            self.params.add_rule(PARAM_PREFIXES[name],
                                 lambda param, value, name=name: self._gains_refusal(name, param, value))
        # the leader's route as a mission (``link.mission``): waypoints to fly from where AUTO next
        # runs; the route's arc lengths at each waypoint and the next to reach
        self._route: tuple[tuple[tuple[float, float], ...], tuple[int, ...]] | None = None
        self._route_pending = False
        self._route_marks: list[float] = []
        self._route_next = 0
        self.session.mission = MissionProtocol(spec.system_id, self._accept_mission, self._load_mission())

    # -- parameters ---------------------------------------------------------------------------

    def _persist(self) -> None:
        robot_params.save_params(self.params, self.spec)

    def _on_param(self, name: str, value: float) -> None:
        controller = robot_params.gains_owner(name)
        if controller is not None:
            self._gains[controller] = robot_params.controller_gains(self.params, self.spec, controller)
            if controller == self.controller:
                self._follower_params = dataclasses.replace(self._follower_params, gains=self._gains[controller])
        elif name.startswith(robot_params.LEADER_PREFIX):
            self.leader_gains = robot_params.leader_gains(self.params, self.spec)
        elif name in ("FORM_SEP_M", "FORM_BEAR_DEG"):
            self.setpoint = robot_params.setpoint(self.params)
        elif name == "FORM_LEASH_M":
            self.leash_m = value
        elif name == "FOLL_CTRL":
            wanted = robot_params.controller_named(value)
            if wanted != self.controller and not self._select(wanted):
                self._reverts.append((name, robot_params.controller_index(self.controller)))
        elif name == "FOLL_SYSID":
            self.follows = int(value)
            self.predictor = leader_predictor.PredictorState(self._predictor_config)
            self.event(f"following system {self.follows}")

    def _gains_refusal(self, controller: str, name: str, value: float) -> str | None:
        """Why ``controller``'s law cannot run with its parameter ``name`` = ``value`` (its
        ``check`` on this robot's body, on the thesis formation: whether it flies this robot's is
        the switch's to say; None: it can)."""
        gains = robot_params.controller_gains(self.params.proposed(name, value), self.spec, controller)
        try:
            FORMATION_CONTROLLERS[controller].check(FollowerParams.configured(self.spec.law_model, gains, "thesis"))
        except ValueError as exc:
            return str(exc)
        return None

    def _select(self, controller: str) -> bool:
        """Switch the formation controller (fresh memory); False if it cannot run here."""
        module = FORMATION_CONTROLLERS[controller]
        if controller not in self._gains:
            self._gains[controller] = robot_params.controller_gains(self.params, self.spec, controller)
        s = self.spec
        params = FollowerParams.configured(s.law_model, self._gains[controller], s.formation, s.input_noise_fraction,
                                           nominal_dt_s=1.0 / s.control_rate_hz)
        try:
            memory = module.init(params, s.memory_seed)
        except ValueError as exc:             # e.g. the SDRE designs and the front_point formation
            if not self.controller:
                raise
            self.event(f"{controller} refused: {exc}", MAV.MAV_SEVERITY_WARNING)
            return False
        self._follower_params, self._memory = params, memory
        self._virtual: tuple[int, float, float] | None = None  # virtual_leader: t_us, its heading, P's direction
        if self.controller:
            self.event(f"controller {controller}")
        self.controller = controller
        return True

    # -- modes and requests -------------------------------------------------------------------

    def why_not(self, mode: str) -> str | None:
        """Why ``mode`` cannot run now (None: it can): a need it declares is missing."""
        wanted = mode_named(mode)
        if wanted.needs_trajectory and self.spec.trajectory is None:
            return "no trajectory"
        if wanted.needs_estimate and self.own is None:
            return "no position estimate"
        if wanted.needs_leader and self._direct is None and self.predictor.last is None:
            return f"nothing heard from system {self.follows}"
        if wanted.needs_area:
            area = self._area(self.own) if self.own is not None else None
            if area is None:
                return "no area given"           # MAV_CMD_USER_3 radius, speed; or [commissioning]
            why = area.check(self.spec.model.length_m)
            if why is not None:
                return why
            if not self.armed:
                return "disarmed"                   # the drive's phases run on its clock from the start
            if abs(self.own.speed_mps) > 0.2:
                return f"moving {self.own.speed_mps:.1f} m/s"          # it starts from a stand
        return None

    def _area(self, own: VehicleState) -> comm.Area | None:
        """The area commissioning may use, around ``own``: the operator's, else the config's."""
        c, asked = self.spec.commissioning, self._area_request
        radius = asked.radius_m if asked is not None and asked.radius_m > 0.0 else c.radius_m
        speed = asked.speed_mps if asked is not None and asked.speed_mps > 0.0 else c.speed_mps
        if not (radius > 0.0 and speed > 0.0):
            return None
        return comm.Area(own.x_m, own.y_m, own.heading_rad, radius, speed)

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
        self.supervisor.request(mode)         # (the supervisor announces the change when it runs: one event)
        return None

    def request(self, request: cmd.Request) -> int:
        """Carry out an operator's request (from the link); the MAV_RESULT to answer."""
        if isinstance(request, cmd.Invalid):
            self.event(f"command refused: {request.why}", MAV.MAV_SEVERITY_WARNING)
            return MAV.MAV_RESULT_DENIED
        if isinstance(request, cmd.SetHome):
            if request.current:
                if self.gps is None:
                    self.event("command refused: set home: no GPS fix", MAV.MAV_SEVERITY_WARNING)
                    return MAV.MAV_RESULT_FAILED
                self._set_home((self.gps.lat_deg, self.gps.lon_deg, self.gps.alt_m))
            else:
                self._set_home((request.lat_deg, request.lon_deg, request.alt_m))
            self.session.home_changed = None          # the link answers with it
            return MAV.MAV_RESULT_ACCEPTED
        if isinstance(request, cmd.Arm):
            if request.arm and not self.armed and self.params.get("ARMING_CHECK") >= 1:
                why = self.supervisor.prearm(self._health)
                if why is not None:
                    self.event(f"PreArm: {why}", MAV.MAV_SEVERITY_WARNING)
                    return MAV.MAV_RESULT_DENIED
            if request.arm != self.armed:
                self.armed = request.arm
                self.event("armed" if request.arm else "disarmed")
        elif isinstance(request, cmd.SetMode):
            if self.set_mode(request.mode) is not None:
                return MAV.MAV_RESULT_DENIED
        elif isinstance(request, cmd.Commission):
            before = self._area_request
            self._area_request = request
            if self.set_mode("commission") is not None:
                self._area_request = before
                return MAV.MAV_RESULT_DENIED
        elif isinstance(request, cmd.SetFormation):
            self.params.set("FORM_SEP_M", request.separation_m)
            self.params.set("FORM_BEAR_DEG", request.bearing_deg)
            self._persist()
            self.event(f"formation {request.separation_m:.2f} m, {request.bearing_deg:.1f} deg")
        elif isinstance(request, cmd.SelectController):
            if request.controller != self.controller:
                if not self._select(request.controller):
                    return MAV.MAV_RESULT_DENIED
                self.params.set("FOLL_CTRL", robot_params.controller_index(self.controller))
                self._persist()
        return MAV.MAV_RESULT_ACCEPTED

    def event(self, text: str, severity: int = MAV.MAV_SEVERITY_INFO) -> None:
        """Logged (``on_event``: the recorder) and sent to the base station as STATUSTEXT."""
        self.session.events.append((severity, f"{self.name}: {text}"))
        if self.on_event is not None:
            self.on_event(severity, text)

    # -- the followed robot -------------------------------------------------------------------

    def gps_fix(self, fix: GpsFix) -> None:
        """A fresh fix of the robot's receiver: reported as GPS_RAW_INT; the first one sets the
        home (as a Rover's first 3D fix does)."""
        self.gps = fix
        if self.home is None and all(math.isfinite(v) for v in (fix.lat_deg, fix.lon_deg, fix.alt_m)):
            self._set_home((fix.lat_deg, fix.lon_deg, fix.alt_m))

    def _set_home(self, home: tuple[float, float, float]) -> None:
        self.home = home
        self.session.home_changed = home
        self.event(f"home {home[0]:.7f} {home[1]:.7f}")

    # -- the leader's route as a mission ---------------------------------------------------------

    def _accept_mission(self, items: tuple[MissionItem, ...], persist: bool = True) -> int:
        """A mission uploaded (or loaded at start): the leader flies its waypoints from where it
        stands when AUTO next runs (at once when it runs now). Item 0 is the home (as on a
        Rover) and is kept, not flown; every other item must be a NAV_WAYPOINT in a global
        frame. The MAV_MISSION_RESULT; a refusal says why as a STATUSTEXT."""
        def refuse(result: int, why: str) -> int:
            self.event(f"mission refused: {why}", MAV.MAV_SEVERITY_WARNING)
            return result
        if self.spec.role != "leader":
            return refuse(MAV.MAV_MISSION_DENIED, "a follower flies its formation")
        points, seqs = [], []
        for item in items[1:]:
            if item.command != MAV.MAV_CMD_NAV_WAYPOINT:
                return refuse(MAV.MAV_MISSION_UNSUPPORTED, f"item {item.seq}: command {item.command}")
            if item.frame not in GLOBAL_FRAMES:
                return refuse(MAV.MAV_MISSION_UNSUPPORTED_FRAME, f"item {item.seq}: frame {item.frame}")
            e, n, _ = geodesy.geodetic2enu(item.x * 1e-7, item.y * 1e-7, 0.0, *self.spec.origin)
            points.append((float(e), float(n)))
            seqs.append(item.seq)
        route = self.spec.route_spec or TrajectorySpec()
        # the legs that can be checked now: from where the robot stands, or (no estimate yet, as
        # at start) from the first waypoint; the first leg is checked again when it is flown
        x0, y0 = (self.own.x_m, self.own.y_m) if self.own is not None else points[0] if points else (0.0, 0.0)
        legs = points if self.own is not None else points[1:]
        if legs:
            try:
                trajectories.waypoint_pieces(x0, y0, legs, route.radius_m)
            except ValueError as exc:
                return refuse(MAV.MAV_MISSION_INVALID, str(exc))
        if persist and self.spec.mission_file is not None:
            try:
                write_atomic(self.spec.mission_file, json.dumps([i.as_dict() for i in items]) + "\n")
            except OSError as exc:
                self.event(f"mission not saved: {exc.strerror or exc}", MAV.MAV_SEVERITY_WARNING)
        self._route = (tuple(points), tuple(seqs)) if points else None
        self._route_pending = bool(points)
        self._route_marks, self._route_next = [], 0
        if not points and self._configured_trajectory is not None:       # cleared: the configured route again
            self.spec = dataclasses.replace(self.spec, trajectory=self._configured_trajectory)
            self._trajectory_us = 0
        self.event(f"mission: {len(points)} waypoints" if points else "mission cleared")
        return MAV.MAV_MISSION_ACCEPTED

    def _load_mission(self) -> tuple[MissionItem, ...]:
        """The mission kept from an earlier upload (none: ()); a file that cannot be read is an
        event, not a failed start."""
        self._configured_trajectory = self.spec.trajectory
        path = self.spec.mission_file
        if path is None or not path.is_file():
            return ()
        try:
            items = tuple(MissionItem.from_dict(d) for d in json.loads(path.read_text()))
        except (OSError, ValueError, KeyError, TypeError) as exc:
            self.event(f"mission {path} not loaded: {exc}", MAV.MAV_SEVERITY_WARNING)
            return ()
        return items if self._accept_mission(items, persist=False) == MAV.MAV_MISSION_ACCEPTED else ()

    def _fly_route(self) -> None:
        """The pending route from where the robot stands: its rear axle, along the first leg."""
        points, _ = self._route
        route = self.spec.route_spec or TrajectorySpec()
        own, d = self.own, 0.5 * self.spec.model.length_m
        rx, ry = own.x_m - d * math.cos(own.heading_rad), own.y_m - d * math.sin(own.heading_rad)
        try:
            traj = trajectories.build("waypoints", rx, ry, own.heading_rad, route.speed_mps, route.radius_m,
                                      waypoints=points, stop_decel_mps2=route.stop_decel_mps2)
            _, _, marks = trajectories.waypoint_pieces(rx, ry, points, route.radius_m)
        except ValueError as exc:
            self.event(f"mission not flown: {exc}", MAV.MAV_SEVERITY_WARNING)
            self._route, self._route_pending = None, False
            return
        self.spec = dataclasses.replace(self.spec, trajectory=traj)
        self._trajectory_us, self._route_marks, self._route_next, self._route_pending = 0, marks, 0, False

    def mission_current(self) -> tuple[int, int] | None:
        """(the seq of the waypoint flown to, the mission's item count) for MISSION_CURRENT."""
        if self._route is None:
            return None
        seqs = self._route[1]
        return seqs[min(self._route_next, len(seqs) - 1)], len(self.session.mission.items)

    def hear_direct(self, followed: LeaderState | None) -> None:
        """The followed robot's state without a radio (HIL's ideal link)."""
        self._direct = self._plausible(followed)

    def leader_heard(self, state: LeaderState, t_us: int) -> None:
        """The followed robot's state from the link, arrived at ``t_us``: to the predictor."""
        self.predictor = leader_predictor.update(self.predictor, state, t_us)
        self.link.record(t_us)

    def leader_unusable(self) -> None:
        """A state from the followed system that could not be used."""
        self.link.rejected += 1

    def _leader_terms(self, t_us: int) -> LeaderTerms:
        """The followed robot at ``t_us``: its state (the ideal link's, else the predictor's),
        the age of what was heard of it, its distance."""
        if self._direct is not None:
            state, age = self._direct, 0.0
        else:
            if self._predictor_config.timing == "timesync":
                self.predictor = leader_predictor.with_sync_offset(self.predictor, self.session.peer_offset_us(t_us))
            prediction = leader_predictor.predict(self.predictor, t_us)
            state = None if prediction is None else prediction.state
            age = None if self.predictor.last is None else leader_predictor.age_s(self.predictor, t_us)
        distance = None
        if state is not None and self.own is not None and self.spec.role == "follower":
            distance = math.hypot(state.x_m - self.own.x_m, state.y_m - self.own.y_m)
        return LeaderTerms(state, age, distance)

    # -- the tick -----------------------------------------------------------------------------

    def observe(self, own: VehicleState | None, ground_speed_mps: float | None = None) -> None:
        """This robot's estimate, and a fresh GPS ground speed if there is one: the speed
        limit's second opinion, independent of the filter (which a long run of bad wheel or
        IMU data can fool). A state no robot can be in (``PLAUSIBLE``) is counted and taken as none."""
        self.own = self._plausible(own)
        self.ground_speed_mps = ground_speed_mps if ground_speed_mps is None or math.isfinite(ground_speed_mps) else None

    def _plausible(self, state: VehicleState | None) -> VehicleState | None:
        if state is None or all(abs(getattr(state, key)) <= bound for key, bound in PLAUSIBLE):   # (NaN fails too)
            return state
        self.nonfinite_states += 1
        return None

    def broadcast(self, t_us: int, unix_us: int) -> None:
        self.session.broadcast(t_us, unix_us, self.own, self.params.get("BCAST_RATE_HZ"))
        if self._predictor_config.timing == "timesync" and self.follows != self.spec.system_id:
            self.session.sync(t_us, unix_us, self.follows, self.spec.timesync_rate_hz)

    def receive(self, t_us: int, unix_us: int) -> None:
        self.session.receive(t_us, unix_us, self)
        for name, value in self._reverts:
            self.params.set(name, value)
        self._reverts.clear()

    def control(self, t_us: int, devices: DeviceHealth | None = None) -> DriveCommand:
        """The guarded drive command of what the supervisor lets run. ``devices``: the
        runtime's health of its devices and estimate (None: all well, the own state as
        observed: truth-mode HIL); the followed robot's terms are this robot's own."""
        self._devices = devices
        if self._last_control_us is not None:
            nominal = 1.0 / self.spec.control_rate_hz
            interval = min(max((t_us - self._last_control_us) * 1e-6, 0.0), 2.5 * nominal)   # a stall is not the rate
            self._period_s += PERIOD_SMOOTHING * (interval - self._period_s)
        self._leader = leader = self._leader_terms(t_us)
        if devices is None:
            devices = DeviceHealth(own_ok=self.own is not None)
        self._health = devices.with_leader(leader.age_s, leader.distance_m)
        decision = self.supervisor.update(self._health)
        for text in self.supervisor.events:
            self.event(text, MAV.MAV_SEVERITY_WARNING if text.startswith("failsafe") else MAV.MAV_SEVERITY_INFO)
        self.supervisor.events.clear()
        self.internals = {}
        self.followed = None
        mode = MODES[decision.mode]
        driving = mode.drives and self.armed and self.own is not None and decision.action in ("run", "predict")
        self._drive(mode if driving else None, t_us)
        if self.armed and decision.action == "controlled_stop" and self.own is not None:
            command = self._controlled_stop(t_us)
        elif driving:
            command = mode.update(self, t_us)
        else:
            command = DriveCommand(t_us, *SAFE_STOP)
        self.command = self._guard(t_us, command)
        return self.command

    def _drive(self, mode: Mode | None, t_us: int) -> None:
        """``mode`` drives from ``t_us`` (None: none does): the one that did exits, it enters."""
        if mode is self._driving:
            return
        if self._driving is not None:
            self._driving.exit(self)
        if mode is not None:
            mode.enter(self, t_us)
        self._driving = mode

    # the modes' laws (``modes.Vehicle``)

    def resume_trajectory(self, t_us: int) -> None:
        self._trajectory_last_us = t_us

    def pause_trajectory(self) -> None:
        self._trajectory_last_us = None

    def track_trajectory(self, t_us: int) -> DriveCommand:
        if self._route_pending and self.own is not None:
            self._fly_route()
        self._trajectory_us += t_us - self._trajectory_last_us
        self._trajectory_last_us = t_us
        ref = self.spec.trajectory.reference(self._trajectory_us * 1e-6, self.spec.model.steer_tau_s)
        if self._route is not None and not self._route_pending:
            s_m = self.spec.trajectory.profile.at(self._trajectory_us * 1e-6)[0]
            while self._route_next < len(self._route_marks) and s_m >= self._route_marks[self._route_next] - 1e-6:
                self.session.outbox.append(MAV.MAVLink_mission_item_reached_message(self._route[1][self._route_next]))
                self._route_next += 1
        out = leader_law.step(self.own, ref, self.spec.law_model, self.leader_gains, self._leader_memory,
                              nominal_dt_s=1.0 / self.spec.control_rate_hz)
        self._leader_memory = out.memory
        return out.command

    def start_commissioning(self, t_us: int) -> None:
        area = self._area(self.own)
        self.program = comm.Program(area, self.spec.model, self.spec.commissioning, t_us)
        p = self.program.plan
        self.event(f"commissioning in {area.radius_m:g} m, cruise {p.cruise_mps:.1f} m/s "
                   f"(cap {area.speed_mps:g})")

    def commission(self, t_us: int) -> DriveCommand:
        program = self.program
        phase = program.phase
        asked = self._area_request
        if asked is not None and asked.requester:
            heard = self.session.heartbeat_us.get(asked.requester)
            if heard is None or (t_us - heard) * 1e-6 > self.spec.commissioning.link_timeout_s:
                program.abort(f"system {asked.requester} unheard for {self.spec.commissioning.link_timeout_s:g} s",
                              t_us)
        d = self._devices
        if d is not None and not program.finished:
            if d.gps_age_s > comm.GPS_STALE_S:
                program.abort(f"no GPS fix for {d.gps_age_s:.1f} s", t_us)
            elif d.imu_age_s > comm.IMU_STALE_S:
                program.abort(f"no IMU sample for {d.imu_age_s:.2f} s", t_us)
        command = program.step(t_us, self.own)
        if program.phase != phase:
            if program.phase == "aborted":
                self.event(f"commissioning aborted: {program.reason}", MAV.MAV_SEVERITY_WARNING)
            else:
                self.event(f"commissioning: {program.phase}")
        if program.phase == "aborted" and abs(self.own.speed_mps) < 0.05 or program.phase == "done":
            self.supervisor.request("stop")        # at a stand: the operator decides what next
        return command

    def stop_commissioning(self) -> None:
        program = self.program
        if program is not None and not program.finished:
            cause = self.supervisor.decision.cause
            program.abort(f"stopped ({cause or 'mode ' + self.supervisor.decision.mode})", self._last_control_us or 0)
            self.event(f"commissioning aborted: {program.reason}", MAV.MAV_SEVERITY_WARNING)
        self._area_request = None

    def lead_s(self) -> float:
        """How far ahead of now this tick's command acts: the actuation latency plus half the
        interval it is held for (the control ticks' mean interval, measured as they come);
        0 when ``actuation_latency_s`` is 0."""
        latency = self.spec.actuation_latency_s
        return latency + 0.5 * self._period_s if latency > 0.0 else 0.0

    def _acting(self, t_us: int) -> tuple[VehicleState | None, VehicleState | None]:
        """Both robots as they will be when this tick's command acts (``lead_s``): this one
        carried forward on its kinematics toward the steering it was last commanded, the
        followed one predicted to the same instant."""
        own, followed = self.own, self._leader.state
        lead = self.lead_s()
        if lead == 0.0 or own is None or followed is None:
            return own, followed
        m = self.spec.model
        own = predict_state(own, lead, self._in_flight(t_us, lead), m)
        if self._direct is not None:
            p = predict_state(followed, lead, followed.steer_rad, m)
            followed = LeaderState(p.t_us, p.x_m, p.y_m, p.heading_rad, p.speed_mps, p.steer_rad, p.yaw_rate_radps)
        else:
            prediction = leader_predictor.predict(self.predictor, t_us + int(round(lead * 1e6)))
            if prediction is not None:
                followed = prediction.state
        return own, followed

    def _in_flight(self, t_us: int, lead_s: float) -> tuple[tuple[float, float, float], ...]:
        """What the wheels see from now to ``lead_s`` ahead: the commands sent in the last
        ``actuation_latency_s``, each acting that much after it was sent, as ``(duration_s,
        steer_rad, accel_mps2)``; from when this tick's command acts, the newest steering held
        and no acceleration (what this tick's torque does is the law's to decide). The
        acceleration is the torque's departure from the one that holds the speed (the friction
        is not known: that torque is the commands' running mean)."""
        latency_us = int(round(self.spec.actuation_latency_s * 1e6))
        sent = self._sent
        self._forget_done(t_us, latency_us)
        if not sent:
            return ((lead_s, self.own.steer_rad, 0.0),)
        m = self.spec.model
        hold, per_n_m = self._hold_torque_n_m or 0.0, 1.0 / (m.mass_kg * m.wheel_radius_m)
        acts_us, end_us = t_us + latency_us, t_us + int(round(lead_s * 1e6))
        schedule, at_us = [], t_us
        for k, (sent_us, tau, steer) in enumerate(sent):
            until_us = min(sent[k + 1][0] + latency_us, acts_us) if k + 1 < len(sent) else acts_us
            if until_us > at_us:
                schedule.append(((until_us - at_us) * 1e-6, steer, (tau - hold) * per_n_m))
                at_us = until_us
        if end_us > at_us:
            schedule.append(((end_us - at_us) * 1e-6, sent[-1][2], 0.0))
        return tuple(schedule)

    def _forget_done(self, t_us: int, latency_us: int) -> None:
        """Drop the commands sent that no longer act: each is done once the next one acts."""
        sent = self._sent
        while len(sent) > 1 and sent[1][0] <= t_us - latency_us:
            sent.popleft()

    def hold_formation(self, t_us: int) -> DriveCommand:
        own, followed = self._acting(t_us)
        self.followed = followed
        if followed is None:
            return DriveCommand(t_us, *SAFE_STOP)
        module = FORMATION_CONTROLLERS[self.controller]
        noise = None
        if self._noise_rng is not None and module.N_NOISE_INPUTS:
            noise = self._noise_rng.standard_normal(module.N_NOISE_INPUTS)
        setpoint, leash = self.setpoint, self.leash_m
        if leash > 0.0:
            setpoint = FormationSetpoint(*leashed_setpoint(
                followed.x_m, followed.y_m, followed.heading_rad, own.x_m, own.y_m, own.heading_rad,
                setpoint.separation_m, setpoint.bearing_rad, self.spec.model.d_m, leash))
        if self.spec.formation == "virtual_leader":
            followed, setpoint = self._virtual_leader(t_us, followed, setpoint)
        try:
            step = module.step(own, followed, setpoint, self._follower_params, self._memory, noise)
        except ValueError as exc:             # a math domain error, a singular solve: never the loop's end
            self.law_errors += 1
            if self.law_errors == 1 or self.law_errors % 100 == 0:
                self.event(f"{self.controller} failed ({exc}): safe stop", MAV.MAV_SEVERITY_WARNING)
            return DriveCommand(t_us, *SAFE_STOP)
        if step.command.is_finite():
            self._memory = step.memory     # a non-finite step must not poison what was learned
        self.internals = dict(step.internals)
        return step.command

    def _virtual_leader(self, t_us: int, followed: LeaderState,
                        setpoint: FormationSetpoint) -> tuple[LeaderState, FormationSetpoint]:
        """The virtual car at this follower's place (``geometry.virtual_leader``) and the
        setpoint that follows it. Its heading is carried from tick to tick; it starts, and
        restarts after a tick more than ``VIRTUAL_RESTART_S`` late, at the steady heading."""
        m = self.spec.model
        args = (followed.x_m, followed.y_m, followed.heading_rad, followed.speed_mps, followed.yaw_rate_radps,
                setpoint.separation_m, setpoint.bearing_rad, m.d_m)
        last = self._virtual
        if last is None or not 0 <= t_us - last[0] <= VIRTUAL_RESTART_S * 1e6:
            heading, beta = geometry.virtual_heading_at_rest(*args)
        else:
            heading, beta = geometry.virtual_heading_step(last[1], last[2], *args, (t_us - last[0]) * 1e-6)
        self._virtual = (t_us, heading, beta)
        x, y, th, v, steer, w = geometry.virtual_leader(heading, *args)
        return LeaderState(followed.t_us, x, y, th, v, steer, w), FormationSetpoint(m.length_m, 0.0)

    def _controlled_stop(self, t_us: int) -> DriveCommand:
        """Brake at ``stop_decel_mps2`` (proportionally below 0.5 m/s), wheels straight."""
        m = self.spec.model
        v = self.own.speed_mps
        decel = self.spec.failsafe.stop_decel_mps2 * max(-1.0, min(1.0, v / 0.5))
        return DriveCommand(t_us, -m.mass_kg * m.wheel_radius_m * decel, 0.0)

    def _guard(self, t_us: int, command: DriveCommand) -> DriveCommand:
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
        tau, u, finite = guard_command(tau, u, self.spec.law_model.drive_torque_limit_n_m, m.steer_limit_rad,
                                       self._applied_steer, dt, self.spec.steer_rate_limit_radps)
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
        if self.spec.actuation_latency_s > 0.0:
            self._sent.append((t_us, tau, u))
            # pruned here too: a robot whose law never predicts (the leader) must not keep them all
            self._forget_done(t_us, int(round(self.spec.actuation_latency_s * 1e6)))
            hold = self._hold_torque_n_m
            self._hold_torque_n_m = tau if hold is None else hold + HOLD_TORQUE_SMOOTHING * (tau - hold)
        self._last_control_us = t_us
        return DriveCommand(t_us, tau, u)

    def actuators_identified(self, latency_s: float, steer_tau_s: float, note: str = "") -> bool:
        """The steering's latency and servo time constant as measured (``estimator.actuator_id``)
        in place of the configured ones: the laws, the prediction to when a command acts and
        the guard's record of commands in flight use them from the next tick. False (nothing
        changed, an event says why) when the controller cannot run with that servo."""
        spec = dataclasses.replace(self.spec, model=dataclasses.replace(self.spec.model, steer_tau_s=steer_tau_s),
                                   actuation_latency_s=latency_s)
        params = None
        if self.controller:
            params = dataclasses.replace(self._follower_params, model=spec.law_model)
            try:
                FORMATION_CONTROLLERS[self.controller].check(params)
            except ValueError as exc:
                self.event(f"identified servo not used: {exc}", MAV.MAV_SEVERITY_WARNING)
                return False
        self.spec = spec
        if params is not None:
            self._follower_params = params
        self.event(f"actuators identified: latency {1000 * latency_s:.0f} ms, servo tau {steer_tau_s:.3f} s{note}")
        return True

    # -- to the base station ------------------------------------------------------------------

    def formation_error(self, t_us: int) -> FormationError | None:
        """This tick's formation error from the own estimate and the followed robot's state the
        law used (None when it did not run: no follower mode driving, or a state missing)."""
        own, followed = self.own, self.followed
        if own is None or followed is None:
            return None
        sp = self.setpoint
        err = formation_errors(followed.x_m, followed.y_m, followed.heading_rad, own.x_m, own.y_m,
                               own.heading_rad, sp.separation_m, sp.bearing_rad, self.spec.model.d_m,
                               self.spec.formation)
        return FormationError(t_us, err.separation_m - sp.separation_m,
                              math.degrees(wrap_angle(err.bearing_rad - sp.bearing_rad)), err.e1_m, err.e2_m, err.e3_rad)

    def status(self, t_us: int) -> tm.Status:
        own = self.own
        e = self.formation_error(t_us)
        formation = None if e is None else (e.separation_error_m, e.bearing_error_deg, e.e1_m, e.e2_m, e.e3_rad)
        link = None
        if self.spec.role == "follower" and self._direct is None:
            stats = self.session.stream("radio", self.follows)
            lost = stats.lost if stats else 0
            got = stats.received if stats else 0
            link = (leader_predictor.age_s(self.predictor, t_us), self.link.rate_hz(t_us),
                    100.0 * lost / max(lost + got, 1))
        decision = self.supervisor.decision
        if decision.cause not in (None, "rc_override"):
            state = MAV.MAV_STATE_CRITICAL
        elif self.armed and MODES[decision.mode].drives:
            state = MAV.MAV_STATE_ACTIVE
        else:
            state = MAV.MAV_STATE_STANDBY
        sensors, healthy = self._sensor_bits()
        gps_ok = self.gps is not None and self._devices is not None and \
            self._devices.gps_age_s <= self.spec.failsafe.gps_timeout_s
        return tm.Status(t_us, decision.mode, self.armed, state,
                         sensors, sensors, healthy, state=own, formation=formation, command=self.command,
                         internal=self.internals.get("w_norm", math.nan), leader_link=link, gps=self.gps,
                         gps_ok=gps_ok, mission=self.mission_current())

    def _sensor_bits(self) -> tuple[int, int]:
        """SYS_STATUS's present (= enabled) and healthy bits: each device as the supervisor was
        last told of it; no fence (healthy, never breached); the pre-arm checks (with
        ARMING_CHECK) healthy when arming would be accepted."""
        fs, d = self.spec.failsafe, self._devices
        sensors = tm.SENSOR_GYRO | tm.SENSOR_ACCEL | tm.SENSOR_GPS | tm.SENSOR_MOTORS | tm.SENSOR_AHRS | tm.SENSOR_XY_CONTROL
        healthy = tm.SENSOR_GEOFENCE
        if d is None or d.imu_age_s <= fs.imu_timeout_s:
            healthy |= tm.SENSOR_GYRO | tm.SENSOR_ACCEL
        if d is None or d.gps_age_s <= fs.gps_timeout_s:
            healthy |= tm.SENSOR_GPS
        if d is None or d.actuator_ok:
            healthy |= tm.SENSOR_MOTORS
        if self.own is not None:
            healthy |= tm.SENSOR_AHRS | tm.SENSOR_XY_CONTROL
        if self.params.get("ARMING_CHECK") >= 1:
            sensors |= tm.SENSOR_PREARM
            if self.supervisor.prearm(self._health) is None:
                healthy |= tm.SENSOR_PREARM
        return sensors, healthy

    def report(self, t_us: int, unix_us: int) -> None:
        self.session.report(t_us, unix_us, self.status)

    def close(self) -> None:
        self.session.close()
