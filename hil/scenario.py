"""Scenario files (TOML), as ``../shared/design/scenario-format.md`` specifies.

Every key is declared once below with its default (the thesis's values). Unknown keys are
errors naming the key and the file.

Additions to the contract (allowed by it): top-level ``control_rate_hz`` (50) and
``plant_step_s`` (0.001); ``[leader]`` ``stop_decel_mps2`` (waypoints) and ``[leader.gains]``;
``[plant]`` ``friction_speed_eps_mps``, ``steer_rate_limit_radps``, ``actuation_delay_s``; ``[nominal]`` (the body the
controllers are designed with); per follower ``[followers.gains]`` by the controller's own
gain names and ``gains_file``; ``[radio] signing``, ``jitter_s``, ``loss_burst_frames``. Without a ``[radio]`` table the link is
ideal (the followed robot's state every tick); with one, each robot's runtime broadcasts its
state as MAVLink frames over ``firmware_py.hil.world.radio``'s channel and each follower's runtime decodes them
into its ``firmware_py.estimator.leader_predictor``.
``[world]`` ``clock_offset_s``, ``clock_drift_ppm``: each robot's own monotonic clock
(``firmware_py.hil.world.clocks``), one-process full-stack runs only.
"""

from __future__ import annotations

import dataclasses
import math
import tomllib
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Literal

from firmware_py.controllers import FORMATION_CONTROLLERS
from firmware_py.controllers.api import FollowerParams
from firmware_py.controllers.geometry import Formation
from firmware_py.controllers.leader import LeaderGains
from firmware_py.controllers.trajectories import TrajectorySpec
from firmware_py.controllers.vehicle import VehicleModel
from firmware_py.kernel import thesis_robot
from firmware_py.kernel.tables import TableError, load_toml, parse, pop_table
from firmware_py.hil.world.actuators import ActuatorSpread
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

    name: str
    controller: str = "backstepping_nn"
    follows: str = "leader"
    separation_m: float = math.sqrt(4.0 ** 2 + thesis_robot.LENGTH_M ** 2)
    bearing_deg: float = math.degrees(math.atan2(4.0, thesis_robot.LENGTH_M))
    initial_error: InitialError = InitialError()
    formation: Formation = "thesis"
    extra_control: bool = True
    gains_file: str = ""        # a TOML of gains (e.g. the tuner's), relative to this file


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


@dataclass(frozen=True)
class SensorsSpec:
    mode: Literal["truth", "emulated"] = "truth"
    noise_fraction: float = 0.01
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
class WorldSpec:
    """``[world]``: what the world gives each robot beyond its plant and devices, here its own
    monotonic clock (``firmware_py.hil.world.clocks``): each robot's clock offset is drawn from
    the seed uniformly in [0, ``clock_offset_s``], its drift in [-``clock_drift_ppm``,
    +``clock_drift_ppm``] ppm. One-process full-stack runs only (``[sensors] mode = "emulated"``,
    not ``--realtime``); the defaults are one clock shared by every robot."""

    clock_offset_s: float = 0.0
    clock_drift_ppm: float = 0.0

    def clock_keys(self) -> list[str]:
        """The clock keys set to something other than their defaults."""
        return [k for k in ("clock_offset_s", "clock_drift_ppm") if getattr(self, k) != 0.0]


@dataclass(frozen=True)
class NominalSpec:
    """``[nominal]``: the body the controllers are designed with, where it differs from the
    simulated plant (campaigns perturb the plant and keep this). Defaults: [plant]'s values."""

    mass_kg: float | None = None
    length_m: float | None = None
    wheel_radius_m: float | None = None
    steer_tau_s: float | None = None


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
    nominal: NominalSpec = NominalSpec()
    source: str = "<memory>"
    gcs: GcsSpec | None = None
    faults: tuple[FaultSpec, ...] = ()
    world: WorldSpec = WorldSpec()
    actuators: ActuatorSpread = ActuatorSpread()

    def controller_model(self) -> VehicleModel:
        """What every robot's controller knows of its body: [nominal] over [plant], the plant's limits."""
        model = self.plant.nominal_model()
        overrides = {k: v for k, v in dataclasses.asdict(self.nominal).items() if v is not None}
        return dataclasses.replace(model, **overrides)

    def with_controller(self, controller: str) -> "Scenario":
        """The same scenario with every follower on ``controller`` at its default gains."""
        if controller not in FORMATION_CONTROLLERS:
            raise ScenarioError(f"unknown controller {controller!r}")
        gains = FORMATION_CONTROLLERS[controller].Gains()
        return dataclasses.replace(self, followers=tuple(
            dataclasses.replace(f, controller=controller, gains=gains) for f in self.followers))


FAULT_KINDS = ("radio_blackout", "latency_spike", "radio_loss", "leader_spoof", "gps_loss", "imu_loss",
               "encoder_stuck", "encoder_glitch", "actuator_link_loss", "mnav_garbage", "manual_override",
               "process_kill")


@dataclass(frozen=True)
class FaultSpec:
    """A scheduled fault (``[[faults]]``), full-stack HIL only; see ``firmware_py.hil.world.faults``."""

    kind: Literal["radio_blackout", "latency_spike", "radio_loss", "leader_spoof", "gps_loss", "imu_loss",
                  "encoder_stuck", "encoder_glitch", "actuator_link_loss", "mnav_garbage", "manual_override",
                  "process_kill"]              # process_kill: kill -9 and restart the target's process (--realtime)
    start_s: float
    duration_s: float = 1.0
    target: str = ""                   # a robot's name; "": every follower
    loss_fraction: float = 0.3         # radio_loss
    latency_s: float = 0.5             # latency_spike: the extra delay
    rate_hz: float = 20.0              # leader_spoof, encoder_glitch, mnav_garbage: events per second


@dataclass(frozen=True)
class _Top:
    name: str = "scenario"
    duration_s: float = 120.0
    seed: int = 1
    control_rate_hz: float = 50.0
    plant_step_s: float = 0.001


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


def _positive(value: float, where: str) -> None:
    if not value > 0.0:
        raise ScenarioError(f"{where}: must be positive, got {value!r}")


def from_dict(raw: dict[str, Any], source: str = "<memory>") -> Scenario:
    """Validate a parsed TOML document; every problem is a ``ScenarioError`` naming the key."""
    try:
        return _from_dict(raw, source)
    except ScenarioError:
        raise
    except TableError as exc:
        raise ScenarioError(str(exc)) from None


def _from_dict(raw: dict[str, Any], source: str) -> Scenario:
    table = dict(raw)
    plant_t = pop_table(table, "plant", source)
    nominal_t = pop_table(table, "nominal", source)
    radio_t = table.pop("radio", None)
    gcs_t = table.pop("gcs", None)
    world_t = pop_table(table, "world", source)
    actuators_t = pop_table(table, "actuators", source)
    leader_t = pop_table(table, "leader", source)
    sensors_t = pop_table(table, "sensors", source)
    followers_raw = table.pop("followers", [])
    faults_raw = table.pop("faults", [])
    top = parse(_Top, table, source)
    _positive(top.duration_s, f"{source} duration_s")
    _positive(top.control_rate_hz, f"{source} control_rate_hz")
    if not 0.0 < top.plant_step_s <= 0.001:
        raise ScenarioError(f"{source} plant_step_s: must be in (0, 0.001] s, got {top.plant_step_s!r}")
    ratio = (1.0 / top.control_rate_hz) / top.plant_step_s
    if abs(ratio - round(ratio)) > 1e-6:
        raise ScenarioError(f"{source}: the control period 1/{top.control_rate_hz} s must be a whole "
                            f"number of plant steps of {top.plant_step_s} s")

    plant = parse(PlantParams, plant_t, f"{source} [plant]")
    for f in dataclasses.fields(PlantParams):
        if f.name == "actuation_delay_s":
            periods = plant.actuation_delay_s * top.control_rate_hz
            if not (plant.actuation_delay_s >= 0.0 and abs(periods - round(periods)) < 1e-6):
                raise ScenarioError(f"{source} [plant] actuation_delay_s: must be a whole number of control "
                                    f"periods ({1.0 / top.control_rate_hz:g} s), got {plant.actuation_delay_s!r}")
        elif f.name.startswith("friction_") and f.name != "friction_speed_eps_mps":
            if getattr(plant, f.name) < 0.0:
                raise ScenarioError(f"{source} [plant] {f.name}: must not be negative")
        else:
            _positive(getattr(plant, f.name), f"{source} [plant] {f.name}")

    leader = parse(LeaderSpec, leader_t, f"{source} [leader]")
    _positive(leader.speed_mps, f"{source} [leader] speed_mps")
    if leader.trajectory == "waypoints" and not leader.waypoints:
        raise ScenarioError(f"{source} [leader] waypoints: trajectory 'waypoints' needs [[x_m, y_m], ...]")
    min_radius = plant.length_m / math.tan(plant.steer_limit_rad)
    if leader.trajectory in ("circle", "figure8", "waypoints") and leader.radius_m < min_radius:
        raise ScenarioError(f"{source} [leader] radius_m: {leader.radius_m} m is tighter than the robot can "
                            f"turn ({min_radius:.2f} m at the steering limit)")

    nominal = parse(NominalSpec, nominal_t, f"{source} [nominal]")
    for name, value in dataclasses.asdict(nominal).items():
        if value is not None:
            _positive(value, f"{source} [nominal] {name}")
    radio = None
    if radio_t is not None:
        if not isinstance(radio_t, dict):
            raise ScenarioError(f"{source} radio: expected a table")
        radio = parse(RadioSpec, radio_t, f"{source} [radio]")
        _positive(radio.rate_hz, f"{source} [radio] rate_hz")
        if radio.latency_s < 0.0:
            raise ScenarioError(f"{source} [radio] latency_s: must not be negative")
        if not 0.0 <= radio.loss_fraction < 1.0:
            raise ScenarioError(f"{source} [radio] loss_fraction: must be in [0, 1)")
        if not radio.jitter_s >= 0.0:
            raise ScenarioError(f"{source} [radio] jitter_s: must not be negative")
        if not radio.loss_burst_frames >= 1.0:
            raise ScenarioError(f"{source} [radio] loss_burst_frames: must be at least 1 (frames)")
        if radio.loss_burst_frames > 1.0:
            try:
                burst_transitions(radio.loss_fraction, radio.loss_burst_frames)
            except ValueError as e:
                raise ScenarioError(f"{source} [radio] {e}") from None

    gcs = None
    if gcs_t is not None:
        if not isinstance(gcs_t, dict):
            raise ScenarioError(f"{source} gcs: expected a table")
        gcs = parse(GcsSpec, gcs_t, f"{source} [gcs]")
        if not gcs.url:
            raise ScenarioError(f"{source} [gcs] url: required (e.g. \"udpout:127.0.0.1:14550\")")

    sensors = parse(SensorsSpec, sensors_t, f"{source} [sensors]")
    for key in ("gps_profile", "gps_epochs"):
        if sensors.mode == "truth" and key in sensors_t:
            raise ScenarioError(f"{source} [sensors] {key}: applies to mode = 'emulated' only")
    if not 0.0 <= sensors.noise_fraction <= 1.0:
        raise ScenarioError(f"{source} [sensors] noise_fraction: must be in [0, 1]")

    if not isinstance(followers_raw, list):
        raise ScenarioError(f"{source} followers: expected [[followers]] tables")
    followers: list[FollowerSpec] = []
    names = {"leader"}
    for i, ft in enumerate(followers_raw):
        where = f"{source} [[followers]] #{i + 1}"
        if not isinstance(ft, dict):
            raise ScenarioError(f"{where}: expected a table")
        ft = dict(ft)
        gains_t = pop_table(ft, "gains", where)
        spec = parse(FollowerTable, ft, where)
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
        _positive(spec.separation_m, f"{where} separation_m")
        module = FORMATION_CONTROLLERS[spec.controller]
        if spec.gains_file:
            gains_t = {**_gains_file(spec.gains_file, source, where), **gains_t}
        gains = parse(module.Gains, gains_t, f"{where} [followers.gains]")
        if spec.controller == "sdre_nn":
            gains = dataclasses.replace(gains, extra_control=spec.extra_control)
        try:
            module.check(FollowerParams(plant.nominal_model(), gains, spec.formation))
        except ValueError as exc:
            raise ScenarioError(f"{where} [followers.gains]: {exc}") from None
        names.add(spec.name)
        followers.append(FollowerSpec(spec.name, spec.controller, spec.follows, spec.separation_m,
                                      spec.bearing_deg, spec.initial_error, spec.formation, gains))
    if not followers:
        raise ScenarioError(f"{source}: a scenario needs at least one [[followers]] table")
    if not isinstance(faults_raw, list):
        raise ScenarioError(f"{source} faults: expected [[faults]] tables")
    faults = []
    for i, ft in enumerate(faults_raw):
        where = f"{source} [[faults]] #{i + 1}"
        if not isinstance(ft, dict):
            raise ScenarioError(f"{where}: expected a table")
        fault = parse(FaultSpec, dict(ft), where)
        if fault.start_s < 0.0 or not fault.duration_s > 0.0:
            raise ScenarioError(f"{where}: start_s must be >= 0 and duration_s > 0")
        if fault.target and fault.target not in names:
            raise ScenarioError(f"{where} target: no robot {fault.target!r}")
        if fault.kind == "process_kill" and not fault.target:
            raise ScenarioError(f"{where} target: process_kill needs the robot whose process to kill")
        if not 0.0 < fault.loss_fraction <= 1.0 or fault.latency_s < 0.0 or not fault.rate_hz > 0.0:
            raise ScenarioError(f"{where}: loss_fraction in (0, 1], latency_s >= 0, rate_hz > 0")
        faults.append(fault)
    if faults and sensors.mode != "emulated":
        raise ScenarioError(f"{source} [[faults]]: fault injection needs [sensors] mode = \"emulated\" "
                            f"(the faults act on the devices and the radio of the full stack)")
    world = parse(WorldSpec, world_t, f"{source} [world]")
    if not (math.isfinite(world.clock_offset_s) and world.clock_offset_s >= 0.0):
        raise ScenarioError(f"{source} [world] clock_offset_s: must be a finite number of seconds >= 0, "
                            f"got {world.clock_offset_s!r}")
    if not (math.isfinite(world.clock_drift_ppm) and 0.0 <= world.clock_drift_ppm < 1e6):
        raise ScenarioError(f"{source} [world] clock_drift_ppm: must be in [0, 1e6) ppm, got {world.clock_drift_ppm!r}")
    if sensors.mode != "emulated" and world.clock_keys():
        raise ScenarioError(f"{source} [world] {', '.join(world.clock_keys())}: the robots' own clocks act only in "
                            f"one-process full-stack runs ([sensors] mode = \"emulated\", not --realtime)")
    actuators = parse(ActuatorSpread, actuators_t, f"{source} [actuators]")
    for key in ("steer_trim_rad", "steer_gain_error", "drive_gain_error", "drive_deadband", "servo_frame_s"):
        value = getattr(actuators, key)
        if not 0.0 <= value < (1.0 if key.endswith(("error", "deadband")) else math.inf):
            raise ScenarioError(f"{source} [actuators] {key}: must be >= 0"
                                + (" and < 1" if key.endswith(("error", "deadband")) else "") + f", got {value!r}")
    if actuators_t and sensors.mode != "emulated":
        raise ScenarioError(f"{source} [actuators]: the ESC and servo act on the Maestro's pulses, which only the "
                            f"full stack has ([sensors] mode = \"emulated\")")
    return Scenario(top.name, top.duration_s, top.seed, top.control_rate_hz, top.plant_step_s, plant,
                    leader, tuple(followers), sensors, radio, nominal, source, gcs, tuple(faults), world, actuators)


def load(path: str | Path) -> Scenario:
    return from_dict(load_toml(path, ScenarioError, "scenario"), str(path))
