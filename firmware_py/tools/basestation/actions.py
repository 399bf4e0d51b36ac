"""The base station's actions: the command-line options that change a robot, parsed into
what to send, and their MAVLink encodings. Pure.

| option | sends | confirmed by |
|---|---|---|
| ``--param SYS:NAME=VALUE`` | PARAM_SET | the robot's PARAM_VALUE with the value |
| ``--mode SYS:MODE`` | COMMAND_LONG MAV_CMD_DO_SET_MODE, param2 the Rover mode number | COMMAND_ACK |
| ``--arm SYS`` / ``--disarm SYS`` | COMMAND_LONG MAV_CMD_COMPONENT_ARM_DISARM | COMMAND_ACK |
| ``--formation SYS:SEP_M,BEARING_DEG`` | COMMAND_LONG ``CMD_SET_FORMATION`` | COMMAND_ACK |
| ``--controller SYS:NAME`` | COMMAND_LONG ``CMD_SELECT_CONTROLLER``, param1 the controller's ``WIRE_INDEX`` | COMMAND_ACK |
| ``--commission SYS:RADIUS_M,SPEED_MPS`` | COMMAND_LONG ``CMD_COMMISSION``: commission in that area | COMMAND_ACK, then the robot's STATUSTEXT that the drive is done (or aborted) |

The command numbers are the robot's own (``firmware_py.onboard.link.commands``), the
controllers the registry's (``firmware_py.controllers``); a mode is a number, an ArduPilot
Rover mode name or one of this project's (``firmware_py.onboard.modes.MODES``).
"""

from __future__ import annotations

import math
import re
import struct
from dataclasses import dataclass
from typing import Any

from pymavlink import mavutil
from pymavlink.dialects.v20 import ardupilotmega as mavlink2

from firmware_py.controllers import CONTROLLER_NAMES, FORMATION_CONTROLLERS
from firmware_py.kernel.messages import FormationSetpoint
from firmware_py.onboard.link.commands import CMD_COMMISSION, CMD_SELECT_CONTROLLER, CMD_SET_FORMATION
from firmware_py.onboard.modes import MODES


class ActionSyntaxError(ValueError):
    """An action option that cannot be used; the message names the option and its text."""


# --- modes ------------------------------------------------------------------------------

ROVER_MODES: dict[int, str] = dict(mavutil.mode_mapping_rover)     # ArduPilot Rover custom modes
# the names --mode takes: Rover's, and this project's for the same numbers (STOP, FOLLOWER, ...)
MODE_NUMBERS: dict[str, int] = ({name: number for number, name in ROVER_MODES.items()}
                                | {m.name.upper(): m.rover_number for m in MODES.values()})


def mode_number(text: str) -> int:
    """The Rover custom-mode number for a name (any case: HOLD, MANUAL, FOLLOW, AUTO, ... or the
    project's STOP, FOLLOWER, LEADER) or a plain number. ValueError if neither."""
    word = text.strip().upper()
    if word.isdigit():
        number = int(word)
        if number >= 1 << 24:           # goes out as a float32 parameter: keep it exact
            raise ValueError(f"mode number {number} is too large")
        return number
    if word not in MODE_NUMBERS:
        raise ValueError(f"unknown mode {text!r}; expected a number or one of "
                         f"{', '.join(sorted(MODE_NUMBERS))}")
    return MODE_NUMBERS[word]


def enum_name(enum: str, value: int, prefix: str = "") -> str:
    """The dialect's name for an enum value without ``prefix`` ('MAV_RESULT', 4 -> 'MAV_RESULT_FAILED')."""
    entry = mavlink2.enums.get(enum, {}).get(value)
    name = entry.name if entry is not None else f"{enum}({value})"
    return name[len(prefix):] if prefix and name.startswith(prefix) else name


# --- actions ----------------------------------------------------------------------------

@dataclass(frozen=True, slots=True)
class ParamSet:
    """Set parameter ``name`` of robot ``sysid`` to ``value`` (confirmed by its PARAM_VALUE)."""

    label: str
    sysid: int
    name: str
    value: float


@dataclass(frozen=True, slots=True)
class Command:
    """A COMMAND_LONG to robot ``sysid`` (confirmed by its COMMAND_ACK); ``params`` are the 7
    float parameters."""

    label: str
    sysid: int
    command: int
    params: tuple[float, float, float, float, float, float, float]
    # accepted, it is done only when the robot says so: (STATUSTEXT that it succeeded, that it
    # failed, the longest wait s); None: the COMMAND_ACK is the end
    finishes: tuple[str, str, float] | None = None

    @property
    def command_name(self) -> str:
        return enum_name("MAV_CMD", self.command)


Action = ParamSet | Command
ACTION_OPTIONS = ("--param", "--mode", "--arm", "--disarm", "--formation", "--controller", "--commission")
COMMISSION_WAIT_S = 900.0           # the longest commissioning drive, with its fit
_PARAM_NAME = re.compile(r"[A-Za-z0-9_]{1,16}")


def _command(label: str, sysid: int, command: int, *params: float) -> Command:
    return Command(label, sysid, command, tuple(params) + (0.0,) * (7 - len(params)))


def _finite(option: str, text: str, what: str, value: str) -> float:
    try:
        number = float(value)
    except ValueError:
        number = math.nan
    if not math.isfinite(number):
        raise ActionSyntaxError(f"{option} {text!r}: {what} {value!r} is not a finite number")
    return number


def _split_sysid(option: str, text: str, form: str) -> tuple[int, str]:
    """'SYS:REST' -> (SYS, REST); a bare 'SYS' when ``form`` is just 'SYS'."""
    if form == "SYS":
        head, rest = text.strip(), ""
    else:
        head, sep, rest = text.partition(":")
        if not sep or not rest.strip():
            raise ActionSyntaxError(f"{option} {text!r}: expected {form}")
        head = head.strip()
    if not head.isdigit() or not 1 <= int(head) <= 254:
        raise ActionSyntaxError(f"{option} {text!r}: the system id {head!r} is not an integer "
                                f"from 1 to 254 (expected {form})")
    return int(head), rest.strip()


def _pair(option: str, text: str, form: str, first: str, second: str) -> tuple[int, float, float]:
    """``SYS:A,B`` -> the system id and two finite numbers (named ``first`` and ``second`` in errors)."""
    sysid, rest = _split_sysid(option, text, form)
    parts = rest.split(",")
    if len(parts) != 2:
        raise ActionSyntaxError(f"{option} {text!r}: expected {form}")
    return sysid, _finite(option, text, first, parts[0].strip()), _finite(option, text, second, parts[1].strip())


def parse_action(option: str, text: str) -> Action:
    """One action option as typed (``--param``, '2:SEP_KP=1.5') -> what to send.
    ActionSyntaxError, naming the option, if it cannot be used."""
    label = f"{option} {text}"
    if option == "--param":
        sysid, rest = _split_sysid(option, text, "SYS:NAME=VALUE")
        name, sep, value = rest.partition("=")
        name = name.strip()
        if not sep or not _PARAM_NAME.fullmatch(name):
            raise ActionSyntaxError(f"{option} {text!r}: expected SYS:NAME=VALUE with NAME 1 to 16 "
                                    f"letters, digits or underscores")
        return ParamSet(label, sysid, name, _finite(option, text, "the value", value.strip()))
    if option == "--mode":
        sysid, rest = _split_sysid(option, text, "SYS:MODE")
        try:
            number = mode_number(rest)
        except ValueError as exc:
            raise ActionSyntaxError(f"{option} {text!r}: {exc}") from None
        return _command(label, sysid, mavlink2.MAV_CMD_DO_SET_MODE,
                        mavlink2.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED, number)
    if option in ("--arm", "--disarm"):
        sysid, _ = _split_sysid(option, text, "SYS")
        return _command(label, sysid, mavlink2.MAV_CMD_COMPONENT_ARM_DISARM, 1.0 if option == "--arm" else 0.0)
    if option == "--formation":
        sysid, separation_m, bearing_deg = _pair(option, text, "SYS:SEP_M,BEARING_DEG", "the separation", "the bearing")
        # the robot's own ranges (its FORM_SEP_M and FORM_BEAR_DEG): refused here rather than by it
        for what, value, (lo, hi), unit in (("separation", separation_m, FormationSetpoint.SEPARATION_RANGE_M, "m"),
                                            ("bearing", bearing_deg, FormationSetpoint.BEARING_RANGE_DEG, "deg")):
            if not lo <= value <= hi:
                raise ActionSyntaxError(f"{option} {text!r}: the {what} {value:g} {unit} is out of range "
                                        f"(must be >= {lo:g} and <= {hi:g})")
        return _command(label, sysid, CMD_SET_FORMATION, separation_m, bearing_deg)
    if option == "--controller":
        sysid, rest = _split_sysid(option, text, "SYS:NAME")
        if rest not in FORMATION_CONTROLLERS:
            raise ActionSyntaxError(f"{option} {text!r}: unknown controller {rest!r}; "
                                    f"expected one of {', '.join(CONTROLLER_NAMES)}")
        return _command(label, sysid, CMD_SELECT_CONTROLLER, float(FORMATION_CONTROLLERS[rest].WIRE_INDEX))
    if option == "--commission":
        sysid, radius_m, speed_mps = _pair(option, text, "SYS:RADIUS_M,SPEED_MPS", "the radius", "the speed")
        if radius_m <= 0 or speed_mps <= 0:
            raise ActionSyntaxError(f"{option} {text!r}: the radius (m) and the speed cap (m/s) must be positive")
        return Command(label, sysid, CMD_COMMISSION, (radius_m, speed_mps) + (0.0,) * 5,
                       ("commissioning done", "commissioning aborted", COMMISSION_WAIT_S))
    raise ActionSyntaxError(f"{option}: not an action option ({', '.join(ACTION_OPTIONS)})")


def float32(value: float) -> float:
    """``value`` rounded to the float32 a PARAM_VALUE carries."""
    return struct.unpack("<f", struct.pack("<f", value))[0]


def encode(action: Action, compid: int, param_type: int, attempt: int) -> Any:
    """The message that performs ``action`` on component ``compid`` of its robot: PARAM_SET
    (with the parameter's ``param_type`` as the robot reported it) or COMMAND_LONG (its
    confirmation field ``attempt``, 0 for the first send, capped at 255)."""
    if isinstance(action, ParamSet):
        return mavlink2.MAVLink_param_set_message(action.sysid, compid, action.name.encode("ascii"),
                                                  action.value, param_type)
    return mavlink2.MAVLink_command_long_message(action.sysid, compid, action.command, min(attempt, 255),
                                                 *action.params)
