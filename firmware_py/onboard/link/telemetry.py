"""Telemetry to the base station: a robot's status -> MAVLink messages, on a schedule that
fits the modem. Pure: the runtime hands in a ``Status`` snapshot and the time.

Streams and default rates (``TelemetryRates``; the link budget in docs/base-station.md is computed
from these and measured in HIL):

| stream | messages | Hz |
|---|---|---:|
| heartbeat | HEARTBEAT (ground rover; Rover's mode numbers; armed flag; MAV_STATE) | 1 |
| sys_status | SYS_STATUS (sensors present / enabled / healthy, loop load, link drop rate) | 1 |
| attitude | ATTITUDE (level; yaw and yaw rate in NED) | 1 |
| position | GLOBAL_POSITION_INT (the fleet's origin + the local estimate) | 2 |
| local_position | LOCAL_POSITION_NED (north, east of the local frame) | 1 |
| formation | NAMED_VALUE_FLOAT SEP_ERR (m), BEAR_ERR (deg) | 1 |
| body_errors | DEBUG_VECT BODY_ERR: e1, e2 (m), e3 (rad), the formation error in the follower's frame | 1 |
| internals | DEBUG_VECT CTRL: drive torque (N m), steering command (rad), one controller internal | 1 |
| leader_link | DEBUG_VECT LDR_LINK: age of the followed robot's state (s), its rate (Hz), loss (%) | 1 |

Three values per DEBUG_VECT frame (42 bytes) rather than three NAMED_VALUE_FLOATs (90): the
modem is the budget. The separation and bearing errors, the two numbers an operator
watches, stay NAMED_VALUE_FLOATs that any ground station lists by name.

Events go out as STATUSTEXT (``statustext``), at once.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, fields

from firmware_py.kernel import geodesy
from firmware_py.onboard.modes import MODES
from firmware_py.drivers.radio.mavlink import MAV
from firmware_py.kernel.angles import wrap_angle
from firmware_py.kernel.messages import DriveCommand, VehicleState

# SYS_STATUS sensor bits this robot has
SENSOR_GYRO = MAV.MAV_SYS_STATUS_SENSOR_3D_GYRO
SENSOR_ACCEL = MAV.MAV_SYS_STATUS_SENSOR_3D_ACCEL
SENSOR_MAG = MAV.MAV_SYS_STATUS_SENSOR_3D_MAG
SENSOR_GPS = MAV.MAV_SYS_STATUS_SENSOR_GPS
SENSOR_MOTORS = MAV.MAV_SYS_STATUS_SENSOR_MOTOR_OUTPUTS
SENSOR_RC = MAV.MAV_SYS_STATUS_SENSOR_RC_RECEIVER
SENSOR_AHRS = MAV.MAV_SYS_STATUS_AHRS
SENSOR_XY_CONTROL = MAV.MAV_SYS_STATUS_SENSOR_XY_POSITION_CONTROL


@dataclass(frozen=True)
class TelemetryRates:
    heartbeat: float = 1.0
    sys_status: float = 1.0
    attitude: float = 1.0
    position: float = 2.0
    local_position: float = 1.0
    formation: float = 1.0
    body_errors: float = 1.0
    internals: float = 1.0
    leader_link: float = 1.0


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


class Schedule:
    """Absolute deadlines per stream; a stream falling more than a period behind skips
    ahead instead of bursting."""

    def __init__(self, rates: TelemetryRates, t0_us: int = 0) -> None:
        self.periods_us = {f.name: int(1e6 / getattr(rates, f.name)) for f in fields(rates) if getattr(rates, f.name) > 0}
        self.next_us = dict.fromkeys(self.periods_us, t0_us)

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
        return [MAV.MAVLink_sys_status_message(status.sensors_present, status.sensors_enabled, status.sensors_healthy,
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


STATUSTEXT_LENGTH = 50   # MAVLink STATUSTEXT text is char[50]


def statustext(text: str, severity: int = MAV.MAV_SEVERITY_INFO):
    """The robot's one STATUSTEXT encoder: ASCII (anything else becomes '?', which every
    MAVLink peer shows as sent), cut to 50 characters."""
    return MAV.MAVLink_statustext_message(severity, text.encode("ascii", errors="replace")[:STATUSTEXT_LENGTH])
