"""The base-station tool (``python -m firmware_py gcs``): watch the fleet over MAVLink 2, set
its parameters and modes, and log the link.

    python -m firmware_py gcs --url udpin:0.0.0.0:14550 [--baud 115200] [--key-file KEY]
            [--tlog FILE] [--duration S] [--json FILE] [--quiet]
            [--param SYS:NAME=VALUE]... [--mode SYS:MODE]... [--arm SYS]... [--disarm SYS]...
            [--formation SYS:SEP_M,BEARING_DEG]... [--controller SYS:NAME]...
            [--commission SYS:RADIUS_M,SPEED_MPS]...

Any pymavlink URL works (udpin:, udpout:, tcp:, tcpin:, or a serial device path with --baud).
The tool is system 255, component 190 (MAV_COMP_ID_MISSIONPLANNER), sends MAVLink 2 only and a
HEARTBEAT (MAV_TYPE_GCS) at 1 Hz. With --key-file every frame it sends is signed and every
frame it receives must carry a good signature; the signing timestamp survives restarts in
``KEY.timestamp``. With --tlog every frame sent and received is logged, the direction in the
low 2 bits of the time as MAVProxy marks it.

Actions run in command-line order for each robot (robots in parallel): wait up to 10 s for the
robot's HEARTBEAT, then send up to 5 times, 1 s apart, until the robot confirms (PARAM_VALUE
for a parameter, COMMAND_ACK for a command; for --commission then the robot's STATUSTEXT that
its drive is done, the tool's heartbeats keeping it going meanwhile); after a failure that
robot's later actions are skipped. Exit code: 0 every action confirmed, 1 one failed,
2 the options, key file or link could not be used.
"""

from __future__ import annotations

import argparse
import json
import math
import os
import sys
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Callable, Sequence, TextIO

from pymavlink import mavutil
from pymavlink.dialects.v20 import ardupilotmega as mavlink2

from firmware_py import ERROR_PREFIX
from firmware_py.controllers import CONTROLLER_NAMES
from firmware_py.drivers.radio.tlog import TlogWriter
from firmware_py.kernel.files import KeyFileError, read_key, write_atomic
from firmware_py.onboard.modes import MODES
from firmware_py.tools.basestation.actions import Action, ParamSet, Command, encode, enum_name, float32, parse_action
from firmware_py.tools.basestation.fleet import Fleet, format_fleet_table, format_statustext

GCS_SYSID = 255
GCS_COMPID = mavlink2.MAV_COMP_ID_MISSIONPLANNER           # 190

HEARTBEAT_WAIT_S = 10.0         # an action waits this long for its robot's first HEARTBEAT
RETRY_S = 1.0                   # between two sends of one action
ATTEMPTS = 5                    # sends of one action before it fails
TABLE_PERIOD_S = 1.0
HEARTBEAT_PERIOD_S = 1.0
TIMESTAMP_SAVE_S = 10.0

MAVLINK_EPOCH_UNIX_S = 1_420_070_400      # 2015-01-01 00:00 UTC
MAVLINK_TIME_PER_S = 100_000              # signing timestamps count 10 us


class LinkError(OSError):
    """The MAVLink connection cannot be opened or is not MAVLink 2."""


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
            if "accepted_s" in s.extra:
                self._finish(s, False, f"accepted, but not done within {s.action.finishes[2]:.0f} s")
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
        param_type = mavlink2.MAV_PARAM_TYPE_REAL32
        if isinstance(s.action, ParamSet):
            _, param_type = v.params.get(s.action.name, (None, param_type))
        return encode(s.action, compid, param_type, s.attempts)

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
                if s.extra.get("result") == "MAV_RESULT_ACCEPTED" and isinstance(a, Command) and a.finishes:
                    good, bad, _ = a.finishes
                    if good in msg.text or bad in msg.text:
                        self._finish(s, good in msg.text, msg.text)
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
                elif msg.result == mavlink2.MAV_RESULT_ACCEPTED and a.finishes:
                    s.next_send_s = now_s + a.finishes[2]  # accepted: now wait for the robot to say it is done
                    s.extra["accepted_s"] = now_s
                else:
                    self._finish(s, msg.result == mavlink2.MAV_RESULT_ACCEPTED, f"{a.command_name}: {result}")

    def abandon(self, reason: str) -> None:
        """Fail every pending action (the run is ending)."""
        for s in self.states:
            if s.ok is None:
                self._finish(s, False, reason)


# --- the signing timestamp --------------------------------------------------------------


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


def _open_tlog(path: str) -> TlogWriter:
    """The tlog, started afresh."""
    try:
        return TlogWriter(path, append=False)
    except OSError as exc:
        raise LinkError(f"{path}: cannot write the tlog: {exc.strerror or exc}") from None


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
        self.tlog = _open_tlog(opts.tlog) if opts.tlog else None
        conn.mav.set_send_callback(self._sent)

    # -- callbacks and helpers
    def _log(self, msg: Any, sent: bool) -> None:
        self.tlog.write(int(self._wall() * 1e6), msg.get_msgbuf(), sent=sent)

    def _sent(self, msg: Any) -> None:
        self.frames_sent += 1
        if self.tlog:
            self._log(msg, sent=True)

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
                self._log(msg, sent=False)
            return
        self.frames_received += 1
        if self.tlog:
            self._log(msg, sent=False)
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
                                  ("--mode", "SYS:MODE", "set the mode: " + ", ".join(
                                      f"{m.rover_name} ({m.name})" for m in MODES.values()) + " or a number"),
                                  ("--arm", "SYS", "arm"), ("--disarm", "SYS", "disarm"),
                                  ("--formation", "SYS:SEP_M,BEARING_DEG", "set the formation setpoint"),
                                  ("--controller", "SYS:NAME", f"select the controller: {', '.join(CONTROLLER_NAMES)}"),
                                  ("--commission", "SYS:RADIUS_M,SPEED_MPS",
                                   "commission the robot in a circle of that radius around it, at most that speed; "
                                   "waits for its drive to end")):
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
        print(f"{ERROR_PREFIX} {exc}", file=sys.stderr)
        return 2
    try:
        session = Session(conn, opts, key, persisted)
    except (ValueError, OSError) as exc:
        conn.close()
        print(f"{ERROR_PREFIX} {exc}", file=sys.stderr)
        return 2
    try:
        return session.run()
    except OSError as exc:                  # the link failed under us (the tlog is closed)
        print(f"{ERROR_PREFIX} {args.url}: {exc}", file=sys.stderr)
        return 2
    finally:
        conn.close()
