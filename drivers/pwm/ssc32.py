"""Lynxmotion SSC-32 servo controller codec: pure ASCII bytes <-> commands, no I/O.

Wire format (SSC-32 manual):

* Move: ``#<ch>P<pulse_us>[S<speed_us_per_s>]`` for each channel, then an optional
  ``T<time_ms>`` and a carriage return. Several ``#..P..`` before one ``T`` form a group
  move: every channel of the group starts and arrives together, in ``time_ms``.
  Channels 0..31, pulses 500..2500 us in 1 us steps, time up to 65535 ms.
* Query movement status: ``Q\\r``; the board answers ``.`` (the previous move is complete)
  or ``+`` (still moving), one byte, no terminator.

Decisions: the encoder writes no spaces and upper-case letters; the decoder (for an
emulator and the ``dump`` tool) accepts spaces between fields, ignores empty lines and
line feeds, and treats a line it cannot parse as garbage up to the first ``#`` or ``Q``
from which the rest of the line parses to a valid command (counted as a resync); a line
that parses only to impossible values (channel 40, pulse 100 us) is ``malformed``; a line
longer than ``MAX_LINE`` bytes is dropped whole. Not implemented: the other query and the discrete
output commands (``QP``, ``VA``.., ``#<ch>H/L``), the ``<esc>`` cancel.
"""

from __future__ import annotations

import math
import re
from dataclasses import dataclass
from typing import Sequence, Union

from firmware_py.drivers.counters import CodecCounters
from firmware_py.drivers.pwm import PwmRangeError
from firmware_py.kernel.messages import PulseTargets

CHANNEL_COUNT = 32
MIN_PULSE_US = 500
MAX_PULSE_US = 2500
MAX_TIME_MS = 65535
MAX_SPEED_US_PER_S = 65535
MAX_LINE = 256
QUERY_MOVEMENT = b"Q\r"
DONE = ord(".")
MOVING = ord("+")


@dataclass(frozen=True, slots=True)
class Ssc32Move:
    """One channel of a (group) move; ``speed_us_per_s`` None = as fast as the servo goes."""

    channel: int
    pulse_us: int
    speed_us_per_s: int | None = None


@dataclass(frozen=True, slots=True)
class Ssc32GroupMove:
    t_us: int
    moves: tuple[Ssc32Move, ...]
    time_ms: int | None = None


@dataclass(frozen=True, slots=True)
class Ssc32QueryMovement:
    t_us: int


@dataclass(frozen=True, slots=True)
class MovementStatus:
    """The board's answer to ``Q``: True while the previous move is still under way."""

    t_us: int
    moving: bool


Ssc32Command = Union[Ssc32GroupMove, Ssc32QueryMovement]


def _check(name: str, value: int, low: int, high: int) -> int:
    if isinstance(value, bool) or not isinstance(value, int) or not low <= value <= high:
        raise PwmRangeError(f"SSC-32 {name} {value!r} is outside {low}..{high}")
    return value


def encode_group_move(moves: Sequence[Ssc32Move], time_ms: int | None = None) -> bytes:
    """``#ch P pulse [S speed]`` for each move, then ``[T time]`` and ``\\r``."""
    if not moves:
        raise PwmRangeError("an SSC-32 move needs at least one channel")
    parts = []
    for m in moves:
        parts.append(f"#{_check('channel', m.channel, 0, CHANNEL_COUNT - 1)}"
                     f"P{_check('pulse (us)', m.pulse_us, MIN_PULSE_US, MAX_PULSE_US)}")
        if m.speed_us_per_s is not None:
            parts.append(f"S{_check('speed (us/s)', m.speed_us_per_s, 0, MAX_SPEED_US_PER_S)}")
    if time_ms is not None:
        parts.append(f"T{_check('time (ms)', time_ms, 0, MAX_TIME_MS)}")
    return ("".join(parts) + "\r").encode("ascii")


def encode_query_movement() -> bytes:
    return QUERY_MOVEMENT


def encode_command(command: Ssc32Command) -> bytes:
    if isinstance(command, Ssc32GroupMove):
        return encode_group_move(command.moves, command.time_ms)
    if isinstance(command, Ssc32QueryMovement):
        return encode_query_movement()
    raise TypeError(f"not an SSC-32 command: {command!r}")


@dataclass(frozen=True, slots=True)
class Ssc32Codec:
    """Pulse widths in microseconds -> one SSC-32 group move (a ``ServoCodec``).

    ``speed_us_per_s`` (every channel) and ``time_ms`` (the group) are sent when set; pulses
    are rounded to whole microseconds and refused outside ``[min_us, max_us]``.
    """

    min_us: float = MIN_PULSE_US
    max_us: float = MAX_PULSE_US
    speed_us_per_s: int | None = None
    time_ms: int | None = None

    def __post_init__(self) -> None:
        if not MIN_PULSE_US <= self.min_us < self.max_us <= MAX_PULSE_US:
            raise PwmRangeError(f"SSC-32 limits {self.min_us}..{self.max_us} us: need "
                                f"{MIN_PULSE_US} <= min < max <= {MAX_PULSE_US}")
        if self.speed_us_per_s is not None:
            _check("speed (us/s)", self.speed_us_per_s, 0, MAX_SPEED_US_PER_S)
        if self.time_ms is not None:
            _check("time (ms)", self.time_ms, 0, MAX_TIME_MS)

    def encode_targets(self, targets: PulseTargets) -> bytes:
        if not targets.pulses_us:
            return b""
        moves = []
        for channel, width in targets.pulses_us:
            if not (math.isfinite(width) and self.min_us <= width <= self.max_us):
                raise PwmRangeError(f"pulse {width!r} us is outside the SSC-32's {self.min_us}..{self.max_us} us")
            moves.append(Ssc32Move(channel, int(round(width)), self.speed_us_per_s))
        if len({m.channel for m in moves}) != len(moves):
            raise PwmRangeError(f"a channel appears twice in {targets.pulses_us}")
        return encode_group_move(moves, self.time_ms)

    def query_movement(self) -> bytes:
        return QUERY_MOVEMENT


_MOVE_LINE = re.compile(rb"(?:#\d{1,3}P\d{1,5}(?:S\d{1,6})?)+(?:T\d{1,6})?")
_MOVE = re.compile(rb"#(\d+)P(\d+)(?:S(\d+))?")
_TIME = re.compile(rb"T(\d+)$")


def _parse_line(t_us: int, line: bytes) -> Ssc32Command | None | bool:
    """The command of one line; None if it does not parse; False if it parses to an
    impossible value (malformed)."""
    if line == b"Q":
        return Ssc32QueryMovement(t_us)
    if not _MOVE_LINE.fullmatch(line):
        return None
    moves = []
    for m in _MOVE.finditer(line):
        channel, pulse = int(m.group(1)), int(m.group(2))
        speed = int(m.group(3)) if m.group(3) is not None else None
        if channel >= CHANNEL_COUNT or not MIN_PULSE_US <= pulse <= MAX_PULSE_US or \
                (speed is not None and speed > MAX_SPEED_US_PER_S):
            return False
        moves.append(Ssc32Move(channel, pulse, speed))
    t = _TIME.search(line)
    time_ms = int(t.group(1)) if t else None
    if time_ms is not None and time_ms > MAX_TIME_MS:
        return False
    return Ssc32GroupMove(t_us, tuple(moves), time_ms)


class Ssc32CommandDecoder:
    """Host -> board ASCII -> commands. Never raises; independent of how bytes are split."""

    def __init__(self) -> None:
        self.counters = CodecCounters()
        self._buf = bytearray()
        self._discarding = False     # inside a line longer than MAX_LINE

    def _drop(self, n: int, new_run: bool = True) -> None:
        self.counters.garbage_bytes += n
        if new_run:
            self.counters.resyncs += 1

    def feed(self, data: bytes, t_us: int) -> list[Ssc32Command]:
        self.counters.bytes_in += len(data)
        buf = self._buf
        buf += data
        out: list[Ssc32Command] = []
        while True:
            end = buf.find(b"\r")
            if end < 0:
                if len(buf) > MAX_LINE:
                    self._drop(len(buf), new_run=not self._discarding)
                    self._discarding = True
                    buf.clear()
                break
            raw = bytes(buf[:end])
            del buf[:end + 1]
            if self._discarding:
                self._drop(len(raw) + 1, new_run=False)
                self._discarding = False
                continue
            if len(raw) > MAX_LINE:
                self._drop(len(raw) + 1)
                continue
            self._line(raw, t_us, out)
        return out

    def _line(self, raw: bytes, t_us: int, out: list[Ssc32Command]) -> None:
        line = raw.replace(b" ", b"").replace(b"\n", b"")
        if not line:
            return
        starts = [0] + [i for i in range(1, len(line)) if line[i] in b"#Q"]
        malformed = False
        for start in starts:
            parsed = _parse_line(t_us, line[start:])
            if parsed is None:
                continue
            if parsed is False:         # well formed but impossible: garbage glued in front of a
                malformed = True        # command ("#1P1" + "#0P1500") must not hide the command
                continue
            if start:
                self._drop(start)
            self.counters.frames += 1
            out.append(parsed)
            return
        if malformed:
            self.counters.malformed += 1
        else:
            self._drop(len(raw) + 1)


class Ssc32ReplyDecoder:
    """Board -> host bytes -> movement status; anything but '.' and '+' is garbage."""

    def __init__(self) -> None:
        self.counters = CodecCounters()
        self._dropping = False

    def feed(self, data: bytes, t_us: int) -> list[MovementStatus]:
        self.counters.bytes_in += len(data)
        out = []
        for b in data:
            if b in (DONE, MOVING):
                out.append(MovementStatus(t_us, b == MOVING))
                self.counters.frames += 1
                self._dropping = False
            else:
                self.counters.garbage_bytes += 1
                if not self._dropping:
                    self.counters.resyncs += 1
                    self._dropping = True
        return out
