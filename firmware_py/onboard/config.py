"""The robot's configuration: one TOML file per robot (``deploy/robot.toml`` is the thesis
robot's), read strictly (``firmware_py.kernel.tables``: an unknown key, a wrong type or a value out
of its range is an error naming the file, the table and the key) into frozen tables.

Tables: ``[robot]`` identity and start state; ``[devices]`` the transports by URL;
``[vehicle]`` the body and its actuator limits; ``[calibration]`` the PWM channels and the
encoder; ``[estimator]`` navigation-filter settings; ``[controller]`` (+ ``[controller.gains]``
by the controller's own gain names) the formation controller and setpoint; ``[leader]``
(+ ``[leader.gains]``) the leader's trajectory; ``[link]`` broadcast rate, signing key file,
the followed robot's timing (one-way with a latency floor, or TIMESYNC at a rate), telemetry rates; ``[failsafe]`` timeouts and resume rules; ``[loop]`` rates and real-time
settings; ``[recorder]``; ``[params]`` the parameter overrides file.

The parameter registry is built from it (``RobotSpec``): what the base station changes is
persisted in ``[params] file`` and loaded over the config at the next start.
"""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass
from pathlib import Path
from typing import Any, ClassVar, Literal
from urllib.parse import urlparse

from firmware_py.controllers import CONTROLLER_NAMES, FORMATION_CONTROLLERS, trajectories
from firmware_py.controllers.api import FollowerParams
from firmware_py.controllers.geometry import FORMATIONS
from firmware_py.controllers.leader import LeaderGains
from firmware_py.controllers.vehicle import VehicleModel
from firmware_py.drivers.pwm.actuator import CalibrationError, ChannelCalibration
from firmware_py.onboard.link.telemetry import TELEMETRY_BUDGET_BYTES_PER_S, TelemetryRates, load_bytes_per_s
from firmware_py.estimator.nav_filter import NavConfig
from firmware_py.onboard.loop import RealtimeSettings
from firmware_py.kernel.messages import FormationSetpoint
from firmware_py.onboard import robot_params
from firmware_py.onboard.params import parse_gains
from firmware_py.onboard.commissioning import CommissioningTable
from firmware_py.onboard.modes import MODES, FailsafeConfig
from firmware_py.onboard.robot import ORIGIN, RobotSpec
from firmware_py.kernel.tables import Rule, TableError, load_toml, name_field, parse, pop_table, positive, ranged
from firmware_py.kernel import files, thesis_robot

SCHEMES = ("serial", "pty", "sim", "replay", "evdev", "udpout", "udpin")


class ConfigError(TableError):
    """A robot configuration that cannot be run; the message names the file and the key."""


@dataclass(frozen=True)
class RobotTable:
    name: str = name_field("robot")
    system_id: int = ranged(1, 1, 254)        # 255 is the base station's
    role: Literal["leader", "follower"] = "follower"
    origin: tuple[float, float, float] = ORIGIN       # the fleet's local frame: lat deg, lon deg, alt m
    start_mode: Literal[tuple(MODES)] = "stop"   # type: ignore[misc]  # a mode of the modes table
    start_armed: bool = False
    start_pose: tuple[float, ...] = ()                # x m, y m, heading rad: a known start (no GPS, indoors)


@dataclass(frozen=True)
class DevicesTable:
    mnav: str = "serial:///dev/mnav?baud=38400"
    mnav_run_baud: int = positive(57600)
    mnav_startup: bool = True                 # send scaled mode, sample rate and the baud switch
    encoder: str = "evdev:///dev/input/wheel_encoder"
    pwm: str = "serial:///dev/maestro?baud=115200"
    pwm_protocol: Literal["maestro", "ssc32", "mnav-ss"] = "maestro"
    radio: str = "serial:///dev/modem?baud=115200"
    gcs: str = ""                             # a separate base-station link; "": the radio carries it


@dataclass(frozen=True)
class VehicleTable:
    mass_kg: float = positive(thesis_robot.MASS_KG, 1e5)
    length_m: float = positive(thesis_robot.LENGTH_M, 50.0)
    wheel_radius_m: float = positive(thesis_robot.WHEEL_RADIUS_M, 5.0)
    steer_tau_s: float = positive(thesis_robot.STEER_TAU_S, 5.0)
    steer_limit_rad: float = positive(thesis_robot.STEER_LIMIT_RAD, 1.5)
    drive_torque_limit_n_m: float = positive(thesis_robot.DRIVE_TORQUE_LIMIT_N_M, 1e6)
    steer_rate_limit_radps: float = positive(thesis_robot.STEER_RATE_LIMIT_RADPS, 100.0)
    actuation_latency_s: float = ranged(thesis_robot.ACTUATION_LATENCY_S, 0.0, 0.5)   # a command to the wheels, as commissioning measures it
    # the resistance to motion the laws assume (controllers.vehicle): the thesis's by default
    rolling_resistance_n: float = ranged(thesis_robot.FRICTION_REAR_N + thesis_robot.FRICTION_FRONT_N, 0.0, 1e6)
    lateral_resistance_n: float = ranged(thesis_robot.FRICTION_LATERAL_N, 0.0, 1e6)
    viscous_resistance_n_per_mps: float = ranged(0.0, 0.0, 1e6)
    # true: measure the steering's latency and servo time constant while driving and use them in
    # place of actuation_latency_s and steer_tau_s (``estimator.actuator_id``); off by default: it
    # holds the neural laws where an unmeasured latency loses them, and costs the SDRE laws
    # accuracy on a plant with tire slip, whose yaw lag it takes for latency (docs/estimator.md, "The
    # steering actuator")
    identify_actuation: bool = False


@dataclass(frozen=True)
class CalibrationTable:
    """The PWM channels' pulse widths (measure neutral and end points on the robot) and the
    wheel encoder. The steering's slew is the command guard's ([vehicle]
    steer_rate_limit_radps), not the map's."""

    drive: ChannelCalibration = ChannelCalibration(0, 1500.0, 1000.0, 2000.0, 1, 25.0)
    steering: ChannelCalibration = ChannelCalibration(1, 1500.0, 1100.0, 1900.0, 1, 0.0)
    encoder_counts_per_rev: int = ranged(2000, 1, 10_000_000)
    speed_window_s: float = positive(0.02, 10.0)
    encoder_edge_latency_s: float = ranged(0.001, 0.0, 1.0)     # an edge reaches the reader at least this late (the rest is measured)


@dataclass(frozen=True)
class ControllerTable:
    name: Literal[CONTROLLER_NAMES] = "sdre"   # type: ignore[valid-type]  # one of the registry's names
    formation: Literal[FORMATIONS] = "thesis"   # type: ignore[valid-type]
    follows_system_id: int = ranged(1, *robot_params.SYSTEM_ID_RANGE)
    separation_m: float = ranged(4.0774, *FormationSetpoint.SEPARATION_RANGE_M)
    bearing_deg: float = ranged(78.8199, *FormationSetpoint.BEARING_RANGE_DEG)
    leash_m: float = ranged(RobotSpec.leash_m, *robot_params.LEASH_RANGE_M)        # FORM_LEASH_M: the farthest point the laws are asked to reach; 0: off


@dataclass(frozen=True)
class LinkTable:
    broadcast_rate_hz: float = ranged(20.0, *robot_params.BROADCAST_RANGE_HZ)           # own-state FOLLOW_TARGET; 0 when nobody follows this robot
    signing_key_file: str = ""                # 64 hex characters; "": unsigned
    latency_floor_s: float = ranged(0.01, 0.0, 1.0)             # the modem's smallest latency (the leader predictor, one_way)
    # how the followed robot's clock maps to ours: TIMESYNC round trips (one-way with the latency
    # floor until the first fit, and when the followed robot does not answer them)
    leader_timing: Literal["one_way", "timesync"] = "timesync"
    timesync_rate_hz: float = ranged(1.0, 0.0, 10.0)             # TIMESYNC requests to the followed robot (leader_timing = timesync)
    tlog_dir: str = ""                        # telemetry logs; "": none
    telemetry: TelemetryRates = TelemetryRates()
    # the most the telemetry streams may send a second (signed frames, full payloads): what
    # SET_MESSAGE_INTERVAL and REQUEST_DATA_STREAM may raise them to
    telemetry_budget_bytes_per_s: float = positive(TELEMETRY_BUDGET_BYTES_PER_S, 100_000.0)

    RULES: ClassVar[tuple[Rule, ...]] = (
        Rule("telemetry_budget_bytes_per_s", "the [link.telemetry] rates must fit in it",
             lambda t: load_bytes_per_s(dataclasses.asdict(t.telemetry), True) <= t.telemetry_budget_bytes_per_s),)


@dataclass(frozen=True)
class LoopTable:
    control_rate_hz: float = positive(50.0, 1000.0)
    # the MNAV and the links are read this often: off any multiple of the MNAV's 50 Hz, so that
    # the reads sweep the frame period and the frames' send times are found (drivers.mnav.timing)
    sensor_rate_hz: float = positive(210.0, 5000.0)
    realtime_priority: int = ranged(0, 0, 99)                # SCHED_FIFO 1..99; 0: normal
    cpus: tuple[int, ...] = ()
    lock_memory: bool = False


@dataclass(frozen=True)
class RecorderTable:
    enabled: bool = True
    directory: str = "/var/lib/firmware_py/log"
    flush_interval_s: float = ranged(0.5, 0.0, 3600.0)
    fsync_interval_s: float = ranged(5.0, 0.0, 86400.0)
    rotate_mb: float = positive(64.0, 1_000_000.0)


@dataclass(frozen=True)
class ParamsTable:
    file: str = "/var/lib/firmware_py/params.toml"     # "": changes are not persisted
    mission_file: str = "/var/lib/firmware_py/mission.json"   # the leader's uploaded mission, loaded at start; "": not kept


@dataclass(frozen=True)
class RobotConfig:
    robot: RobotTable
    devices: DevicesTable
    vehicle: VehicleTable
    calibration: CalibrationTable
    estimator: NavConfig
    controller: ControllerTable
    gains: Any
    leader: trajectories.TrajectorySpec
    leader_gains: LeaderGains
    link: LinkTable
    failsafe: FailsafeConfig
    loop: LoopTable
    recorder: RecorderTable
    params: ParamsTable
    commissioning: CommissioningTable = CommissioningTable()
    source: str = "<memory>"
    raw: Any = None                          # the tables as read (the recorder keeps them, for replay)

    @property
    def model(self) -> VehicleModel:
        return vehicle_model(self.vehicle)

    @property
    def realtime(self) -> RealtimeSettings:
        return RealtimeSettings(self.loop.realtime_priority, self.loop.cpus, self.loop.lock_memory)

    def trajectory(self) -> trajectories.Trajectory:
        return self.leader.build(self.vehicle.length_m)

    def signing_key(self) -> bytes | None:
        return read_key(self.link.signing_key_file, f"{self.source} [link] signing_key_file") \
            if self.link.signing_key_file else None

    def robot_spec(self, **overrides) -> RobotSpec:
        from firmware_py.estimator.leader_predictor import PredictorConfig
        r, c = self.robot, self.controller
        spec = RobotSpec(
            r.name, r.system_id, r.role, self.model, self.vehicle.steer_rate_limit_radps, self.loop.control_rate_hz,
            r.origin, actuation_latency_s=self.vehicle.actuation_latency_s, controller=c.name, gains=self.gains, formation=c.formation,
            setpoint=FormationSetpoint.from_degrees(c.separation_m, c.bearing_deg), leash_m=c.leash_m,
            follows_system_id=c.follows_system_id,
            predictor=PredictorConfig(self.vehicle.length_m, latency_floor_s=self.link.latency_floor_s,
                                      timing=self.link.leader_timing),
            trajectory=self.trajectory() if r.role == "leader" else None, leader_gains=self.leader_gains,
            leader_rate_hz=self.link.broadcast_rate_hz, timesync_rate_hz=self.link.timesync_rate_hz,
            telemetry=self.link.telemetry, telemetry_budget_bytes_per_s=self.link.telemetry_budget_bytes_per_s,
            signing_key=self.signing_key(),
            params_file=Path(self.params.file) if self.params.file else None,
            mission_file=Path(self.params.mission_file) if self.params.mission_file else None,
            route_spec=self.leader if r.role == "leader" else None, start_mode=r.start_mode,
            start_armed=r.start_armed, failsafe=self.failsafe, commissioning=self.commissioning)
        return dataclasses.replace(spec, **overrides)


def read_key(path: str | Path, where: str) -> bytes:
    """A fleet signing key (``kernel.files.read_key``); ConfigError naming ``where`` if the
    file cannot be used."""
    try:
        return files.read_key(path)
    except files.KeyFileError as exc:
        raise ConfigError(f"{where}: {exc}") from None


def _url(url: str, where: str, required: bool = True) -> None:
    if not url and not required:
        return
    scheme = urlparse(url).scheme
    if scheme not in SCHEMES:
        raise ConfigError(f"{where}: {url!r} is not a transport URL ({', '.join(s + ':' for s in SCHEMES)})")


def from_dict(raw: dict[str, Any], source: str = "<memory>") -> RobotConfig:
    try:
        return dataclasses.replace(_from_dict(dict(raw), source), raw=raw)
    except ConfigError:
        raise
    except (TableError, CalibrationError) as exc:
        raise ConfigError(str(exc)) from None


# The config's tables and what each is parsed into: the one list (from_dict and the generated
# reference, docs/robot-config.md, both read it). [controller.gains] is the chosen controller's
# Gains (docs/parameters.md lists every controller's).
TABLES: dict[str, type] = {
    "robot": RobotTable, "devices": DevicesTable, "vehicle": VehicleTable, "calibration": CalibrationTable,
    "estimator": NavConfig, "controller": ControllerTable, "leader": trajectories.TrajectorySpec,
    "leader.gains": LeaderGains, "link": LinkTable, "failsafe": FailsafeConfig, "loop": LoopTable,
    "recorder": RecorderTable, "params": ParamsTable, "commissioning": CommissioningTable,
}




def _from_dict(table: dict[str, Any], source: str) -> RobotConfig:
    robot_t, devices_t = pop_table(table, "robot", source), pop_table(table, "devices", source)
    vehicle_t, cal_t = pop_table(table, "vehicle", source), pop_table(table, "calibration", source)
    est_t, ctrl_t = pop_table(table, "estimator", source), pop_table(table, "controller", source)
    leader_t, link_t = pop_table(table, "leader", source), pop_table(table, "link", source)
    fs_t, loop_t = pop_table(table, "failsafe", source), pop_table(table, "loop", source)
    rec_t, params_t = pop_table(table, "recorder", source), pop_table(table, "params", source)
    comm_t = pop_table(table, "commissioning", source)
    if table:
        raise ConfigError(f"{source}: unknown table or key {sorted(table)[0]!r}")
    robot = parse(TABLES["robot"], robot_t, f"{source} [robot]")
    if robot.start_pose and len(robot.start_pose) != 3:
        raise ConfigError(f"{source} [robot] start_pose: [x_m, y_m, heading_rad], got {list(robot.start_pose)}")
    devices = parse(TABLES["devices"], devices_t, f"{source} [devices]")
    for key in ("mnav", "encoder", "pwm", "radio"):
        _url(getattr(devices, key), f"{source} [devices] {key}")
    _url(devices.gcs, f"{source} [devices] gcs", required=False)
    vehicle = parse(TABLES["vehicle"], vehicle_t, f"{source} [vehicle]")
    try:
        calibration = parse(TABLES["calibration"], cal_t, f"{source} [calibration]")
    except CalibrationError as exc:
        raise ConfigError(f"{source} [calibration]: {exc}") from None
    if calibration.drive.channel == calibration.steering.channel:
        raise ConfigError(f"{source} [calibration] steering.channel: the same channel as drive ({calibration.drive.channel})")
    for key in ("wheelbase_m", "lever_m", "steer_tau_s", "steer_limit_rad"):
        if key in est_t:
            raise ConfigError(f"{source} [estimator] {key}: set by [vehicle] (the filter uses the body's own figures)")
    v = vehicle
    estimator = parse(TABLES["estimator"], {"wheelbase_m": v.length_m, "lever_m": 0.5 * v.length_m, "steer_tau_s": v.steer_tau_s,
                                  "steer_limit_rad": v.steer_limit_rad, **est_t}, f"{source} [estimator]")
    gains_t = pop_table(ctrl_t, "gains", f"{source} [controller]")
    controller = parse(TABLES["controller"], ctrl_t, f"{source} [controller]")
    module = FORMATION_CONTROLLERS[controller.name]
    gains = parse_gains(module.Gains, gains_t, f"{source} [controller.gains]")
    model = vehicle_model(v)
    try:
        module.check(FollowerParams.configured(model, gains, controller.formation))
    except ValueError as exc:
        raise ConfigError(f"{source} [controller]: {exc}") from None
    if robot.role == "follower" and controller.follows_system_id == robot.system_id:
        raise ConfigError(f"{source} [controller] follows_system_id = {controller.follows_system_id}: the robot "
                          f"{robot_params.FOLLOW_ITSELF} (its [robot] system_id)")
    lgains_t = pop_table(leader_t, "gains", f"{source} [leader]")
    leader = parse(TABLES["leader"], leader_t, f"{source} [leader]")
    leader_gains = parse_gains(TABLES["leader.gains"], lgains_t, f"{source} [leader.gains]")
    link = parse(TABLES["link"], link_t, f"{source} [link]")
    failsafe = parse(TABLES["failsafe"], fs_t, f"{source} [failsafe]")
    loop = parse(TABLES["loop"], loop_t, f"{source} [loop]")
    recorder = parse(TABLES["recorder"], rec_t, f"{source} [recorder]")
    params = parse(TABLES["params"], params_t, f"{source} [params]")
    commissioning = parse(TABLES["commissioning"], comm_t, f"{source} [commissioning]")
    if robot.start_mode == "commission" and not (commissioning.radius_m > 0.0 and commissioning.speed_mps > 0.0):
        raise ConfigError(f"{source} [robot] start_mode: \"commission\" needs the area: [commissioning] radius_m "
                          f"and speed_mps")
    cfg = RobotConfig(robot, devices, vehicle, calibration, estimator, controller, gains, leader, leader_gains, link,
                      failsafe, loop, recorder, params, commissioning, source)
    if link.signing_key_file:
        cfg.signing_key()                     # readable and well formed, now rather than at the first frame
    return cfg


# What a commissioning fragment may set: the robot's body, its channels and its filter's GPS
FRAGMENT_TABLES = ("vehicle", "calibration", "estimator")


def with_fragment(raw: dict[str, Any]) -> tuple[dict[str, Any], str | None]:
    """``raw`` with its commissioning fragment (``[commissioning] fragment``) over it, when the
    file exists (its tables' keys replace the config's), and the fragment's path (None: none).
    A fragment that sets anything but ``FRAGMENT_TABLES`` is a ConfigError naming its file."""
    comm_t = raw.get("commissioning", {})
    path = comm_t.get("fragment", CommissioningTable.fragment) if isinstance(comm_t, dict) else ""
    if not isinstance(path, str) or not path or not Path(path).is_file():
        return raw, None
    frag = load_toml(path, ConfigError, "commissioning fragment")
    out = dict(raw)
    for name, table in frag.items():
        if name not in FRAGMENT_TABLES or not isinstance(table, dict):
            raise ConfigError(f"{path}: [{name}] is not a commissioning table ({', '.join(FRAGMENT_TABLES)})")
        merged = dict(out.get(name, {}))
        for key, value in table.items():
            if isinstance(value, dict):
                merged[key] = {**merged.get(key, {}), **value}
            else:
                merged[key] = value
        out[name] = merged
    return out, path


def load(path: str | Path) -> RobotConfig:
    """The robot's configuration at ``path``, with its commissioning fragment over it (a
    value the fragment gives that the tables refuse is an error naming the config and the key)."""
    return at_start(load_toml(path, ConfigError, "config"), str(path))


def at_start(raw: dict[str, Any], source: str) -> RobotConfig:
    """The configuration a robot starts with from ``raw``: its commissioning fragment over it."""
    raw, fragment = with_fragment(raw)
    return from_dict(raw, source if fragment is None else f"{source} (with {fragment})")


def vehicle_model(v: VehicleTable) -> VehicleModel:
    """What a robot's laws know of its body and actuators: its ``[vehicle]`` table."""
    return VehicleModel(v.mass_kg, v.length_m, v.wheel_radius_m, v.steer_tau_s, v.steer_limit_rad,
                        v.drive_torque_limit_n_m, v.steer_rate_limit_radps, v.rolling_resistance_n,
                        v.lateral_resistance_n, v.viscous_resistance_n_per_mps)
