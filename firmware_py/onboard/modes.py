"""Modes and failsafes: the modes declared once, and an explicit state machine, pure
(health in, decision out).

The modes (``MODES``) are numbered as ArduPilot Rover numbers its own (``custom_mode``), so
MAVProxy and QGroundControl show and set them by Rover's name; as Rover's mode classes, each
declares what it needs and what it does when it starts driving (``enter``), on every tick it
drives (``update``) and when it stops (``exit``), through the robot core (``Vehicle``):

| mode | Rover | needs | drives |
|---|---|---|---|
| stop | HOLD (4) | nothing | no: neutral outputs |
| manual | MANUAL (0) | nothing | no: neutral outputs (the MNAV's R/C pass-through drives the servos) |
| leader | AUTO (10) | an own state, a trajectory | the leader law on the trajectory, whose time runs only while the mode drives (enter resumes it, exit pauses it) |
| follower | FOLLOW (6) | an own state, a followed robot heard from | the formation controller on the followed robot's state; the leader failsafes apply |
| commission | COMMISSION (30, ours) | an own state, a declared area | the commissioning drive (``firmware_py.onboard.commissioning``) in the area; back to stop when it ends |

A mode drives while the supervisor lets it run (``run`` or ``predict``), the robot is armed
and has an own state; otherwise the outputs are neutral (or the controlled stop).

The operator (base station, or the config at start) *requests* a mode; a request the robot
cannot meet (a need missing) is refused. What *runs* is decided every control tick from the
robot's health:

| cause | when | action | resume when it clears |
|---|---|---|---|
| ``rc_override`` | the MNAV's R/C manual switch is on | manual, at once (the MNAV drives the servos) | the requested mode, at once |
| ``imu`` | no IMU sample for ``imu_timeout_s`` | stop (neutral outputs) | ``resume_imu`` (default off) |
| ``actuator`` | the PWM controller's link is down | stop | ``resume_actuator`` (off) |
| ``estimator`` | no estimate, or its position or heading unhealthy (modes that need an own state) | stop | ``resume_estimator`` (off) |
| ``gps`` | no fix for ``gps_timeout_s``: dead reckoning; once the filter's position is no longer healthy (its dead-reckoning bound) | run on, then stop | ``resume_gps`` (off) |
| ``leader`` (modes that need a leader) | the followed robot's state older than ``leader_stale_s``: predict; older than ``leader_timeout_s``: | predict, then controlled stop (decelerate at ``stop_decel_mps2``, wheels straight) | ``resume_leader`` (on) |
| ``leader_far`` (modes that need a leader) | the followed robot heard, but farther than ``rejoin_distance_m`` (after a long outage) | controlled stop | when it is within the distance again |

A cause that clears without resume leaves the robot stopped with the request set to stop:
the operator decides. Before a requested mode has run at all (start-up: no estimate yet, no
leader heard yet) its causes only hold it; they latch once it has run. Every transition is an event (the runtime sends it as STATUSTEXT and
records it); the heartbeat shows the running mode, and MAV_STATE_CRITICAL while a cause holds.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import ClassVar, Protocol

from firmware_py.kernel.messages import DriveCommand
from firmware_py.kernel.tables import Rule, positive, ranged
from firmware_py.onboard.safety import SAFE_STOP


class Vehicle(Protocol):
    """What the modes drive through: the robot core's laws (``firmware_py.onboard.robot.Robot``)."""

    def resume_trajectory(self, t_us: int) -> None:
        """The trajectory's time runs again from ``t_us``."""

    def pause_trajectory(self) -> None:
        """The trajectory's time stops (the reference waits where it is)."""

    def track_trajectory(self, t_us: int) -> DriveCommand:
        """The leader law's command on the trajectory."""

    def hold_formation(self, t_us: int) -> DriveCommand:
        """The formation controller's command on the followed robot's state."""

    def start_commissioning(self, t_us: int) -> None:
        """The commissioning drive starts from where the robot stands, in the declared area."""

    def commission(self, t_us: int) -> DriveCommand:
        """The commissioning drive's command."""

    def stop_commissioning(self) -> None:
        """The drive stops before its end (a failsafe, another mode): it is aborted."""


class Mode:
    """A mode the operator can request: its name and Rover's number and name, what it needs,
    and what it does (see the module docstring). Stateless: the state is the vehicle's."""

    __slots__ = ()
    name: str
    rover_number: int
    rover_name: str
    drives = False               # its update computes the outputs (else they are neutral)
    needs_estimate = False       # an own state: refused without one; an unhealthy estimate is a failsafe
    needs_trajectory = False     # refused without a trajectory
    needs_leader = False         # refused before the followed robot is heard; the leader failsafes apply
    needs_area = False           # refused without a declared area (commissioning)

    def enter(self, vehicle: Vehicle, t_us: int) -> None:
        """It starts driving at ``t_us``."""

    def update(self, vehicle: Vehicle, t_us: int) -> DriveCommand:
        """The drive command of a tick it drives."""
        return DriveCommand(t_us, *SAFE_STOP)

    def exit(self, vehicle: Vehicle) -> None:
        """It stops driving."""

    def __repr__(self) -> str:
        return f"{type(self).__name__}({self.name!r})"


class Hold(Mode):
    """Neutral outputs: no drive torque, wheels straight."""

    __slots__ = ()
    name, rover_number, rover_name = "stop", 4, "HOLD"


class Manual(Mode):
    """The MNAV's R/C pass-through drives the servos; the runtime commands neutral."""

    __slots__ = ()
    name, rover_number, rover_name = "manual", 0, "MANUAL"


class Auto(Mode):
    """The leader: the leader law tracks the trajectory. The trajectory's time runs only while
    the mode drives, so the reference starts where the robot starts (whatever the clock
    reads) and waits through a stop."""

    __slots__ = ()
    name, rover_number, rover_name = "leader", 10, "AUTO"
    drives = needs_estimate = needs_trajectory = True

    def enter(self, vehicle: Vehicle, t_us: int) -> None:
        vehicle.resume_trajectory(t_us)

    def update(self, vehicle: Vehicle, t_us: int) -> DriveCommand:
        return vehicle.track_trajectory(t_us)

    def exit(self, vehicle: Vehicle) -> None:
        vehicle.pause_trajectory()


class Follow(Mode):
    """The follower: the formation controller on the followed robot's state (heard, or
    predicted through an outage)."""

    __slots__ = ()
    name, rover_number, rover_name = "follower", 6, "FOLLOW"
    drives = needs_estimate = needs_leader = True

    def update(self, vehicle: Vehicle, t_us: int) -> DriveCommand:
        return vehicle.hold_formation(t_us)


class Commission(Mode):
    """Commissioning: the robot drives its designed manoeuvres in the operator's area and
    identifies what it is (``firmware_py.onboard.commissioning``). Rover has no such mode: its
    number is ours, clear of Rover's."""

    __slots__ = ()
    name, rover_number, rover_name = "commission", 30, "COMMISSION"
    drives = needs_estimate = needs_area = True

    def enter(self, vehicle: Vehicle, t_us: int) -> None:
        vehicle.start_commissioning(t_us)

    def update(self, vehicle: Vehicle, t_us: int) -> DriveCommand:
        return vehicle.commission(t_us)

    def exit(self, vehicle: Vehicle) -> None:
        vehicle.stop_commissioning()


# The one table of modes: HOLD is our stop, MANUAL the R/C pass-through, AUTO the leader's
# trajectory, FOLLOW the formation controller, COMMISSION the commissioning drive.
MODES: dict[str, Mode] = {m.name: m for m in (Hold(), Manual(), Auto(), Follow(), Commission())}
MODE_BY_NUMBER: dict[int, Mode] = {m.rover_number: m for m in MODES.values()}


def mode_named(name: str) -> Mode:
    """The mode called ``name``; ValueError if there is none."""
    mode = MODES.get(name)
    if mode is None:
        raise ValueError(f"unknown mode {name!r}; expected one of {', '.join(MODES)}")
    return mode


@dataclass(frozen=True)
class FailsafeConfig:
    imu_timeout_s: float = positive(0.25)
    gps_timeout_s: float = positive(1.0)
    leader_stale_s: float = positive(1.0)
    leader_timeout_s: float = positive(3.0)
    stop_decel_mps2: float = positive(1.0)
    resume_leader: bool = True
    resume_gps: bool = False
    resume_imu: bool = False
    resume_actuator: bool = False
    resume_estimator: bool = False
    command_sanity_factor: float = ranged(10.0, 1.0)     # a command beyond this times its limit is a fault, not saturation
    max_speed_mps: float = positive(15.0)             # no drive torque beyond it (3x the thesis's 5 m/s)
    rejoin_distance_m: float = positive(25.0)         # a followed robot farther than this: wait, do not chase it
    max_accel_mps2: float = positive(math.inf)        # drive torque capped at r (m a_max + rolling resistance): no faster than the IMU can see

    RULES: ClassVar[tuple[Rule, ...]] = (
        Rule("leader_timeout_s", "must be at least leader_stale_s (a leader goes stale before it times out)",
             lambda c: c.leader_timeout_s >= c.leader_stale_s),)


@dataclass(frozen=True)
class DeviceHealth:
    """What the runtime knows of its devices and its estimate each tick (ages in seconds;
    inf: never)."""

    own_ok: bool = True                     # an estimate with healthy position and heading
    imu_age_s: float = 0.0
    gps_age_s: float = 0.0
    actuator_ok: bool = True
    manual_override: bool = False

    def with_leader(self, age_s: float | None, distance_m: float | None) -> Health:
        """These, with the robot core's terms of the followed robot: the supervisor's input."""
        return Health(self.own_ok, self.imu_age_s, self.gps_age_s, self.actuator_ok, self.manual_override,
                      age_s, distance_m)


@dataclass(frozen=True)
class Health(DeviceHealth):
    """What the supervisor is told each tick: the devices' health and the followed robot's."""

    leader_age_s: float | None = 0.0        # followers; None: nothing heard yet
    leader_distance_m: float | None = None  # followers: to the (predicted) followed robot


@dataclass(frozen=True)
class Decision:
    mode: str                               # what runs
    action: str                             # run | predict | controlled_stop | stop
    cause: str | None = None


RUN = "run"


class Supervisor:
    def __init__(self, config: FailsafeConfig = FailsafeConfig(), requested: str = "stop") -> None:
        self.cfg = config
        self.requested = mode_named(requested).name
        # a mode that drives has not run yet: the robot stands
        self.decision = Decision("stop" if MODES[requested].drives else requested, "stop")
        self.latched: str | None = None      # a hard cause that stopped the robot
        self.events: list[str] = []
        self._dead_reckoning = False

    def request(self, mode: str) -> None:
        self.requested = mode_named(mode).name
        self.latched = None

    def prearm(self, h: Health | None) -> str | None:
        """Why the robot may not arm now (ArduPilot's pre-arm checks), or None: an R/C override,
        a failsafe in force or latched, a device or the estimate not healthy. ``h``: the last
        health the supervisor was given (None: none yet)."""
        if h is None:
            return "no health check yet"
        if h.manual_override:
            return "R/C override active"
        if self.latched is not None:
            return f"failsafe {self.latched} latched"
        if h.imu_age_s > self.cfg.imu_timeout_s:
            return "IMU stale" if math.isfinite(h.imu_age_s) else "no IMU data"
        if not h.actuator_ok:
            return "actuator fault"
        if not h.own_ok:
            return "no GPS fix" if h.gps_age_s > self.cfg.gps_timeout_s else "no position estimate"
        return None

    def _hard_cause(self, h: Health, mode: Mode) -> str | None:
        if h.imu_age_s > self.cfg.imu_timeout_s:
            return "imu"
        if not h.actuator_ok:
            return "actuator"
        if not h.own_ok and mode.needs_estimate:
            return "gps" if h.gps_age_s > self.cfg.gps_timeout_s else "estimator"
        return None

    def update(self, h: Health) -> Decision:
        c = self.cfg
        if h.gps_age_s > c.gps_timeout_s and not self._dead_reckoning and math.isfinite(h.gps_age_s):
            self._dead_reckoning = True
            self.events.append(f"gps lost {h.gps_age_s:.1f} s: dead reckoning")
        elif h.gps_age_s <= c.gps_timeout_s and self._dead_reckoning:
            self._dead_reckoning = False
            self.events.append("gps back")
        decision = self._decide(h)
        if decision != self.decision:
            self._announce(self.decision, decision)
            self.decision = decision
        return decision

    def _decide(self, h: Health) -> Decision:
        if h.manual_override:
            return Decision("manual", "stop", "rc_override")
        mode = MODES[self.requested]
        if not mode.drives:
            return Decision(mode.name, "stop")
        cause = self._hard_cause(h, mode)
        if cause is not None:
            # a failsafe once the mode has run; before that (start-up: no estimate yet) it waits
            if self.decision.action != "stop" or self.latched is not None:
                self.latched = cause
            return Decision("stop", "stop", cause)
        if self.latched is not None:                       # the latched cause has cleared
            if getattr(self.cfg, f"resume_{self.latched}"):
                self.latched = None
            else:
                self.events.append(f"{self.latched} recovered: staying stopped until commanded")
                self.latched = None
                self.requested = "stop"
                return Decision("stop", "stop")
        if mode.needs_leader:
            age = h.leader_age_s
            if age is None or age > self.cfg.leader_timeout_s:
                return Decision(mode.name, "controlled_stop", "leader")
            if age > self.cfg.leader_stale_s:
                return Decision(mode.name, "predict", "leader")
            if h.leader_distance_m is not None and h.leader_distance_m > self.cfg.rejoin_distance_m:
                # heard again but far away (after a long outage): the laws would floor it to catch
                # up, faster than the IMU can follow; wait for the operator or for it to come back
                return Decision(mode.name, "controlled_stop", "leader_far")
        return Decision(mode.name, RUN)

    def _announce(self, old: Decision, new: Decision) -> None:
        if new.cause == "rc_override":
            self.events.append("manual override (R/C)")
        elif new.cause is not None and (new.cause, new.action) != (old.cause, old.action):
            what = {"stop": "stop", "controlled_stop": "controlled stop", "predict": "predicting",
                    RUN: "running"}[new.action]
            self.events.append(f"failsafe {new.cause}: {what}")
        elif old.cause is not None and new.cause is None:
            self.events.append(f"{old.cause.replace('rc_override', 'manual override')} cleared: {new.mode}")
        elif new.mode != old.mode:
            self.events.append(f"mode {old.mode} -> {new.mode}")
