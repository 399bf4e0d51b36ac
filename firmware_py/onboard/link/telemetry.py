"""Telemetry to the base station: a robot's status -> MAVLink messages, on a schedule that
fits the modem. Pure: the runtime hands in a ``Status`` snapshot and the time.

Streams and default rates (``TelemetryRates``, a robot's ``[link] telemetry``; each a parameter,
``SR0_<STREAM>``, that SET_MESSAGE_INTERVAL and REQUEST_DATA_STREAM set too, within the
robot's telemetry budget; the link budget in docs/base-station.md is computed from these and
measured in HIL):

| stream | messages | Hz |
|---|---|---:|
| heartbeat | HEARTBEAT (ground rover; Rover's mode numbers; armed flag; MAV_STATE) | 1 |
| sys_status | SYS_STATUS (sensors present / enabled / healthy, loop load, link drop rate); MISSION_CURRENT while a mission is flown | 1 |
| attitude | ATTITUDE (level; yaw and yaw rate in NED) | 1 |
| position | GLOBAL_POSITION_INT (the fleet's origin + the local estimate) | 2 |
| gps_raw | GPS_RAW_INT (the receiver's last fix as the MNAV reports it: position, velocity; 3D while fixes come within the GPS timeout, else no fix; satellites and accuracy unknown: the MNAV does not report them) | 1 |
| local_position | LOCAL_POSITION_NED (north, east of the local frame) | 1 |
| formation | NAMED_VALUE_FLOAT SEP_ERR (m), BEAR_ERR (deg) | 1 |
| body_errors | DEBUG_VECT BODY_ERR: e1, e2 (m), e3 (rad), the formation error in the follower's frame | 1 |
| internals | DEBUG_VECT CTRL: drive torque (N m), steering command (rad), one controller internal | 1 |
| leader_link | DEBUG_VECT LDR_LINK: age of the followed robot's state (s), its rate (Hz), loss (%) | 1 |

Three values per DEBUG_VECT frame (42 bytes) rather than three NAMED_VALUE_FLOATs (90): the
modem is the budget. The separation and bearing errors, the two numbers an operator
watches, stay NAMED_VALUE_FLOATs that any ground station lists by name.

Events go out as STATUSTEXT (``statustext``), at once. HOME_POSITION (``home_position``) goes
out when the home is set (the first fix, or MAV_CMD_DO_SET_HOME) and when a ground station
asks (MAV_CMD_GET_HOME_POSITION, MAV_CMD_REQUEST_MESSAGE).
"""

from __future__ import annotations

import math
from dataclasses import dataclass, fields

from firmware_py.kernel import geodesy
from firmware_py.onboard.modes import MODES
from firmware_py.drivers.radio.mavlink import MAV
from firmware_py.kernel.angles import wrap_angle
from firmware_py.kernel.messages import DriveCommand, GpsFix, VehicleState
from firmware_py.kernel.tables import ranged

MAX_RATE_HZ = 50.0                 # a telemetry stream's fastest (the control rate)
# the most a robot's telemetry may send a second by default: a leader and three followers at
# it, with the leader's 20 Hz state, fill under three quarters of a 115.2 kbit/s modem
TELEMETRY_BUDGET_BYTES_PER_S = 1500.0

# SYS_STATUS sensor bits this robot has
SENSOR_GYRO = MAV.MAV_SYS_STATUS_SENSOR_3D_GYRO
SENSOR_ACCEL = MAV.MAV_SYS_STATUS_SENSOR_3D_ACCEL
SENSOR_MAG = MAV.MAV_SYS_STATUS_SENSOR_3D_MAG
SENSOR_GPS = MAV.MAV_SYS_STATUS_SENSOR_GPS
SENSOR_MOTORS = MAV.MAV_SYS_STATUS_SENSOR_MOTOR_OUTPUTS
SENSOR_RC = MAV.MAV_SYS_STATUS_SENSOR_RC_RECEIVER
SENSOR_AHRS = MAV.MAV_SYS_STATUS_AHRS
SENSOR_XY_CONTROL = MAV.MAV_SYS_STATUS_SENSOR_XY_POSITION_CONTROL
SENSOR_GEOFENCE = MAV.MAV_SYS_STATUS_GEOFENCE          # no fence: never present, never breached (healthy)
SENSOR_PREARM = MAV.MAV_SYS_STATUS_PREARM_CHECK        # the pre-arm checks (ARMING_CHECK): healthy when they pass
GPS_UNKNOWN_ACCURACY = 65535                           # GPS_RAW_INT's eph, epv, cog when unknown
GPS_UNKNOWN_SATELLITES = 255


@dataclass(frozen=True)
class TelemetryRates:
    """Each stream's rate to the base station, Hz (0: off); the messages each carries and
    what they cost are ``STREAM_MESSAGES``'."""

    heartbeat: float = ranged(1.0, 0.0, MAX_RATE_HZ)
    sys_status: float = ranged(1.0, 0.0, MAX_RATE_HZ)
    attitude: float = ranged(1.0, 0.0, MAX_RATE_HZ)
    position: float = ranged(2.0, 0.0, MAX_RATE_HZ)
    gps_raw: float = ranged(1.0, 0.0, MAX_RATE_HZ)
    local_position: float = ranged(1.0, 0.0, MAX_RATE_HZ)
    formation: float = ranged(1.0, 0.0, MAX_RATE_HZ)
    body_errors: float = ranged(1.0, 0.0, MAX_RATE_HZ)
    internals: float = ranged(1.0, 0.0, MAX_RATE_HZ)
    leader_link: float = ranged(1.0, 0.0, MAX_RATE_HZ)


@dataclass(frozen=True)
class Status:
    """What the base station is told of one robot at one instant."""

    t_us: int                          # the robot's own clock (time since boot)
    mode: str                          # stop | manual | leader | follower
    armed: bool
    system_status: int                 # MAV_STATE_*
    sensors_present: int = 0
    sensors_enabled: int = 0
    sensors_healthy: int = 0
    load_permille: int = 0             # loop time / period
    drop_rate_permille: int = 0        # link loss
    comm_errors: int = 0
    state: VehicleState | None = None  # the robot's estimate
    formation: tuple[float, float, float, float, float] | None = None   # sep err m, bearing err deg, e1, e2, e3
    command: DriveCommand | None = None            # the guarded command of the last control tick
    internal: float = math.nan          # one controller internal (e.g. the network's weight norm)
    leader_link: tuple[float, float, float] | None = None   # age s, rate Hz, loss %
    gps: GpsFix | None = None           # the receiver's last fix
    gps_ok: bool = False                # ... and whether fixes still come (within the GPS timeout)
    mission: tuple[int, int] | None = None   # the waypoint flown to, the mission's item count (MISSION_CURRENT)


STREAMS: tuple[str, ...] = tuple(f.name for f in fields(TelemetryRates))
# each stream's messages (id, how many a time): what SET_MESSAGE_INTERVAL names, what it costs
STREAM_MESSAGES: dict[str, tuple[tuple[int, int], ...]] = {
    "heartbeat": ((MAV.MAVLINK_MSG_ID_HEARTBEAT, 1),),
    "sys_status": ((MAV.MAVLINK_MSG_ID_SYS_STATUS, 1), (MAV.MAVLINK_MSG_ID_MISSION_CURRENT, 1)),
    "attitude": ((MAV.MAVLINK_MSG_ID_ATTITUDE, 1),), "position": ((MAV.MAVLINK_MSG_ID_GLOBAL_POSITION_INT, 1),),
    "gps_raw": ((MAV.MAVLINK_MSG_ID_GPS_RAW_INT, 1),), "local_position": ((MAV.MAVLINK_MSG_ID_LOCAL_POSITION_NED, 1),),
    "formation": ((MAV.MAVLINK_MSG_ID_NAMED_VALUE_FLOAT, 2),), "body_errors": ((MAV.MAVLINK_MSG_ID_DEBUG_VECT, 1),),
    "internals": ((MAV.MAVLINK_MSG_ID_DEBUG_VECT, 1),), "leader_link": ((MAV.MAVLINK_MSG_ID_DEBUG_VECT, 1),),
}
# REQUEST_DATA_STREAM's groups (ArduPilot's SRn_ groups) as this robot's streams
DATA_STREAMS: dict[int, tuple[str, ...]] = {
    MAV.MAV_DATA_STREAM_ALL: tuple(n for n in STREAMS if n != "heartbeat"),
    MAV.MAV_DATA_STREAM_EXTENDED_STATUS: ("sys_status", "gps_raw"),
    MAV.MAV_DATA_STREAM_POSITION: ("position", "local_position"),
    MAV.MAV_DATA_STREAM_EXTRA1: ("attitude",),
    MAV.MAV_DATA_STREAM_EXTRA3: ("formation", "body_errors", "internals", "leader_link"),
}
FRAME_OVERHEAD_BYTES = 12          # a MAVLink 2 frame's header and checksum ...
SIGNATURE_BYTES = 13               # ... and its signature when the fleet signs
RATE_PARAM_PREFIX = "SR0_"         # SR0_<STREAM>: each stream's rate to the base station, Hz


_PARAM_NAMES = {"local_position": "LOCAL_POS", "body_errors": "BODY_ERR"}   # (16 characters at most)


def stream_param(stream: str) -> str:
    """The parameter of ``stream``'s rate, SR0_<STREAM>."""
    return RATE_PARAM_PREFIX + _PARAM_NAMES.get(stream, stream.upper())


def param_stream(name: str) -> str:
    """The stream whose rate the parameter ``name`` is."""
    return next(n for n in STREAMS if stream_param(n) == name)


def streams_of(message_id: int) -> tuple[str, ...]:
    """The streams that carry message ``message_id``."""
    return tuple(n for n, msgs in STREAM_MESSAGES.items() if any(i == message_id for i, _ in msgs))


def load_bytes_per_s(rates: dict[str, float], signed: bool) -> float:
    """At most what streams at ``rates`` (Hz by stream) send a second: each message's full
    payload (MAVLink 2 trims trailing zeros: the frames are this or shorter)."""
    total = 0.0
    for stream, hz in rates.items():
        for msg_id, count in STREAM_MESSAGES[stream]:
            size = MAV.mavlink_map[msg_id].unpacker.size + FRAME_OVERHEAD_BYTES + (SIGNATURE_BYTES if signed else 0)
            total += hz * count * size
    return total


class Schedule:
    """Absolute deadlines per stream; a stream falling more than a period behind skips
    ahead instead of bursting. A rate changes at once (``set_rate``; 0: off)."""

    def __init__(self, rates: TelemetryRates, t0_us: int = 0) -> None:
        self.periods_us: dict[str, int] = {}
        self.next_us: dict[str, int] = {}
        self._t0_us = t0_us
        for f in fields(rates):
            self.set_rate(f.name, getattr(rates, f.name))

    def rate_hz(self, stream: str) -> float:
        period = self.periods_us.get(stream)
        return 0.0 if period is None else 1e6 / period

    def set_rate(self, stream: str, hz: float, t_us: int | None = None) -> None:
        if hz <= 0.0:
            self.periods_us.pop(stream, None)
            self.next_us.pop(stream, None)
            return
        self.periods_us[stream] = int(1e6 / hz)
        self.next_us.setdefault(stream, self._t0_us if t_us is None else t_us)

    def due(self, t_us: int) -> list[str]:
        out = []
        for name, period in self.periods_us.items():
            if t_us >= self.next_us[name]:
                out.append(name)
                nxt = self.next_us[name] + period
                self.next_us[name] = nxt if nxt > t_us else t_us + period
        return out


def _ms(t_us: int) -> int:
    return (int(t_us) // 1000) & 0xFFFFFFFF


def _named(t_us: int, name: str, value: float):
    return MAV.MAVLink_named_value_float_message(_ms(t_us), name.encode()[:10], float(value))


def _vector(t_us: int, name: str, values) -> object:
    x, y, z = (float(v) if math.isfinite(v) else 0.0 for v in values)
    return MAV.MAVLink_debug_vect_message(name.encode()[:10], int(t_us), x, y, z)


# What a HEARTBEAT says the robot is: a ground rover flying ArduPilot's protocol, so that a
# ground station picks its ArduPilot Rover support (QGroundControl's firmware plugin is chosen
# from these two fields alone: APMFirmwarePluginFactory) and shows the modes by Rover's names
# (custom_mode, ``modes.MODES``' rover numbers). The robot is not ArduPilot: it speaks the
# parts of Rover's protocol listed in docs/base-station.md.
VEHICLE_TYPE = MAV.MAV_TYPE_GROUND_ROVER
AUTOPILOT = MAV.MAV_AUTOPILOT_ARDUPILOTMEGA


def heartbeat(status: Status):
    base = MAV.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED | (MAV.MAV_MODE_FLAG_SAFETY_ARMED if status.armed else 0)
    return MAV.MAVLink_heartbeat_message(VEHICLE_TYPE, AUTOPILOT, base,
                                         MODES[status.mode].rover_number, status.system_status, 3)


def messages(stream: str, status: Status, origin: tuple[float, float, float]) -> list:
    """The messages of one stream for ``status`` (empty when it has nothing to say)."""
    t, s = status.t_us, status.state
    if stream == "heartbeat":
        return [heartbeat(status)]
    if stream == "sys_status":
        current = [] if status.mission is None else [MAV.MAVLink_mission_current_message(*status.mission)]
        return current + [MAV.MAVLink_sys_status_message(status.sensors_present, status.sensors_enabled, status.sensors_healthy,
                                               min(status.load_permille, 1000), 65535, -1, -1,
                                               min(status.drop_rate_permille, 10000), min(status.comm_errors, 65535),
                                               0, 0, 0, 0)]
    if stream == "attitude" and s is not None:
        return [MAV.MAVLink_attitude_message(_ms(t), 0.0, 0.0, wrap_angle(math.pi / 2.0 - s.heading_rad),
                                             0.0, 0.0, -s.yaw_rate_radps)]
    if stream in ("position", "local_position") and s is not None:
        c, sn = math.cos(s.heading_rad), math.sin(s.heading_rad)
        ve, vn = s.speed_mps * c, s.speed_mps * sn
        if stream == "local_position":
            return [MAV.MAVLink_local_position_ned_message(_ms(t), s.y_m, s.x_m, 0.0, vn, ve, 0.0)]
        lat, lon, alt = geodesy.enu2geodetic(s.x_m, s.y_m, 0.0, *origin)
        hdg = int(round(math.degrees(math.pi / 2.0 - s.heading_rad) * 100.0)) % 36000
        return [MAV.MAVLink_global_position_int_message(_ms(t), int(round(lat * 1e7)), int(round(lon * 1e7)),
                                                        int(round(alt * 1000.0)), 0, int(round(vn * 100)),
                                                        int(round(ve * 100)), 0, hdg)]
    if stream == "gps_raw" and status.gps is not None:
        return [gps_raw_int(status.gps, status.gps_ok)]
    if stream == "formation" and status.formation is not None:
        return [_named(t, "SEP_ERR", status.formation[0]), _named(t, "BEAR_ERR", status.formation[1])]
    if stream == "body_errors" and status.formation is not None:
        return [_vector(t, "BODY_ERR", status.formation[2:])]
    if stream == "internals" and status.command is not None:
        c = status.command
        return [_vector(t, "CTRL", (c.tau_drive_n_m, c.steer_cmd_rad, status.internal))]
    if stream == "leader_link" and status.leader_link is not None:
        return [_vector(t, "LDR_LINK", status.leader_link)]
    return []


def gps_raw_int(fix: GpsFix, ok: bool):
    """GPS_RAW_INT of the receiver's fix: what the MNAV100CA reports (position, NED velocity);
    its fix type 3D while fixes come, else no fix; satellites and accuracies unknown."""
    speed = math.hypot(fix.vel_n_mps, fix.vel_e_mps)
    cog = int(round(math.degrees(math.atan2(fix.vel_e_mps, fix.vel_n_mps)) * 100.0)) % 36000 if speed > 0.1 \
        else GPS_UNKNOWN_ACCURACY
    fix_type = MAV.GPS_FIX_TYPE_3D_FIX if ok else MAV.GPS_FIX_TYPE_NO_FIX
    return MAV.MAVLink_gps_raw_int_message(int(fix.t_us), fix_type, int(round(fix.lat_deg * 1e7)),
                                           int(round(fix.lon_deg * 1e7)), int(round(fix.alt_m * 1000.0)),
                                           GPS_UNKNOWN_ACCURACY, GPS_UNKNOWN_ACCURACY,
                                           min(int(round(speed * 100.0)), 65534), cog, GPS_UNKNOWN_SATELLITES)


def home_position(t_us: int, home: tuple[float, float, float], origin: tuple[float, float, float]):
    """HOME_POSITION of ``home`` (lat deg, lon deg, alt m), its local position north-east-down
    of the fleet's ``origin``."""
    lat, lon, alt = home
    e, n, u = geodesy.geodetic2enu(lat, lon, alt, *origin)
    return MAV.MAVLink_home_position_message(int(round(lat * 1e7)), int(round(lon * 1e7)), int(round(alt * 1000.0)),
                                             float(n), float(e), float(-u), [1.0, 0.0, 0.0, 0.0], 0.0, 0.0, 0.0,
                                             int(t_us))


STATUSTEXT_LENGTH = 50   # MAVLink STATUSTEXT text is char[50]


def statustext(text: str, severity: int = MAV.MAV_SEVERITY_INFO):
    """The robot's one STATUSTEXT encoder: ASCII (anything else becomes '?', which every
    MAVLink peer shows as sent), cut to 50 characters."""
    return MAV.MAVLink_statustext_message(severity, text.encode("ascii", errors="replace")[:STATUSTEXT_LENGTH])
