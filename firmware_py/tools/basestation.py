"""The base-station tool (``python -m firmware_py gcs``): watch the fleet over MAVLink 2, set
its parameters and modes, and log the link.

    python -m firmware_py gcs --url udpin:0.0.0.0:14550 [--baud 115200] [--key-file KEY]
            [--tlog FILE] [--duration S] [--json FILE] [--quiet]
            [--param SYS:NAME=VALUE]... [--mode SYS:MODE]... [--arm SYS]... [--disarm SYS]...
            [--formation SYS:SEP_M,BEARING_DEG]... [--controller SYS:NAME]...

Any pymavlink URL works (udpin:, udpout:, tcp:, tcpin:, or a serial device path with --baud).
The tool is system 255, component 190 (MAV_COMP_ID_MISSIONPLANNER), sends MAVLink 2 only and a
HEARTBEAT (MAV_TYPE_GCS) at 1 Hz. With --key-file every frame it sends is signed and every
frame it receives must carry a good signature; the signing timestamp survives restarts in
``KEY.timestamp``.

Actions run in command-line order for each robot (robots in parallel): wait up to 10 s for the
robot's HEARTBEAT, then send up to 5 times, 1 s apart, until the robot confirms (PARAM_VALUE
for a parameter, COMMAND_ACK for a command); after a failure that robot's later actions are
skipped. Exit code: 0 every action confirmed, 1 one failed,
2 the options, key file or link could not be used.

Pure parts (tested without a link): action parsing, mode names, sequence-gap loss, link rates,
the fleet table, the signing timestamp. The I/O shell is ``Session`` and ``main``.
"""

from __future__ import annotations

import argparse
import json
import math
import os
import re
import struct
import sys
import time
from collections import deque
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Callable, Sequence, TextIO

from pymavlink import mavutil
from pymavlink.dialects.v20 import ardupilotmega as mavlink2

from firmware_py.controllers import CONTROLLER_NAMES
from firmware_py.kernel.files import write_atomic

GCS_SYSID = 255
GCS_COMPID = mavlink2.MAV_COMP_ID_MISSIONPLANNER           # 190
MAV_CMD_FORMATION = mavlink2.MAV_CMD_USER_1                # 31010: param1 separation m, param2 bearing deg
MAV_CMD_CONTROLLER = mavlink2.MAV_CMD_USER_2               # 31011: param1 the controller's WIRE_INDEX

HEARTBEAT_WAIT_S = 10.0         # an action waits this long for its robot's first HEARTBEAT
RETRY_S = 1.0                   # between two sends of one action
ATTEMPTS = 5                    # sends of one action before it fails
RATE_WINDOW_S = 5.0             # rx/s is measured over this window
TABLE_PERIOD_S = 1.0
HEARTBEAT_PERIOD_S = 1.0
TIMESTAMP_SAVE_S = 10.0
STATUSTEXT_KEPT = 10            # last lines per robot in the JSON

MAVLINK_EPOCH_UNIX_S = 1_420_070_400      # 2015-01-01 00:00 UTC
MAVLINK_TIME_PER_S = 100_000              # signing timestamps count 10 us


class ActionSyntaxError(ValueError):
    """An action option that cannot be used; the message names the option and its text."""


class KeyFileError(ValueError):
    """A signing key or timestamp file that cannot be used; the message names the file."""


class LinkError(OSError):
    """The MAVLink connection cannot be opened or is not MAVLink 2."""


# --- modes ------------------------------------------------------------------------------

ROVER_MODES: dict[int, str] = dict(mavutil.mode_mapping_rover)     # ArduPilot Rover custom modes
MODE_ALIASES = {"STOP": 4, "FOLLOWER": 6, "LEADER": 10}            # this project's names for them


def mode_number(text: str) -> int:
    """The Rover custom-mode number for a name (any case: HOLD, MANUAL, FOLLOW, AUTO, ... or the
    project's STOP, FOLLOWER, LEADER) or a plain number. ValueError if neither."""
    word = text.strip().upper()
    if word.isdigit():
        number = int(word)
        if number >= 1 << 24:           # goes out as a float32 parameter: keep it exact
            raise ValueError(f"mode number {number} is too large")
        return number
    by_name = {name: number for number, name in ROVER_MODES.items()} | MODE_ALIASES
    if word not in by_name:
        raise ValueError(f"unknown mode {text!r}; expected a number or one of "
                         f"{', '.join(sorted(by_name))}")
    return by_name[word]


def mode_name(mav_type: int, base_mode: int, custom_mode: int) -> str:
    """A HEARTBEAT's mode as a name, like ``mavutil.mode_string_v10`` (ArduPilot tables by
    vehicle type): 'FOLLOW', 'Mode(77)' for a number the table lacks, 'Mode(0x..)' when the
    custom-mode flag is clear."""
    if not base_mode & mavlink2.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED:
        return f"Mode(0x{base_mode:02x})"
    table = mavutil.mode_mapping_bynumber(mav_type) or {}
    return table.get(custom_mode, f"Mode({custom_mode})")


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

    @property
    def command_name(self) -> str:
        return enum_name("MAV_CMD", self.command)


Action = ParamSet | Command
ACTION_OPTIONS = ("--param", "--mode", "--arm", "--disarm", "--formation", "--controller")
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
        sysid, rest = _split_sysid(option, text, "SYS:SEP_M,BEARING_DEG")
        parts = rest.split(",")
        if len(parts) != 2:
            raise ActionSyntaxError(f"{option} {text!r}: expected SYS:SEP_M,BEARING_DEG")
        separation_m = _finite(option, text, "the separation", parts[0].strip())
        bearing_deg = _finite(option, text, "the bearing", parts[1].strip())
        if separation_m <= 0:
            raise ActionSyntaxError(f"{option} {text!r}: the separation must be positive (m)")
        if not -180.0 <= bearing_deg <= 180.0:
            raise ActionSyntaxError(f"{option} {text!r}: the bearing must be within -180..180 deg")
        return _command(label, sysid, MAV_CMD_FORMATION, separation_m, bearing_deg)
    if option == "--controller":
        sysid, rest = _split_sysid(option, text, "SYS:NAME")
        if rest not in CONTROLLER_NAMES:
            raise ActionSyntaxError(f"{option} {text!r}: unknown controller {rest!r}; "
                                    f"expected one of {', '.join(CONTROLLER_NAMES)}")
        return _command(label, sysid, MAV_CMD_CONTROLLER, float(CONTROLLER_NAMES.index(rest)))
    raise ActionSyntaxError(f"{option}: not an action option ({', '.join(ACTION_OPTIONS)})")


def float32(value: float) -> float:
    """``value`` rounded to the float32 a PARAM_VALUE carries."""
    return struct.unpack("<f", struct.pack("<f", value))[0]


# --- link statistics --------------------------------------------------------------------

def seq_gap(last_seq: int | None, seq: int) -> int:
    """Frames lost between two consecutive frames of one (sysid, compid) stream, from their
    MAVLink sequence numbers (modulo 256); 0 for a stream's first frame."""
    return 0 if last_seq is None else (seq - last_seq - 1) % 256


class LinkStats:
    """What arrived from one system: frames, frames lost from sequence gaps (per component),
    the receive rate and the time since the last frame. Times are seconds on a monotonic clock."""

    def __init__(self) -> None:
        self.frames = 0
        self.lost = 0
        self.streams: dict[int, dict[str, int]] = {}     # compid -> frames, lost, last_seq
        self._times: deque[float] = deque()
        self.first_s: float | None = None
        self.last_s: float | None = None

    def record(self, compid: int, seq: int, t_s: float) -> int:
        """Count one frame; returns the frames lost just before it."""
        stream = self.streams.setdefault(compid, {"frames": 0, "lost": 0, "last_seq": -1})
        gap = seq_gap(None if stream["last_seq"] < 0 else stream["last_seq"], seq)
        stream["frames"] += 1
        stream["lost"] += gap
        stream["last_seq"] = seq
        self.frames += 1
        self.lost += gap
        self._times.append(t_s)
        self.first_s = t_s if self.first_s is None else self.first_s
        self.last_s = t_s
        self._trim(t_s)
        return gap

    def _trim(self, now_s: float) -> None:
        while self._times and self._times[0] <= now_s - RATE_WINDOW_S:
            self._times.popleft()

    def rate_hz(self, now_s: float) -> float:
        """Frames per second over the last 5 s (over the time since the first frame, at least
        1 s, while that is shorter)."""
        if self.first_s is None:
            return 0.0
        self._trim(now_s)
        window = min(RATE_WINDOW_S, max(now_s - self.first_s, 1.0))
        return len(self._times) / window

    def loss_pct(self) -> float:
        """Lost frames as a percentage of those sent (received + lost)."""
        total = self.frames + self.lost
        return 100.0 * self.lost / total if total else 0.0

    def age_s(self, now_s: float) -> float | None:
        return None if self.last_s is None else now_s - self.last_s

    def as_dict(self, now_s: float) -> dict[str, Any]:
        return {"frames": self.frames, "lost": self.lost, "loss_pct": round(self.loss_pct(), 3),
                "rx_per_s": round(self.rate_hz(now_s), 3), "age_s": _round(self.age_s(now_s)),
                "streams": {str(c): {"frames": s["frames"], "lost": s["lost"]}
                            for c, s in sorted(self.streams.items())}}


def _round(value: float | None, digits: int = 3) -> float | None:
    return None if value is None else round(value, digits)


# --- the fleet --------------------------------------------------------------------------

_NOT_VEHICLES = frozenset((mavlink2.MAV_TYPE_GCS, mavlink2.MAV_TYPE_GIMBAL, mavlink2.MAV_TYPE_ADSB,
                           mavlink2.MAV_TYPE_ONBOARD_CONTROLLER))


def is_vehicle_heartbeat(msg: Any) -> bool:
    """A HEARTBEAT from a robot's autopilot, not from a GCS, gimbal or companion computer
    (the rule of pymavlink's ``probably_vehicle_heartbeat``)."""
    return msg.type not in _NOT_VEHICLES and msg.autopilot != mavlink2.MAV_AUTOPILOT_INVALID


@dataclass
class Vehicle:
    """The last known state of one system id, from the frames it sent."""

    sysid: int
    link: LinkStats = field(default_factory=LinkStats)
    compid: int | None = None           # the component whose HEARTBEAT is the vehicle's
    heartbeat: Any = None               # the last vehicle HEARTBEAT
    heartbeat_s: float | None = None
    position: dict[str, Any] | None = None
    position_s: float | None = None
    named: dict[str, float] = field(default_factory=dict)
    params: dict[str, tuple[float, int]] = field(default_factory=dict)    # name -> value, MAV_PARAM_TYPE
    statustext: deque = field(default_factory=lambda: deque(maxlen=STATUSTEXT_KEPT))

    def as_dict(self, now_s: float) -> dict[str, Any]:
        hb = self.heartbeat
        out: dict[str, Any] = {"sysid": self.sysid, "compid": self.compid}
        if hb is None:
            out.update(type=None, autopilot=None, mode=None, custom_mode=None, armed=None,
                       system_status=None, heartbeat_age_s=None)
        else:
            out.update(type=enum_name("MAV_TYPE", hb.type, "MAV_TYPE_"),
                       autopilot=enum_name("MAV_AUTOPILOT", hb.autopilot, "MAV_AUTOPILOT_"),
                       mode=mode_name(hb.type, hb.base_mode, hb.custom_mode), custom_mode=hb.custom_mode,
                       armed=bool(hb.base_mode & mavlink2.MAV_MODE_FLAG_SAFETY_ARMED),
                       system_status=enum_name("MAV_STATE", hb.system_status, "MAV_STATE_"),
                       heartbeat_age_s=_round(now_s - self.heartbeat_s))
        out["position"] = None if self.position is None else {
            **self.position, "age_s": _round(now_s - self.position_s)}
        out["named_values"] = dict(self.named)
        out["params"] = {name: value for name, (value, _) in self.params.items()}
        out["statustext"] = [{"severity": sev, "text": text} for sev, text in self.statustext]
        out["link"] = self.link.as_dict(now_s)
        return out


def position_from(msg: Any) -> dict[str, Any]:
    """GLOBAL_POSITION_INT -> degrees, metres, metres per second; heading None if unknown."""
    return {"lat_deg": msg.lat * 1e-7, "lon_deg": msg.lon * 1e-7, "alt_m": msg.alt * 1e-3,
            "relative_alt_m": msg.relative_alt * 1e-3, "speed_mps": math.hypot(msg.vx, msg.vy) * 0.01,
            "heading_deg": None if msg.hdg == 65535 else msg.hdg * 0.01}


class Fleet:
    """Every system id heard from. ``handle`` takes an accepted (decoded, signature-checked)
    message and the monotonic time it arrived; no I/O."""

    def __init__(self) -> None:
        self.vehicles: dict[int, Vehicle] = {}

    def vehicle(self, sysid: int) -> Vehicle:
        return self.vehicles.setdefault(sysid, Vehicle(sysid))

    def has_heartbeat(self, sysid: int) -> bool:
        v = self.vehicles.get(sysid)
        return v is not None and v.heartbeat is not None

    def handle(self, msg: Any, t_s: float) -> None:
        v = self.vehicle(msg.get_srcSystem())
        compid = msg.get_srcComponent()
        v.link.record(compid, msg.get_seq(), t_s)
        kind = msg.get_type()
        if kind == "HEARTBEAT":
            if is_vehicle_heartbeat(msg) and v.compid in (None, compid):
                v.compid, v.heartbeat, v.heartbeat_s = compid, msg, t_s
        elif kind == "GLOBAL_POSITION_INT":
            v.position, v.position_s = position_from(msg), t_s
        elif kind == "NAMED_VALUE_FLOAT":
            v.named[msg.name] = float(msg.value)
        elif kind == "PARAM_VALUE":
            v.params[msg.param_id] = (float(msg.param_value), msg.param_type)
        elif kind == "STATUSTEXT":
            v.statustext.append((enum_name("MAV_SEVERITY", msg.severity, "MAV_SEVERITY_"), msg.text))

    def snapshot(self, now_s: float) -> dict[str, dict[str, Any]]:
        return {str(s): self.vehicles[s].as_dict(now_s) for s in sorted(self.vehicles)}


def format_statustext(sysid: int, severity: str, text: str) -> str:
    return f"[{sysid}] {severity}: {text}"


_TABLE = (("sys", 4, ">"), ("mode", 10, "<"), ("armed", 5, "<"), ("status", 9, "<"),
          ("lat", 12, ">"), ("lon", 13, ">"), ("m/s", 6, ">"), ("SEP_ERR", 8, ">"),
          ("BEAR_ERR", 8, ">"), ("rx/s", 6, ">"), ("loss%", 6, ">"), ("age s", 6, ">"))


def _cell(value: Any, spec: str) -> str:
    if value is None:
        return "-"
    if isinstance(value, bool):
        return "yes" if value else "no"
    return format(value, spec) if spec else str(value)


def format_fleet_table(vehicles: Sequence[dict[str, Any]]) -> str:
    """The compact fleet table (header and one line per system) from ``Vehicle.as_dict``
    records: position in degrees, speed m/s, SEP_ERR m, BEAR_ERR deg, loss % of frames sent,
    age s since the last frame."""
    lines = [" ".join(f"{name:{align}{width}}" for name, width, align in _TABLE).rstrip()]
    for v in vehicles:
        pos = v.get("position") or {}
        named, link = v.get("named_values", {}), v["link"]
        cells = (_cell(v["sysid"], "d"), _cell(v.get("mode"), ""), _cell(v.get("armed"), ""),
                 _cell(v.get("system_status"), ""), _cell(pos.get("lat_deg"), ".7f"),
                 _cell(pos.get("lon_deg"), ".7f"), _cell(pos.get("speed_mps"), ".2f"),
                 _cell(named.get("SEP_ERR"), ".3f"), _cell(named.get("BEAR_ERR"), ".2f"),
                 _cell(link["rx_per_s"], ".1f"), _cell(link["loss_pct"], ".1f"), _cell(link["age_s"], ".1f"))
        lines.append(" ".join(f"{c:{align}{width}}" for c, (_, width, align) in zip(cells, _TABLE)).rstrip())
    return "\n".join(lines)


# --- running the actions ----------------------------------------------------------------

@dataclass
class ActionState:
    """One action's progress; ``ok`` is None while it is pending."""

    action: Action
    ok: bool | None = None
    detail: str = ""
    active_s: float | None = None       # became the head of its robot's queue
    sent_s: float | None = None         # first send
    attempts: int = 0
    next_send_s: float = 0.0
    statustext: list[str] = field(default_factory=list)
    extra: dict[str, Any] = field(default_factory=dict)

    def as_dict(self) -> dict[str, Any]:
        out = {"action": self.action.label, "ok": bool(self.ok), "detail": self.detail,
               "sysid": self.action.sysid, "attempts": self.attempts, **self.extra}
        if self.statustext:
            out["statustext"] = list(self.statustext)
        return out


class ActionRunner:
    """Runs the actions: each robot's in order, robots in parallel. ``step(now_s)`` returns
    the messages to send now, ``handle(msg, now_s)`` takes every accepted message. No I/O."""

    def __init__(self, actions: Sequence[Action], fleet: Fleet,
                 report: Callable[[ActionState], None] = lambda state: None) -> None:
        self.states = [ActionState(a) for a in actions]
        self._fleet = fleet
        self._report = report

    def done(self) -> bool:
        return all(s.ok is not None for s in self.states)

    def _active(self) -> list[ActionState]:
        """The first pending action of each robot. Once an action of a robot failed, its later
        ones are skipped (failed): no arming after a refused mode change."""
        heads: dict[int, ActionState] = {}
        failed: set[int] = set()
        for s in self.states:
            sysid = s.action.sysid
            if s.ok is False:
                failed.add(sysid)
            elif s.ok is None and sysid in failed:
                self._finish(s, False, f"skipped: an earlier action for system {sysid} failed")
            elif s.ok is None:
                heads.setdefault(sysid, s)
        return list(heads.values())

    def _finish(self, state: ActionState, ok: bool, detail: str) -> None:
        state.ok, state.detail = ok, detail
        if not ok and state.statustext:
            state.detail += "; STATUSTEXT: " + " | ".join(state.statustext)
        self._report(state)

    def step(self, now_s: float) -> list[Any]:
        out = []
        for s in self._active():
            if s.active_s is None:
                s.active_s = now_s
            if s.attempts == 0 and not self._fleet.has_heartbeat(s.action.sysid):
                if now_s - s.active_s >= HEARTBEAT_WAIT_S:
                    self._finish(s, False, f"no HEARTBEAT from system {s.action.sysid} "
                                           f"within {HEARTBEAT_WAIT_S:.0f} s")
                continue
            if now_s < s.next_send_s:
                continue
            if s.attempts >= ATTEMPTS:
                reply = "PARAM_VALUE" if isinstance(s.action, ParamSet) else "COMMAND_ACK"
                self._finish(s, False, f"no {reply} after {ATTEMPTS} attempts")
                continue
            out.append(self._message(s))
            s.attempts += 1
            s.sent_s = now_s if s.sent_s is None else s.sent_s
            s.next_send_s = now_s + RETRY_S
        return out

    def _message(self, s: ActionState) -> Any:
        v = self._fleet.vehicle(s.action.sysid)
        compid = v.compid if v.compid is not None else mavlink2.MAV_COMP_ID_AUTOPILOT1
        a = s.action
        if isinstance(a, ParamSet):
            _, param_type = v.params.get(a.name, (None, mavlink2.MAV_PARAM_TYPE_REAL32))
            return mavlink2.MAVLink_param_set_message(a.sysid, compid, a.name.encode("ascii"), a.value, param_type)
        return mavlink2.MAVLink_command_long_message(a.sysid, compid, a.command, min(s.attempts, 255), *a.params)

    def handle(self, msg: Any, now_s: float) -> None:
        kind = msg.get_type()
        if kind not in ("PARAM_VALUE", "COMMAND_ACK", "STATUSTEXT"):
            return
        for s in self._active():
            if s.sent_s is None or msg.get_srcSystem() != s.action.sysid:
                continue
            a = s.action
            if kind == "STATUSTEXT":
                s.statustext.append(msg.text)
            elif kind == "PARAM_VALUE" and isinstance(a, ParamSet) and msg.param_id == a.name:
                reported = float(msg.param_value)
                s.extra["value"] = reported
                if reported == float32(a.value):
                    self._finish(s, True, f"{a.name} = {reported:g}")
                else:
                    self._finish(s, False, f"{a.name} is {reported:g} (asked {a.value:g}): refused")
            elif kind == "COMMAND_ACK" and isinstance(a, Command) and msg.command == a.command \
                    and msg.target_system in (0, GCS_SYSID):
                result = enum_name("MAV_RESULT", msg.result)
                s.extra["result"] = result
                if msg.result == mavlink2.MAV_RESULT_IN_PROGRESS:
                    s.next_send_s = now_s + RETRY_S       # still working on it: do not resend yet
                else:
                    self._finish(s, msg.result == mavlink2.MAV_RESULT_ACCEPTED, f"{a.command_name}: {result}")

    def abandon(self, reason: str) -> None:
        """Fail every pending action (the run is ending)."""
        for s in self.states:
            if s.ok is None:
                self._finish(s, False, reason)


# --- signing key and timestamp ----------------------------------------------------------

_HEX_KEY = re.compile(r"[0-9a-fA-F]{64}")


def read_key(path: str | Path) -> bytes:
    """The 32-byte fleet key from a file holding it as 64 hex characters on one line."""
    try:
        text = Path(path).read_text(encoding="ascii")
    except (OSError, UnicodeDecodeError) as exc:
        reason = exc.strerror if isinstance(exc, OSError) and exc.strerror else str(exc)
        raise KeyFileError(f"{path}: cannot read the signing key: {reason}") from None
    text = text.strip()
    if not _HEX_KEY.fullmatch(text):
        raise KeyFileError(f"{path}: expected the signing key as 64 hex characters (32 bytes) on "
                           f"one line, found {len(text)} characters" + (" on several lines" if "\n" in text else ""))
    return bytes.fromhex(text)


def timestamp_path(key_path: str | Path) -> Path:
    return Path(f"{key_path}.timestamp")


def mavlink_time(unix_s: float) -> int:
    """Unix time (s) -> a MAVLink signing timestamp: 10 us units since 2015-01-01 00:00 UTC."""
    return max(0, int((unix_s - MAVLINK_EPOCH_UNIX_S) * MAVLINK_TIME_PER_S))


def start_timestamp(persisted: int | None, now: int) -> int:
    """The first signing timestamp of a run: past the last one used (``persisted``) even if the
    clock went back, and no earlier than now (both in MAVLink units)."""
    return now if persisted is None else max(persisted + 1, now)


def read_timestamp(path: str | Path) -> int | None:
    """The persisted signing timestamp, None if the file does not exist yet."""
    path = Path(path)
    try:
        text = path.read_text(encoding="ascii").strip()
    except FileNotFoundError:
        return None
    except (OSError, UnicodeDecodeError) as exc:
        raise KeyFileError(f"{path}: cannot read the signing timestamp: {exc}") from None
    if not text.isdigit():
        raise KeyFileError(f"{path}: expected the last signing timestamp as one non-negative integer, "
                           f"found {text[:40]!r}; if the key is new, delete the file")
    return int(text)


def write_timestamp(path: str | Path, value: int) -> None:
    """Replace the persisted timestamp crash-safely: the old value or the new one, never a torn file."""
    write_atomic(path, f"{int(value)}\n")


# --- the tlog ---------------------------------------------------------------------------

TLOG_LINK_SENT = 3      # MAVProxy's convention: the low 2 bits of the time say which link


def tlog_record(unix_us: int, frame: bytes, link: int) -> bytes:
    """One .tlog record: big-endian uint64 Unix time in microseconds (low 2 bits: the link,
    3 for frames sent, 0 for frames received) followed by the raw frame."""
    return struct.pack(">Q", (unix_us & ~3) | (link & 3)) + bytes(frame)


class Tlog:
    """Appends every frame sent and received, as MAVProxy and mavlogdump.py read them."""

    def __init__(self, path: str | Path, wall: Callable[[], float] = time.time) -> None:
        self.path = Path(path)
        try:
            self._f = open(self.path, "wb")
        except OSError as exc:
            raise LinkError(f"{self.path}: cannot write the tlog: {exc.strerror}") from None
        self._wall = wall
        self.records = 0

    def write(self, frame: bytes, sent: bool) -> None:
        self._f.write(tlog_record(int(self._wall() * 1e6), frame, TLOG_LINK_SENT if sent else 0))
        self.records += 1

    def close(self) -> None:
        self._f.close()


# --- the I/O shell ----------------------------------------------------------------------

def connect(url: str, baud: int) -> Any:
    """Open a MAVLink 2 connection as system 255, component 190."""
    os.environ["MAVLINK20"] = "1"           # read by mavutil.set_dialect: the v2 dialect modules
    try:
        conn = mavutil.mavlink_connection(url, baud=baud, source_system=GCS_SYSID,
                                          source_component=GCS_COMPID, dialect="ardupilotmega")
    except (OSError, ValueError) as exc:
        raise LinkError(f"{url}: cannot open the MAVLink connection: {exc}") from None
    if not isinstance(conn.mav, mavlink2.MAVLink):
        conn.close()
        raise LinkError(f"{url}: pymavlink did not select the MAVLink 2 dialect")
    return conn


@dataclass
class Options:
    url: str
    baud: int = 115200
    key_file: str | None = None
    tlog: str | None = None
    duration_s: float | None = None
    json_path: str | None = None
    quiet: bool = False
    actions: tuple[Action, ...] = ()


class Session:
    """One run of the tool on an open connection."""

    def __init__(self, conn: Any, opts: Options, key: bytes | None = None, persisted_ts: int | None = None,
                 out: TextIO | None = None, err: TextIO | None = None,
                 monotonic: Callable[[], float] = time.monotonic, wall: Callable[[], float] = time.time) -> None:
        self.conn, self.opts = conn, opts
        self.out = out or sys.stdout
        self.err = err or sys.stderr
        self._monotonic, self._wall = monotonic, wall
        self.fleet = Fleet()
        self.runner = ActionRunner(opts.actions, self.fleet, self._report)
        self.frames_sent = self.frames_received = self.bad_frames = self.unknown_frames = 0
        self.elapsed_s = 0.0
        self.signing = key is not None
        self.ts_path = timestamp_path(opts.key_file) if key is not None else None
        if key is not None:
            start = start_timestamp(persisted_ts, mavlink_time(wall()))
            conn.setup_signing(key, sign_outgoing=True, allow_unsigned_callback=lambda mav, msgid: False,
                               initial_timestamp=start)
            self._save_timestamp()          # a crash before the first periodic save is covered too
        self.tlog = Tlog(opts.tlog, wall) if opts.tlog else None
        conn.mav.set_send_callback(self._sent)

    # -- callbacks and helpers
    def _sent(self, msg: Any) -> None:
        self.frames_sent += 1
        if self.tlog:
            self.tlog.write(msg.get_msgbuf(), sent=True)

    def _say(self, line: str) -> None:
        if not self.opts.quiet:
            print(line, file=self.out, flush=True)

    def _report(self, state: ActionState) -> None:
        """Success on stdout (unless --quiet), failure on stderr always."""
        if state.ok:
            self._say(f"ok: {state.action.label}: {state.detail}")
        else:
            print(f"FAILED: {state.action.label}: {state.detail}", file=self.err, flush=True)

    def _save_timestamp(self) -> None:
        """Persist (at least) the last signing timestamp used."""
        if self.ts_path is not None:
            write_timestamp(self.ts_path, max(self.conn.mav.signing.timestamp - 1, 0))

    def _receive(self, msg: Any, now_s: float) -> None:
        if msg.get_type() == "BAD_DATA":            # bad CRC, bad or missing signature, noise
            self.bad_frames += 1
            return
        if isinstance(msg, mavlink2.MAVLink_unknown):
            # pymavlink returns these before checking the signature (and without a header):
            # never evidence of who sent them
            self.unknown_frames += 1
            if self.tlog and not self.signing:
                self.tlog.write(msg.get_msgbuf(), sent=False)
            return
        self.frames_received += 1
        if self.tlog:
            self.tlog.write(msg.get_msgbuf(), sent=False)
        self.fleet.handle(msg, now_s)
        self.runner.handle(msg, now_s)
        if msg.get_type() == "STATUSTEXT":
            self._say(format_statustext(msg.get_srcSystem(),
                                        enum_name("MAV_SEVERITY", msg.severity, "MAV_SEVERITY_"), msg.text))

    def _send(self, msg: Any) -> None:
        if self.signing:    # pymavlink only counts frames; keep the timestamp on real time
            sig = self.conn.mav.signing
            sig.timestamp = max(sig.timestamp, mavlink_time(self._wall()))
        self.conn.mav.send(msg)

    def heartbeat(self) -> None:
        self._send(mavlink2.MAVLink_heartbeat_message(mavlink2.MAV_TYPE_GCS, mavlink2.MAV_AUTOPILOT_INVALID,
                                                      0, 0, mavlink2.MAV_STATE_ACTIVE, 3))

    # -- the loop
    def run(self) -> int:
        """Until --duration ends (or, without it, the actions are done; or forever without
        actions), then stop; Ctrl-C stops too. Returns the exit code (0 or 1)."""
        start = self._monotonic()
        next_hb, next_table, next_save = start, start + TABLE_PERIOD_S, start + TIMESTAMP_SAVE_S
        ended = "not confirmed before the run ended"
        try:
            while True:
                now = self._monotonic()
                for _ in range(1000):
                    msg = self.conn.recv_msg()
                    if msg is None:
                        break
                    self._receive(msg, self._monotonic())
                now = self._monotonic()
                if now >= next_hb:
                    self.heartbeat()
                    next_hb = max(next_hb + HEARTBEAT_PERIOD_S, now)
                for msg in self.runner.step(now):
                    self._send(msg)
                if now >= next_table:
                    self._say(format_fleet_table(list(self.fleet.snapshot(now).values())) + "\n")
                    next_table = max(next_table + TABLE_PERIOD_S, now)
                if now >= next_save:
                    self._save_timestamp()
                    next_save = now + TIMESTAMP_SAVE_S
                if self.opts.duration_s is not None:
                    if now - start >= self.opts.duration_s:
                        ended = f"not confirmed within --duration {self.opts.duration_s:g} s"
                        break
                elif self.opts.actions and self.runner.done():
                    break
                wake = min(next_hb, next_table, now + 0.05)
                if self.opts.duration_s is not None:
                    wake = min(wake, start + self.opts.duration_s)
                self.conn.select(max(wake - self._monotonic(), 0.0))
        except KeyboardInterrupt:
            ended = "not confirmed before Ctrl-C"
        finally:
            self.runner.abandon(ended)
            if self.tlog:
                self.tlog.close()
            self._save_timestamp()
        self.elapsed_s = self._monotonic() - start
        if self.opts.json_path:
            _write_json(self.opts.json_path, self.result())
        return 0 if all(s.ok for s in self.runner.states) else 1

    def result(self) -> dict[str, Any]:
        sig = self.conn.mav.signing
        return {
            "fleet": self.fleet.snapshot(self._monotonic()),
            "actions": [s.as_dict() for s in self.runner.states],
            "signing": {"enabled": self.signing, "key_file": self.opts.key_file,
                        "timestamp_file": None if self.ts_path is None else str(self.ts_path),
                        "timestamp": sig.timestamp if self.signing else None,
                        "sig_count": sig.sig_count, "goodsig_count": sig.goodsig_count,
                        "badsig_count": sig.badsig_count, "unsigned_count": sig.unsigned_count,
                        "reject_count": sig.reject_count},
            "link": {"url": self.opts.url, "duration_s": round(self.elapsed_s, 3),
                     "frames_sent": self.frames_sent, "frames_received": self.frames_received,
                     "bad_frames": self.bad_frames, "unknown_frames": self.unknown_frames,
                     "tlog": self.opts.tlog},
        }


def _write_json(path: str | Path, data: Any) -> None:
    write_atomic(path, json.dumps(data, indent=2, allow_nan=False) + "\n")


# --- the command line -------------------------------------------------------------------

class _InOrder(argparse.Action):
    """Collect the action options in command-line order, whichever option they are."""

    def __call__(self, parser: argparse.ArgumentParser, namespace: argparse.Namespace, values: Any,
                 option_string: str | None = None) -> None:
        namespace.actions = [*namespace.actions, (option_string, values)]


def _positive(text: str) -> float:
    try:
        value = float(text)
    except ValueError:
        value = math.nan
    if not (math.isfinite(value) and value > 0):
        raise argparse.ArgumentTypeError(f"expected a positive number of seconds, got {text!r}")
    return value


def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(prog="python -m firmware_py gcs", description=__doc__,
                                formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--url", required=True, help="pymavlink connection: udpin:0.0.0.0:14550, udpout:, tcp:, /dev/ttyUSB0")
    p.add_argument("--baud", type=int, default=115200, help="for a serial device (default 115200)")
    p.add_argument("--key-file", help="fleet signing key, 64 hex characters; timestamp kept in KEY.timestamp")
    p.add_argument("--tlog", help="write every frame sent and received (.tlog)")
    p.add_argument("--duration", type=_positive, metavar="S",
                   help="run this long (default: until the actions are done, or forever without any)")
    p.add_argument("--json", help="write the fleet, the actions' results and the signing counters")
    p.add_argument("--quiet", action="store_true", help="no fleet table, STATUSTEXT or action lines on stdout")
    p.set_defaults(actions=[])
    for option, metavar, text in (("--param", "SYS:NAME=VALUE", "set a parameter (PARAM_SET)"),
                                  ("--mode", "SYS:MODE", "set the mode: HOLD, MANUAL, FOLLOW, AUTO or a number"),
                                  ("--arm", "SYS", "arm"), ("--disarm", "SYS", "disarm"),
                                  ("--formation", "SYS:SEP_M,BEARING_DEG", "set the formation setpoint"),
                                  ("--controller", "SYS:NAME", f"select the controller: {', '.join(CONTROLLER_NAMES)}")):
        p.add_argument(option, action=_InOrder, metavar=metavar, help=text + " (repeatable)")
    return p


def main(argv: Sequence[str] | None = None) -> int:
    try:
        args = build_parser().parse_args(argv)
    except SystemExit as exc:               # argparse's own errors (exit 2) and --help (exit 0)
        return exc.code if isinstance(exc.code, int) else 2
    try:
        actions = tuple(parse_action(option, text) for option, text in args.actions)
        key = persisted = None
        if args.key_file:
            key = read_key(args.key_file)
            persisted = read_timestamp(timestamp_path(args.key_file))
        opts = Options(url=args.url, baud=args.baud, key_file=args.key_file, tlog=args.tlog,
                       duration_s=args.duration, json_path=args.json, quiet=args.quiet, actions=actions)
        conn = connect(args.url, args.baud)
    except (ValueError, OSError) as exc:
        print(f"error: {exc}", file=sys.stderr)
        return 2
    try:
        session = Session(conn, opts, key, persisted)
    except (ValueError, OSError) as exc:
        conn.close()
        print(f"error: {exc}", file=sys.stderr)
        return 2
    try:
        return session.run()
    except OSError as exc:                  # the link failed under us (the tlog is closed)
        print(f"error: {args.url}: {exc}", file=sys.stderr)
        return 2
    finally:
        conn.close()
