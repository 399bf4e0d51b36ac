"""Scenario files (TOML).

Every key is declared once below with its default (the thesis's values). Unknown keys are
errors naming the key and the file.

Beyond the basic format: top-level ``control_rate_hz`` (50) and
``plant_step_s`` (0.001); ``[leader]`` ``stop_decel_mps2`` (waypoints) and ``[leader.gains]``;
``[plant]`` ``friction_speed_eps_mps``, ``friction_viscous_n_per_mps``, ``steer_rate_limit_radps``, and ``model``
("thesis", the design model; "single_track", the CommonRoad model with tire slip, with its
``yaw_inertia_kg_m2``, ``cg_height_m``, ``friction_coefficient``, ``cornering_stiffness_per_rad``:
``firmware_py.hil.world.plant``; "single_track_drift" is refused until derived); ``[robot]`` (what every
robot's configuration says, see ``RobotTables``); per follower ``[followers.gains]`` by the controller's own
gain names and ``gains_file``; ``[radio] signing``, ``jitter_s``, ``loss_burst_frames``. Without a ``[radio]`` table the link is
ideal (the followed robot's state every tick); with one, each robot's runtime broadcasts its
state as MAVLink frames over ``firmware_py.hil.world.radio``'s channel and each follower's runtime decodes them
into its ``firmware_py.estimator.leader_predictor``.
``[world]`` ``clock_offset_s``, ``clock_drift_ppm``: each robot's own monotonic clock
(``firmware_py.hil.world.clocks``), full-stack runs (one process and real time). ``[fleet]``:
how each robot differs from the nominal ``[plant]`` (``firmware_py.hil.world.bodies``: mass,
resistance, servo, actuation delay, wheel radius, GPS latency), drawn per robot from the seed.
"""

from __future__ import annotations

import dataclasses
import math
import re
import tomllib
from dataclasses import dataclass
from pathlib import Path
from collections.abc import Mapping
from typing import Any, ClassVar, Literal

from firmware_py.controllers import FORMATION_CONTROLLERS
from firmware_py.controllers.api import FollowerParams
from firmware_py.controllers.geometry import Formation
from firmware_py.controllers.leader import LeaderGains
from firmware_py.controllers.trajectories import TrajectorySpec
from firmware_py.controllers.vehicle import VehicleModel
from firmware_py.drivers.mnav import codec as mnav_codec
from firmware_py.kernel import thesis_robot
from firmware_py.kernel.messages import FormationSetpoint
from firmware_py.kernel.tables import NAME_PATTERN, Rule, TableError, load_toml, name_field, parse, pop_table, positive, ranged
from firmware_py.onboard import config as robot_config_mod, robot_params
from firmware_py.onboard.params import parse_gains
from firmware_py.onboard.config import VehicleTable, vehicle_model
from firmware_py.onboard.robot import RobotSpec
from firmware_py.hil import SCENARIOS_DIR
from firmware_py.hil.world.actuators import ActuatorSpread
from firmware_py.hil.world import bodies as bodies_mod
from firmware_py.hil.world.bodies import FleetSpread, RobotBody
from firmware_py.hil.world import plant as plant_model
from firmware_py.hil.world.plant import PlantParams
from firmware_py.hil.world.radio import RadioSpec, burst_transitions


class ScenarioError(TableError):
    """A scenario file that cannot be run; the message names the file and the key."""


@dataclass(frozen=True)
class LeaderSpec(TrajectorySpec):
    """The scenario's leader: its trajectory (the same table a robot's config holds) and the
    gains of its tracking law."""

    gains: LeaderGains = LeaderGains()


@dataclass(frozen=True)
class InitialError:
    along_m: float = 0.0
    across_m: float = 0.0
    heading_rad: float = 0.0


@dataclass(frozen=True)
class FollowerTable:
    """A ``[[followers]]`` table as written (gains are parsed per controller afterwards)."""

    name: str = name_field()
    controller: str = "backstepping_nn"
    follows: str = "leader"
    separation_m: float = ranged(math.sqrt(4.0 ** 2 + thesis_robot.LENGTH_M ** 2), *FormationSetpoint.SEPARATION_RANGE_M)
    bearing_deg: float = ranged(math.degrees(math.atan2(4.0, thesis_robot.LENGTH_M)), *FormationSetpoint.BEARING_RANGE_DEG)
    initial_error: InitialError = InitialError()
    formation: Formation = "thesis"
    extra_control: bool = True
    gains_file: str = ""        # a TOML of gains (e.g. the tuner's), relative to this file
    leash_m: float = ranged(RobotSpec.leash_m, *robot_params.LEASH_RANGE_M)   # FORM_LEASH_M (0: off)


@dataclass(frozen=True)
class FollowerSpec:
    name: str
    controller: str
    follows: str
    separation_m: float
    bearing_deg: float
    initial_error: InitialError
    formation: str
    gains: Any     # the controller module's Gains
    leash_m: float = RobotSpec.leash_m


@dataclass(frozen=True)
class SensorsSpec:
    mode: Literal["truth", "emulated"] = "truth"
    noise_fraction: float = ranged(0.01, 0.0, 1.0)
    gps_profile: Literal["standard", "rtk"] = "standard"
    # "own": each robot's receiver fixes at its own epochs (a phase drawn from the seed within
    # the 4 Hz period); "shared": every receiver at the same instants
    gps_epochs: Literal["shared", "own"] = "shared"


@dataclass(frozen=True)
class GcsSpec:
    """``[gcs]``: a base-station MAVLink link for every robot (leader system id 1, followers
    2, 3, ... in file order), e.g. ``url = "udpout:127.0.0.1:14550"``."""

    url: str = ""


@dataclass(frozen=True)
class CommissioningSpec:
    """``[commissioning]``: every robot is commissioned in its world before the formation
    flies (``firmware_py.hil.run.commission``): the area the operator declares, a circle of
    ``radius_m`` around where each robot stands, and the speed cap. ``sim --commission`` asks
    for it with these defaults."""

    radius_m: float = positive(50.0, 1e4)
    speed_mps: float = positive(5.0, 50.0)
    duration_s: float = positive(240.0, 1e6)         # the commissioning run ends at the latest after this long


@dataclass(frozen=True)
class WorldSpec:
    """``[world]``: what the world gives each robot beyond its plant and devices, here its own
    monotonic clock (``firmware_py.hil.world.clocks``): each robot's clock offset is drawn from
    the seed uniformly in [0, ``clock_offset_s``], its drift in [-``clock_drift_ppm``,
    +``clock_drift_ppm``] ppm. Full-stack runs only (``[sensors] mode = "emulated"``; in real
    time each robot process runs on the host's CLOCK_MONOTONIC with its offset and drift); the
    defaults are one clock shared by every robot."""

    clock_offset_s: float = ranged(0.0, 0.0, 1e9)
    clock_drift_ppm: float = ranged(0.0, 0.0, 1e6, high_open=True)

    def clock_keys(self) -> list[str]:
        """The clock keys set to something other than their defaults."""
        return [k for k in ("clock_offset_s", "clock_drift_ppm") if getattr(self, k) != 0.0]


ROBOT_TABLES = ("vehicle", "calibration", "estimator", "link", "failsafe")
ROBOT_LINK_KEYS = ("broadcast_rate_hz", "latency_floor_s", "leader_timing", "timesync_rate_hz")


@dataclass(frozen=True)
class RobotTables:
    """``[robot]``: what every robot's configuration says beyond the shipped defaults, in the
    robot config's own tables (``deploy/robot.toml``): ``[robot.vehicle]`` (the body and limits
    its controllers and filter are designed with), ``[robot.calibration]``,
    ``[robot.estimator]``, ``[robot.failsafe]`` and ``[robot.link]`` (``broadcast_rate_hz``:
    how often a robot others follow sends its state; ``latency_floor_s``, ``leader_timing``,
    ``timesync_rate_hz``). The world (``[plant]``, ``[radio]``,
    ``[sensors]``, ``[world]``, ``[actuators]``) is never copied into a robot: a robot knows
    what its config says and nothing else."""

    tables: dict[str, dict[str, Any]] = dataclasses.field(default_factory=dict)
    vehicle: VehicleTable = VehicleTable()

    def model(self) -> VehicleModel:
        return vehicle_model(self.vehicle)

    def broadcast_rate_hz(self) -> float:
        """How often a robot others follow broadcasts its state: ``[robot.link]``, else the
        shipped default."""
        return float(self.tables.get("link", {}).get("broadcast_rate_hz", robot_config_mod.LinkTable().broadcast_rate_hz))


def robot_tables(robot_t: dict[str, Any], source: str) -> RobotTables:
    where = f"{source} [robot]"
    for key, value in robot_t.items():
        if key not in ROBOT_TABLES:
            raise ScenarioError(f"{where} {key}: not a robot table the scenario sets; expected one of "
                                f"{', '.join(ROBOT_TABLES)} (the HIL sets the robot's identity, devices, "
                                f"controller and recorder)")
        if not isinstance(value, dict):
            raise ScenarioError(f"{where} {key}: expected a table")
    for key in robot_t.get("link", {}):
        if key not in ROBOT_LINK_KEYS:
            raise ScenarioError(f"{where} link {key}: not settable by a scenario; expected one of "
                                f"{', '.join(ROBOT_LINK_KEYS)}")
    trial = {"robot": {"system_id": 2}, "devices": {k: "sim://check" for k in ("mnav", "encoder", "pwm", "radio")},
             **robot_t}
    try:
        cfg = robot_config_mod.from_dict(trial, where)
    except robot_config_mod.ConfigError as exc:
        raise ScenarioError(str(exc)) from None
    return RobotTables({k: dict(v) for k, v in robot_t.items()}, cfg.vehicle)


@dataclass(frozen=True)
class Scenario:
    name: str
    duration_s: float
    seed: int
    control_rate_hz: float
    plant_step_s: float
    plant: PlantParams
    leader: LeaderSpec
    followers: tuple[FollowerSpec, ...]
    sensors: SensorsSpec
    radio: RadioSpec | None = None        # None: an ideal link (the leader's state every tick)
    robot: RobotTables = RobotTables()
    source: str = "<memory>"
    gcs: GcsSpec | None = None
    faults: tuple[FaultSpec, ...] = ()
    world: WorldSpec = WorldSpec()
    actuators: ActuatorSpread = ActuatorSpread()
    fleet: FleetSpread = FleetSpread()
    commissioning: CommissioningSpec | None = None
    # set by the HIL's own steps, not by a file: per robot, configuration tables over the
    # scenario's [robot] (e.g. its commissioning fragment), and the plants' start states
    robot_overrides: Mapping[str, Mapping[str, Any]] = dataclasses.field(default_factory=dict)
    start_states: Mapping[str, tuple[float, ...]] | None = None

    def robot_names(self) -> list[str]:
        """The leader, then the followers in file order (the system ids' order)."""
        return ["leader"] + [f.name for f in self.followers]

    def bodies(self) -> dict[str, RobotBody]:
        """Each robot's own body in this world (``[fleet]``'s draws about ``[plant]``)."""
        return {name: bodies_mod.draw(self.fleet, self.plant, self.seed, i) for i, name in enumerate(self.robot_names())}

    def controller_model(self) -> VehicleModel:
        """What every robot's controller knows of its body: its configuration's ``[vehicle]``
        (the shipped defaults, or ``[robot.vehicle]``), never the plant's."""
        return self.robot.model()

    def with_controller(self, controller: str) -> "Scenario":
        """The same scenario with every follower on ``controller`` at its default gains."""
        if controller not in FORMATION_CONTROLLERS:
            raise ScenarioError(f"unknown controller {controller!r}; one of {', '.join(FORMATION_CONTROLLERS)}")
        gains = FORMATION_CONTROLLERS[controller].Gains()
        return dataclasses.replace(self, followers=tuple(
            dataclasses.replace(f, controller=controller, gains=gains) for f in self.followers))


FAULT_KINDS = ("radio_blackout", "latency_spike", "radio_loss", "leader_spoof", "gps_loss", "imu_loss",
               "encoder_stuck", "encoder_glitch", "actuator_link_loss", "mnav_garbage", "manual_override",
               "process_kill", "loop_stall", "tick_jitter", "sensor_latency", "actuation_delay")
# the kinds that act on the radio channel (a scenario without [radio] has none)
RADIO_FAULT_KINDS = ("radio_blackout", "latency_spike", "radio_loss", "leader_spoof")
# when a robot's loop runs and when its devices' bytes reach it: ``firmware_py.hil.world.faults``
TIMING_FAULT_KINDS = ("loop_stall", "tick_jitter", "sensor_latency", "actuation_delay")
# the keys each kind takes beside kind, start_s, duration_s and target (any other is refused)
FAULT_KEYS: dict[str, tuple[str, ...]] = {
    "radio_loss": ("loss_fraction",), "latency_spike": ("latency_s",), "leader_spoof": ("rate_hz",),
    "encoder_glitch": ("rate_hz",), "mnav_garbage": ("rate_hz",), "loop_stall": ("period_s", "until_s"),
    "tick_jitter": ("jitter_s",), "sensor_latency": ("latency_s", "jitter_s"),
    "actuation_delay": ("latency_s", "jitter_s")}
FAULT_REQUIRED_KEYS: dict[str, tuple[str, ...]] = {
    "tick_jitter": ("jitter_s",), "sensor_latency": ("latency_s",), "actuation_delay": ("latency_s",)}


@dataclass(frozen=True)
class FaultSpec:
    """A scheduled fault (``[[faults]]``), full-stack HIL only; see ``firmware_py.hil.world.faults``.
    Every kind takes ``start_s``, ``duration_s`` and ``target``, and only its own keys of
    ``FAULT_KEYS``. The timing kinds:

    - ``loop_stall``: the target's loop does not run for ``duration_s`` from ``start_s`` (each
      stall's length); with ``period_s`` > 0 a stall starts every ``period_s`` (at ``start_s +
      k period_s``) while it starts before ``until_s`` (default: the run's end).
    - ``tick_jitter``: from ``start_s`` for ``duration_s``, each wake of the target's loop is
      late by a draw of mean ``jitter_s`` (required; below half a control period): an
      exponential truncated at one control period, its rate set for that mean
      (``firmware_py.hil.world.wakes``).
    - ``sensor_latency``: the bytes the target's MNAV and encoder send from ``start_s`` for
      ``duration_s`` reach it ``latency_s`` (required) later, plus an exponential extra of mean
      ``jitter_s``, in order.
    - ``actuation_delay``: the PWM bytes the target writes reach its Maestro ``latency_s``
      (required) later, plus an exponential extra of mean ``jitter_s``, in order.
    """

    kind: Literal["radio_blackout", "latency_spike", "radio_loss", "leader_spoof", "gps_loss", "imu_loss",
                  "encoder_stuck", "encoder_glitch", "actuator_link_loss", "mnav_garbage", "manual_override",
                  "process_kill",              # process_kill: kill -9 and restart the target's process (--realtime)
                  "loop_stall", "tick_jitter", "sensor_latency", "actuation_delay"]
    start_s: float = ranged(dataclasses.MISSING, 0.0, 1e6)
    duration_s: float = positive(1.0, 1e6)
    target: str = ""                   # a robot's name; "": every follower
    loss_fraction: float = ranged(0.3, 0.0, 1.0, low_open=True)   # radio_loss
    latency_s: float = ranged(0.5, 0.0, 60.0)   # latency_spike: the extra delay; sensor_latency, actuation_delay: the fixed delay
    rate_hz: float = positive(20.0, 10_000.0)   # leader_spoof, encoder_glitch, mnav_garbage: events per second
    jitter_s: float = ranged(0.0, 0.0, 60.0)    # tick_jitter: mean lateness; sensor_latency, actuation_delay: mean extra delay
    period_s: float = ranged(0.0, 0.0, 1e6)     # loop_stall: a stall every period_s (0: one stall)
    until_s: float | None = ranged(None, 0.0, 1e6)   # loop_stall with period_s: no stall starts at or after it (None: the run's end)

    # what a fault needs to act at all (a value that would leave it inert is refused)
    RULES: ClassVar[tuple[Rule, ...]] = (
        Rule("latency_s", "a latency_spike needs latency_s > 0", lambda f: f.kind != "latency_spike" or f.latency_s > 0.0),
        Rule("jitter_s", "a tick_jitter needs jitter_s > 0", lambda f: f.kind != "tick_jitter" or f.jitter_s > 0.0),
        Rule("latency_s", "a sensor_latency or actuation_delay needs a delay (latency_s or jitter_s > 0)",
             lambda f: f.kind not in ("sensor_latency", "actuation_delay") or f.latency_s + f.jitter_s > 0.0),
        Rule("period_s", "must be 0 (one stall) or longer than duration_s",
             lambda f: f.period_s == 0.0 or f.period_s > f.duration_s),
        Rule("until_s", "applies to a repeating loop_stall (period_s > 0)", lambda f: f.until_s is None or f.period_s > 0.0),
        Rule("until_s", "must be after start_s", lambda f: f.until_s is None or f.until_s > f.start_s),
    )

    def windows_s(self, run_s: float) -> list[tuple[float, float]]:
        """The intervals ``[from, to)`` the fault acts in, s, in a run of ``run_s``: one, or a
        repeating loop_stall's every stall."""
        if self.kind != "loop_stall" or self.period_s == 0.0:
            return [(self.start_s, self.start_s + self.duration_s)]
        until = min(run_s if self.until_s is None else self.until_s, run_s)
        out = [(self.start_s, self.start_s + self.duration_s)]
        while (begin := self.start_s + len(out) * self.period_s) < until:
            out.append((begin, begin + self.duration_s))
        return out

    def end_s(self, run_s: float) -> float:
        """When the fault's last interval ends, s."""
        return self.windows_s(run_s)[-1][1]


def _check_fault_keys(kind: Any, given: dict[str, Any], where: str) -> None:
    """The keys ``given`` apply to the fault's ``kind``, and it has the ones it needs (checked
    before the values: a key of another kind is named as such, not by a rule it breaks)."""
    if not isinstance(kind, str) or kind not in FAULT_KINDS:
        return                                   # (the table's parse names a wrong kind)
    own = FAULT_KEYS.get(kind, ())
    for key in given:
        if key not in ("kind", "start_s", "duration_s", "target") + own:
            raise ScenarioError(f"{where} {key}: does not apply to kind {kind!r} (it takes "
                                f"{', '.join(('start_s', 'duration_s', 'target') + own)})")
    for key in FAULT_REQUIRED_KEYS.get(kind, ()):
        if key not in given:
            raise ScenarioError(f"{where} {key}: required for kind {kind!r}")


def _check_fault(fault: FaultSpec, where: str, control_period_s: float) -> None:
    """What a fault's values need beyond its table's ranges and rules: a jitter that fits the
    control period."""
    k = fault.kind
    if k == "tick_jitter" and not fault.jitter_s < 0.5 * control_period_s:
        raise ScenarioError(f"{where} jitter_s: the mean lateness must be below half a control period "
                            f"({0.5 * control_period_s:g} s: each draw is at most one period), got {fault.jitter_s!r}")


@dataclass(frozen=True)
class _Top:
    name: str = name_field("scenario")
    duration_s: float = positive(120.0, 1e7)
    seed: int = 1
    control_rate_hz: float = positive(50.0, 1000.0)
    plant_step_s: float = positive(0.001, 0.001)


def _gains_file(name: str, source: str, where: str) -> dict[str, Any]:
    base = Path(source).parent if source != "<memory>" else Path.cwd()
    path = (base / name).resolve()
    try:
        with path.open("rb") as fh:
            return tomllib.load(fh)
    except FileNotFoundError:
        raise ScenarioError(f"{where} gains_file: no such file {path}") from None
    except tomllib.TOMLDecodeError as exc:
        raise ScenarioError(f"{where} gains_file: {path} is not valid TOML: {exc}") from None


def from_dict(raw: dict[str, Any], source: str = "<memory>") -> Scenario:
    """Validate a parsed TOML document; every problem is a ``ScenarioError`` naming the key."""
    try:
        return _from_dict(raw, source)
    except ScenarioError:
        raise
    except TableError as exc:
        raise ScenarioError(str(exc)) from None


# A scenario's tables and what each is parsed into: the one list (from_dict and the generated
# reference, docs/scenario-format.md, read it). "top": the keys outside any table;
# "followers" and "faults": each [[followers]] / [[faults]] entry; [followers.gains]: the
# follower's controller's Gains (docs/parameters.md); [robot.TABLE]: the robot config's own
# tables of ROBOT_TABLES (docs/robot-config.md).
TABLES: dict[str, type] = {
    "top": _Top, "plant": PlantParams, "leader": LeaderSpec, "followers": FollowerTable, "sensors": SensorsSpec,
    "radio": RadioSpec, "gcs": GcsSpec, "world": WorldSpec, "actuators": ActuatorSpread, "fleet": FleetSpread,
    "commissioning": CommissioningSpec, "faults": FaultSpec,
}


def _from_dict(raw: dict[str, Any], source: str) -> Scenario:
    table = dict(raw)
    plant_t = pop_table(table, "plant", source)
    robot_t = pop_table(table, "robot", source)
    radio_t = table.pop("radio", None)
    gcs_t = table.pop("gcs", None)
    world_t = pop_table(table, "world", source)
    actuators_t = pop_table(table, "actuators", source)
    fleet_t = pop_table(table, "fleet", source)
    commissioning_t = table.pop("commissioning", None)
    leader_t = pop_table(table, "leader", source)
    sensors_t = pop_table(table, "sensors", source)
    followers_raw = table.pop("followers", [])
    faults_raw = table.pop("faults", [])
    top = parse(TABLES["top"], table, source)
    ratio = (1.0 / top.control_rate_hz) / top.plant_step_s
    if abs(ratio - round(ratio)) > 1e-6:
        raise ScenarioError(f"{source}: the control period 1/{top.control_rate_hz} s must be a whole "
                            f"number of plant steps of {top.plant_step_s} s")

    plant = parse(TABLES["plant"], plant_t, f"{source} [plant]")
    if plant.model not in plant_model.SUPPORTED_MODELS:
        raise ScenarioError(f"{source} [plant] model: {plant.model!r} is not supported yet (its tire and wheel "
                            f"parameters are not derived for the thesis robot); one of {plant_model.SUPPORTED_MODELS}")

    lgains_t = pop_table(leader_t, "gains", f"{source} [leader]")
    leader = dataclasses.replace(parse(TABLES["leader"], leader_t, f"{source} [leader]"),
                                 gains=parse_gains(LeaderGains, lgains_t, f"{source} [leader.gains]"))
    min_radius = plant.length_m / math.tan(plant.steer_limit_rad)
    if leader.trajectory in ("circle", "figure8", "waypoints") and leader.radius_m < min_radius:
        raise ScenarioError(f"{source} [leader] radius_m: {leader.radius_m} m is tighter than the robot can "
                            f"turn ({min_radius:.2f} m at the steering limit)")

    robot = robot_tables(robot_t, source)
    radio = None
    if radio_t is not None:
        if not isinstance(radio_t, dict):
            raise ScenarioError(f"{source} radio: expected a table")
        radio = parse(TABLES["radio"], radio_t, f"{source} [radio]")
        if radio.loss_burst_frames > 1.0:
            try:
                burst_transitions(radio.loss_fraction, radio.loss_burst_frames)
            except ValueError as e:
                raise ScenarioError(f"{source} [radio] {e}") from None

    gcs = None
    if gcs_t is not None:
        if not isinstance(gcs_t, dict):
            raise ScenarioError(f"{source} gcs: expected a table")
        gcs = parse(TABLES["gcs"], gcs_t, f"{source} [gcs]")
        if not gcs.url:
            raise ScenarioError(f"{source} [gcs] url: required (e.g. \"udpout:127.0.0.1:14550\")")

    sensors = parse(TABLES["sensors"], sensors_t, f"{source} [sensors]")
    for key in ("gps_profile", "gps_epochs"):
        if sensors.mode == "truth" and key in sensors_t:
            raise ScenarioError(f"{source} [sensors] {key}: applies to mode = 'emulated' only")
    if sensors.mode == "emulated" and top.control_rate_hz != mnav_codec.FRAME_RATE_HZ:
        raise ScenarioError(f"{source} control_rate_hz: the emulated MNAV100CA sends a frame per control tick, "
                            f"at its {mnav_codec.FRAME_RATE_HZ:g} Hz: a full-stack scenario runs at that rate, "
                            f"got {top.control_rate_hz:g}")
    if sensors.mode == "emulated" and "noise_fraction" in sensors_t:
        raise ScenarioError(f"{source} [sensors] noise_fraction: applies to mode = 'truth' only (the emulated "
                            f"sensors' errors are the GPS profile's and the devices' own)")
    if sensors.mode != "emulated" and plant.wheel_slip_stiffness > 0.0:
        raise ScenarioError(f"{source} [plant] wheel_slip_stiffness: what the encoder sees; it acts in full-stack runs "
                            f"only ([sensors] mode = \"emulated\")")

    if not isinstance(followers_raw, list):
        raise ScenarioError(f"{source} followers: expected [[followers]] tables")
    followers: list[FollowerSpec] = []
    names = {"leader"}
    for i, ft in enumerate(followers_raw):
        where = f"{source} [[followers]] #{i + 1}"
        if not isinstance(ft, dict):
            raise ScenarioError(f"{where}: expected a table")
        ft = dict(ft)
        if isinstance(ft.get("name"), str) and re.fullmatch(NAME_PATTERN, ft["name"]):
            where = f"{source} [[followers]] {ft['name']!r}"      # named as it is written
        gains_t = pop_table(ft, "gains", where)
        spec = parse(TABLES["followers"], ft, where)
        where = f"{source} [[followers]] {spec.name!r}"
        if spec.name in names:
            raise ScenarioError(f"{where} name: {spec.name!r} is used twice (or is 'leader')")
        if spec.controller not in FORMATION_CONTROLLERS:
            raise ScenarioError(f"{where} controller: unknown {spec.controller!r}; expected one of "
                                f"{', '.join(FORMATION_CONTROLLERS)}")
        if "extra_control" in ft and spec.controller != "sdre_nn":
            raise ScenarioError(f"{where} extra_control: applies to controller 'sdre_nn' only")
        if "extra_control" in gains_t:
            raise ScenarioError(f"{where} [followers.gains] extra_control: set it on the follower, "
                                f"extra_control = {str(gains_t['extra_control']).lower()}")
        if spec.follows not in names:
            raise ScenarioError(f"{where} follows: {spec.follows!r} is not the leader or an earlier follower")
        module = FORMATION_CONTROLLERS[spec.controller]
        if spec.gains_file:
            gains_t = {**_gains_file(spec.gains_file, source, where), **gains_t}
        gains = parse_gains(module.Gains, gains_t, f"{where} [followers.gains]")
        if spec.controller == "sdre_nn":
            gains = dataclasses.replace(gains, extra_control=spec.extra_control)
        try:
            module.check(FollowerParams.configured(robot.model(), gains, spec.formation))
        except ValueError as exc:
            raise ScenarioError(f"{where} [followers.gains]: {exc}") from None
        names.add(spec.name)
        followers.append(FollowerSpec(spec.name, spec.controller, spec.follows, spec.separation_m,
                                      spec.bearing_deg, spec.initial_error, spec.formation, gains, spec.leash_m))
    if not followers:
        raise ScenarioError(f"{source}: a scenario needs at least one [[followers]] table")
    if not isinstance(faults_raw, list):
        raise ScenarioError(f"{source} faults: expected [[faults]] tables")
    faults = []
    for i, ft in enumerate(faults_raw):
        where = f"{source} [[faults]] #{i + 1}"
        if not isinstance(ft, dict):
            raise ScenarioError(f"{where}: expected a table")
        _check_fault_keys(ft.get("kind"), ft, where)
        fault = parse(TABLES["faults"], dict(ft), where)
        _check_fault(fault, where, 1.0 / top.control_rate_hz)
        if fault.target and fault.target not in names:
            raise ScenarioError(f"{where} target: no robot {fault.target!r}")
        if fault.kind == "process_kill" and not fault.target:
            raise ScenarioError(f"{where} target: process_kill needs the robot whose process to kill")
        if fault.kind == "process_kill" and "duration_s" in ft:
            raise ScenarioError(f"{where} duration_s: does not apply to kind 'process_kill' (the process is "
                                f"restarted at once, as systemd does)")
        if fault.start_s >= top.duration_s:
            raise ScenarioError(f"{where} start_s: {fault.start_s:g} s is not before the run's end "
                                f"({top.duration_s:g} s): the fault would never act")
        if fault.kind in RADIO_FAULT_KINDS and radio is None:
            raise ScenarioError(f"{where} kind: {fault.kind!r} acts on the radio channel, and this scenario has "
                                f"none (add a [radio] table)")
        faults.append(fault)
    if faults and sensors.mode != "emulated":
        raise ScenarioError(f"{source} [[faults]]: fault injection needs [sensors] mode = \"emulated\" "
                            f"(the faults act on the devices and the radio of the full stack)")
    world = parse(TABLES["world"], world_t, f"{source} [world]")
    if sensors.mode != "emulated" and world.clock_keys():
        raise ScenarioError(f"{source} [world] {', '.join(world.clock_keys())}: the robots' own clocks act only in "
                            f"full-stack runs ([sensors] mode = \"emulated\")")
    actuators = parse(TABLES["actuators"], actuators_t, f"{source} [actuators]")
    if actuators_t and sensors.mode != "emulated":
        raise ScenarioError(f"{source} [actuators]: the ESC and servo act on the Maestro's pulses, which only the "
                            f"full stack has ([sensors] mode = \"emulated\")")
    fleet = parse(TABLES["fleet"], fleet_t, f"{source} [fleet]")
    if fleet.gps_latency_s and sensors.mode != "emulated":
        raise ScenarioError(f"{source} [fleet] gps_latency_s: the GPS receivers are the full stack's "
                            f"([sensors] mode = \"emulated\")")
    commissioning = None
    if commissioning_t is not None:
        if not isinstance(commissioning_t, dict):
            raise ScenarioError(f"{source} [commissioning]: expected a table")
        commissioning = parse(TABLES["commissioning"], commissioning_t, f"{source} [commissioning]")
        if sensors.mode != "emulated":
            raise ScenarioError(f"{source} [commissioning]: commissioning drives each robot's runtime against its "
                                f"devices: the full stack's ([sensors] mode = \"emulated\")")
    return Scenario(top.name, top.duration_s, top.seed, top.control_rate_hz, top.plant_step_s, plant,
                    leader, tuple(followers), sensors, radio, robot, source, gcs, tuple(faults), world, actuators,
                    fleet, commissioning)


def shipped() -> list[str]:
    """The names of the scenarios shipped in ``hil/scenarios``."""
    return sorted(p.stem for p in SCENARIOS_DIR.glob("*.toml"))


def resolve(path: str | Path) -> Path:
    """A scenario file: ``path`` if it exists, else a bare name (``thesis-sec5`` or
    ``thesis-sec5.toml``) of a shipped scenario; a missing file lists the shipped names."""
    p = Path(path)
    if p.exists() or p.parent != Path("."):
        return p
    candidate = SCENARIOS_DIR / (p.name if p.suffix == ".toml" else f"{p.name}.toml")
    if candidate.is_file():
        return candidate
    raise ScenarioError(f"{path}: no such scenario file, nor a shipped scenario (shipped: {', '.join(shipped())})")


def load(path: str | Path) -> Scenario:
    """The scenario in the file ``path`` (or shipped under that name: ``resolve``)."""
    path = resolve(path)
    return from_dict(load_toml(path, ScenarioError, "scenario"), str(path))
