"""Commands from the base station: MAVLink -> typed requests, and the answers. Pure.

| request | MAVLink | parameters |
|---|---|---|
| arm / disarm | COMMAND_LONG MAV_CMD_COMPONENT_ARM_DISARM (400) | param1 1 arm, 0 disarm |
| mode | COMMAND_LONG MAV_CMD_DO_SET_MODE (176), or SET_MODE (#11) | param2 / custom_mode: Rover's numbers |
| formation setpoint | COMMAND_LONG MAV_CMD_USER_1 (31010) | param1 separation m, param2 bearing deg |
| controller switch | COMMAND_LONG MAV_CMD_USER_2 (31011) | param1 the controller's ``WIRE_INDEX`` |
| commissioning | COMMAND_LONG MAV_CMD_USER_3 (31012) | param1 the area's radius m, param2 the speed cap m/s (0: the config's ``[commissioning]``) |
| capabilities | MAV_CMD_REQUEST_MESSAGE (512) for AUTOPILOT_VERSION, or MAV_CMD_REQUEST_AUTOPILOT_CAPABILITIES (520) | |

Modes are numbered as ArduPilot Rover numbers its own (``firmware_py.onboard.modes.MODES``),
so MAVProxy and QGroundControl show and set them by name. Every COMMAND_LONG gets a
COMMAND_ACK: the runtime decides ACCEPTED / DENIED / TEMPORARILY_REJECTED; commands not in
the table get UNSUPPORTED.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

from firmware_py import __version__
from firmware_py.controllers import by_wire_index
from firmware_py.drivers.radio.mavlink import MAV
from firmware_py.kernel.messages import FormationSetpoint
from firmware_py.onboard.modes import MODE_BY_NUMBER

CMD_SET_FORMATION = MAV.MAV_CMD_USER_1
CMD_SELECT_CONTROLLER = MAV.MAV_CMD_USER_2
CMD_COMMISSION = MAV.MAV_CMD_USER_3


@dataclass(frozen=True, slots=True)
class Arm:
    arm: bool


@dataclass(frozen=True, slots=True)
class SetMode:
    mode: str             # stop | manual | leader | follower


@dataclass(frozen=True, slots=True)
class SetFormation:
    separation_m: float
    bearing_deg: float


@dataclass(frozen=True, slots=True)
class SelectController:
    controller: str


@dataclass(frozen=True, slots=True)
class Commission:
    """Start commissioning in a circle of ``radius_m`` around where the robot stands, at most
    ``speed_mps`` (0: the config's); ``requester``: the system that asked (its heartbeats
    must keep coming), 0 for the robot's own command line."""

    radius_m: float
    speed_mps: float
    requester: int = 0


@dataclass(frozen=True, slots=True)
class RequestVersion:
    pass


@dataclass(frozen=True, slots=True)
class SetMessageInterval:
    """MAV_CMD_SET_MESSAGE_INTERVAL: ``interval_us`` -1 off, 0 the configured rate."""

    message_id: int
    interval_us: float


@dataclass(frozen=True, slots=True)
class GetMessageInterval:
    message_id: int


@dataclass(frozen=True, slots=True)
class RequestHome:
    """MAV_CMD_GET_HOME_POSITION, or MAV_CMD_REQUEST_MESSAGE of HOME_POSITION."""


@dataclass(frozen=True, slots=True)
class SetHome:
    """MAV_CMD_DO_SET_HOME: where the robot stands (``current``), or the position given."""

    current: bool
    lat_deg: float = 0.0
    lon_deg: float = 0.0
    alt_m: float = 0.0


@dataclass(frozen=True, slots=True)
class Invalid:
    """A known command with impossible arguments (answered DENIED)."""

    why: str


Request = (Arm | SetMode | SetFormation | SelectController | Commission | RequestVersion | RequestHome | SetHome |
           SetMessageInterval | GetMessageInterval | Invalid)


def for_us(msg, system_id: int, component_id: int = 1) -> bool:
    return msg.target_system == system_id and msg.target_component in (component_id, 0)


def decode(msg, system_id: int, component_id: int = 1) -> Request | None:
    """The request in a COMMAND_LONG or SET_MODE addressed to us; None if it is not for us
    or not a command we know (a COMMAND_LONG then still needs an UNSUPPORTED ack)."""
    kind = msg.get_type()
    if kind == "SET_MODE":
        if msg.target_system != system_id:
            return None
        return _mode(msg.custom_mode)
    if kind == "COMMAND_INT":
        # the commands whose position wants more than a float32: DO_SET_HOME (x, y: deg x 1e7)
        if not for_us(msg, system_id, component_id) or msg.command != MAV.MAV_CMD_DO_SET_HOME:
            return None
        return _home(msg.param1, msg.x * 1e-7, msg.y * 1e-7, msg.z)
    if kind != "COMMAND_LONG" or not for_us(msg, system_id, component_id):
        return None
    c, p1, p2 = msg.command, msg.param1, msg.param2
    if c == MAV.MAV_CMD_COMPONENT_ARM_DISARM:
        return Arm(p1 >= 0.5)
    if c == MAV.MAV_CMD_DO_SET_MODE:
        return _mode(p2)
    if c == CMD_SET_FORMATION:
        (s_lo, s_hi), (b_lo, b_hi) = FormationSetpoint.SEPARATION_RANGE_M, FormationSetpoint.BEARING_RANGE_DEG
        if not (s_lo <= p1 <= s_hi and b_lo <= p2 <= b_hi):          # (NaN fails too)
            return Invalid(f"out of range: {p1:g} m {p2:g} deg")       # (a STATUSTEXT's 50 characters)
        return SetFormation(float(p1), float(p2))
    if c == CMD_SELECT_CONTROLLER:
        name = by_wire_index(int(p1)) if math.isfinite(p1) and p1 == int(p1) else None
        return SelectController(name) if name else Invalid(f"controller {p1}")
    if c == CMD_COMMISSION:
        if not (math.isfinite(p1) and math.isfinite(p2) and p1 >= 0.0 and p2 >= 0.0):
            return Invalid(f"commissioning area {p1} m, {p2} m/s")
        return Commission(float(p1), float(p2), msg.get_srcSystem())
    if c == MAV.MAV_CMD_REQUEST_AUTOPILOT_CAPABILITIES or (
            c == MAV.MAV_CMD_REQUEST_MESSAGE and int(p1) == MAV.MAVLINK_MSG_ID_AUTOPILOT_VERSION):
        return RequestVersion()
    if c in (MAV.MAV_CMD_SET_MESSAGE_INTERVAL, MAV.MAV_CMD_GET_MESSAGE_INTERVAL):
        if not (math.isfinite(p1) and p1 == int(p1) and p1 >= 0):
            return Invalid(f"message id {p1:g}")
        if c == MAV.MAV_CMD_GET_MESSAGE_INTERVAL:
            return GetMessageInterval(int(p1))
        if not (math.isfinite(p2) and (p2 in (-1.0, 0.0) or p2 > 0.0)):
            return Invalid(f"interval {p2:g} us")
        return SetMessageInterval(int(p1), float(p2))
    if c == MAV.MAV_CMD_GET_HOME_POSITION or (
            c == MAV.MAV_CMD_REQUEST_MESSAGE and int(p1) == MAV.MAVLINK_MSG_ID_HOME_POSITION):
        return RequestHome()
    if c == MAV.MAV_CMD_DO_SET_HOME:
        return _home(p1, msg.param5, msg.param6, msg.param7)
    return None


def _home(use_current: float, lat: float, lon: float, alt: float) -> SetHome | Invalid:
    """MAV_CMD_DO_SET_HOME's request (param1 = 1: where the robot stands)."""
    if use_current >= 0.5:
        return SetHome(True)
    if not (-90.0 <= lat <= 90.0 and -180.0 <= lon <= 180.0 and math.isfinite(alt)):
        return Invalid(f"home {lat:g}, {lon:g}, {alt:g}")
    return SetHome(False, float(lat), float(lon), float(alt))


def _mode(number: float) -> SetMode | Invalid:
    mode = MODE_BY_NUMBER.get(int(number)) if math.isfinite(number) and number == int(number) else None
    return SetMode(mode.name) if mode else Invalid(f"mode {number}")


def ack(msg, result: int):
    """COMMAND_ACK for a COMMAND_LONG or COMMAND_INT (None for SET_MODE, which has no ack)."""
    if msg.get_type() not in ("COMMAND_LONG", "COMMAND_INT"):
        return None
    return MAV.MAVLink_command_ack_message(msg.command, result, 0, 0, msg.get_srcSystem(), msg.get_srcComponent())


def software_version(version: str = __version__) -> int:
    """The package's version as AUTOPILOT_VERSION's ``flight_sw_version``: major, minor and
    patch in the top three bytes, the release type (official) in the lowest."""
    major, minor, patch = (int(part) for part in (version.split(".") + ["0", "0"])[:3])
    return major << 24 | minor << 16 | patch << 8 | MAV.FIRMWARE_VERSION_TYPE_OFFICIAL


def autopilot_version():
    """AUTOPILOT_VERSION: MAVLink 2, parameters as floats, the mission protocol with
    MISSION_ITEM_INT and COMMAND_INT (DO_SET_HOME), the message-interval commands; no FTP (a
    ground station then lists the parameters with PARAM_REQUEST_LIST); the package's version."""
    caps = (MAV.MAV_PROTOCOL_CAPABILITY_MAVLINK2 | MAV.MAV_PROTOCOL_CAPABILITY_PARAM_FLOAT
            | MAV.MAV_PROTOCOL_CAPABILITY_MISSION_INT | MAV.MAV_PROTOCOL_CAPABILITY_COMMAND_INT)
    return MAV.MAVLink_autopilot_version_message(caps, software_version(), 0, 0, 0, [0] * 8, [0] * 8, [0] * 8,
                                                 0, 0, 0)


# --- MAVLink FTP: a proper refusal -------------------------------------------------------

FTP_TERMINATE_SESSION, FTP_RESET_SESSIONS = 1, 2
FTP_ACK, FTP_NAK = 128, 129
FTP_ERR_UNKNOWN_COMMAND = 7


def ftp_refusal(msg, system_id: int):
    """The answer to a FILE_TRANSFER_PROTOCOL request for us: NAK "unknown command" (so
    MAVProxy's parameter download falls back to the parameter protocol), except that
    closing sessions is acknowledged. None when the request is not for us."""
    if msg.get_type() != "FILE_TRANSFER_PROTOCOL" or msg.target_system != system_id:
        return None
    payload = bytes(msg.payload)
    reply_seq = (payload[0] | payload[1] << 8) + 1 & 0xFFFF
    session, opcode = payload[2], payload[3]
    head = (reply_seq & 0xFF, reply_seq >> 8, session)
    if opcode in (FTP_TERMINATE_SESSION, FTP_RESET_SESSIONS):
        header = bytes(head + (FTP_ACK, 0, opcode, 0, 0, 0, 0, 0, 0))
    else:
        header = bytes(head + (FTP_NAK, 1, opcode, 0, 0, 0, 0, 0, 0, FTP_ERR_UNKNOWN_COMMAND))
    return MAV.MAVLink_file_transfer_protocol_message(0, msg.get_srcSystem(), msg.get_srcComponent(),
                                                      list(header.ljust(251, b"\0")))
