"""Pololu Maestro servo controller codec: pure bytes <-> commands, no I/O.

Wire format (Pololu Maestro Servo Controller User's Guide, "Serial Servo Commands"):

* A command is a command byte with bit 7 set followed by data bytes with bit 7 clear; 14-bit
  values travel as two data bytes, low 7 bits first (``v & 0x7F, (v >> 7) & 0x7F``).
* Compact protocol: ``cmd, data...``. Pololu protocol: ``0xAA, device, cmd & 0x7F, data...``
  (device number 0..127, factory default 12); a lone ``0xAA`` is the baud-rate indication byte.
* Mini SSC: ``0xFF, channel + offset, position 0..254`` (8-bit, about a neutral and a range
  stored on the device). Its data bytes may have bit 7 set.

| command              | byte | data                                   | reply                  |
|----------------------|------|----------------------------------------|------------------------|
| Set Target           | 0x84 | channel, target lo7, hi7 (quarter-us)  | --                     |
| Set Multiple Targets | 0x9F | count, first channel, count x (lo, hi) | --  (Mini Maestro only)|
| Set Speed            | 0x87 | channel, speed lo7, hi7                | --                     |
| Set Acceleration     | 0x89 | channel, accel lo7, hi7 (0..255)       | --                     |
| Get Position         | 0x90 | channel                                | position, 2 bytes LE   |
| Get Moving State     | 0x93 | --                                     | 0x00 or 0x01           |
| Get Errors           | 0xA1 | --                                     | error bits, 2 bytes LE |
| Go Home              | 0xA2 | --                                     | --                     |

Units: targets and positions in quarter-microseconds (``_qus``: 1500 us -> 6000; 0 = off,
no pulses); speed in (0.25 us)/(10 ms); acceleration in (0.25 us)/(10 ms)/(80 ms) (these
units hold for the 20 ms servo period; a Mini Maestro with another period scales them).

Decisions, all documented in the guide's terms:

* ``MaestroCodec`` refuses (``PwmRangeError``) a pulse outside its ``[min_us, max_us]``, by
  default the factory channel limits 992..2000 us that the Maestro would silently clamp to;
  set them to the limits configured on the board (at most 64..4080 us). ``off()`` is the
  only way to send target 0.
* Not implemented: CRC-7 mode (factory default is off), Set PWM (0x8A), the script commands
  (0xA4, 0xA7, 0xA8, 0xAE): the decoder treats their command bytes as garbage.
* ``MaestroCommandDecoder`` resynchronises on the bit-7 rule: a byte with bit 7 clear where a
  command byte is expected, or a command byte inside an unfinished command, is dropped
  (counted in ``resyncs``/``garbage_bytes``: on the real board, a serial protocol error).
  Mini SSC decoding is off by default (then 0xFF is garbage like any unknown command byte);
  the emulator turns it on, because the real Maestro always accepts it.
* ``MaestroReplyDecoder``: replies carry no framing, so the host says what it asked
  (``expect_*``) and the decoder matches bytes to questions in order; a question left
  unanswered for ``timeout_us`` is dropped with any partial reply (counted).
"""

from __future__ import annotations

import math
from collections import deque
from dataclasses import dataclass
from typing import Iterable, Literal, Union

from firmware_py.drivers.counters import CodecCounters
from firmware_py.drivers.pwm import PwmRangeError
from firmware_py.kernel.messages import PulseTargets

SET_TARGET = 0x84
SET_MULTIPLE_TARGETS = 0x9F
SET_SPEED = 0x87
SET_ACCELERATION = 0x89
GET_POSITION = 0x90
GET_MOVING_STATE = 0x93
GET_ERRORS = 0xA1
GO_HOME = 0xA2
POLOLU_START = 0xAA
MINI_SSC_START = 0xFF

DEFAULT_DEVICE_NUMBER = 12
FIELD_MAX = 0x3FFF                  # 14 bits in two data bytes
MAX_ACCELERATION = 255
MAX_CHANNEL = 0x7F                  # one data byte; real boards have 6, 12, 18 or 24 channels
MINI_SSC_MAX_POSITION = 254
HARDWARE_MIN_US = 64.0              # the widest Min/Max a Maestro channel can be set to
HARDWARE_MAX_US = 4080.0
FACTORY_MIN_US = 992.0              # factory channel settings
FACTORY_MAX_US = 2000.0
QUS_PER_US = 4

# the two-byte error register (cleared by Get Errors)
ERROR_SERIAL_SIGNAL = 1 << 0
ERROR_SERIAL_OVERRUN = 1 << 1
ERROR_SERIAL_BUFFER_FULL = 1 << 2
ERROR_SERIAL_CRC = 1 << 3
ERROR_SERIAL_PROTOCOL = 1 << 4
ERROR_SERIAL_TIMEOUT = 1 << 5
ERROR_SCRIPT_STACK = 1 << 6
ERROR_SCRIPT_CALL_STACK = 1 << 7
ERROR_SCRIPT_PROGRAM_COUNTER = 1 << 8


# --- host -> device commands ------------------------------------------------------------
# ``device`` is the Pololu-protocol device number, None for the compact protocol.


@dataclass(frozen=True, slots=True)
class SetTarget:
    """Pulse width to transmit on a channel, quarter-microseconds; 0 stops the pulses."""

    t_us: int
    channel: int
    target_qus: int
    device: int | None = None


@dataclass(frozen=True, slots=True)
class SetMultipleTargets:
    """Targets of consecutive channels from ``first_channel`` (Mini Maestro 12/18/24 only)."""

    t_us: int
    first_channel: int
    targets_qus: tuple[int, ...]
    device: int | None = None


@dataclass(frozen=True, slots=True)
class SetSpeed:
    """Speed limit of a channel, (0.25 us)/(10 ms); 0 = unlimited."""

    t_us: int
    channel: int
    speed_qus_per_10ms: int
    device: int | None = None


@dataclass(frozen=True, slots=True)
class SetAcceleration:
    """Acceleration limit of a channel, (0.25 us)/(10 ms)/(80 ms), 0..255; 0 = unlimited."""

    t_us: int
    channel: int
    accel_qus_per_10ms_80ms: int
    device: int | None = None


@dataclass(frozen=True, slots=True)
class GetPosition:
    """Ask for a channel's current pulse width (answered with two bytes, little-endian)."""

    t_us: int
    channel: int
    device: int | None = None


@dataclass(frozen=True, slots=True)
class GetMovingState:
    """Ask whether any servo is still moving towards its target (answered with one byte)."""

    t_us: int
    device: int | None = None


@dataclass(frozen=True, slots=True)
class GetErrors:
    """Ask for (and clear) the error register (answered with two bytes, little-endian)."""

    t_us: int
    device: int | None = None


@dataclass(frozen=True, slots=True)
class GoHome:
    """Send every channel to its home position (the board's "on startup or error" setting)."""

    t_us: int
    device: int | None = None


@dataclass(frozen=True, slots=True)
class MiniSscSetTarget:
    """Mini SSC 8-bit target: ``channel`` includes the board's Mini SSC offset; 127 = neutral."""

    t_us: int
    channel: int
    position: int


MaestroCommand = Union[SetTarget, SetMultipleTargets, SetSpeed, SetAcceleration, GetPosition,
                       GetMovingState, GetErrors, GoHome, MiniSscSetTarget]


# --- device -> host replies -------------------------------------------------------------


@dataclass(frozen=True, slots=True)
class PositionReply:
    t_us: int
    channel: int
    position_qus: int

    @property
    def position_us(self) -> float:
        return self.position_qus / QUS_PER_US


@dataclass(frozen=True, slots=True)
class MovingStateReply:
    t_us: int
    moving: bool


@dataclass(frozen=True, slots=True)
class ErrorsReply:
    t_us: int
    error_bits: int


MaestroReply = Union[PositionReply, MovingStateReply, ErrorsReply]


# --- field-level encoders (any value the wire can carry) ----------------------------------


def _field(name: str, value: int, maximum: int) -> int:
    if isinstance(value, bool) or not isinstance(value, int) or not 0 <= value <= maximum:
        raise PwmRangeError(f"Maestro {name} {value!r} is outside 0..{maximum}")
    return value


def _split14(value: int) -> tuple[int, int]:
    return value & 0x7F, (value >> 7) & 0x7F


def _packet(command: int, data: Iterable[int], device: int | None) -> bytes:
    if device is None:
        return bytes((command, *data))
    _field("device number", device, 0x7F)
    return bytes((POLOLU_START, device, command & 0x7F, *data))


def encode_set_target(channel: int, target_qus: int, device: int | None = None) -> bytes:
    _field("channel", channel, MAX_CHANNEL)
    return _packet(SET_TARGET, (channel, *_split14(_field("target", target_qus, FIELD_MAX))), device)


def encode_set_multiple_targets(first_channel: int, targets_qus: tuple[int, ...] | list[int],
                                device: int | None = None) -> bytes:
    if not 1 <= len(targets_qus) <= MAX_CHANNEL:
        raise PwmRangeError(f"Set Multiple Targets takes 1..{MAX_CHANNEL} targets, not {len(targets_qus)}")
    _field("channel", first_channel, MAX_CHANNEL)
    _field("last channel", first_channel + len(targets_qus) - 1, MAX_CHANNEL)
    data = [len(targets_qus), first_channel]
    for target in targets_qus:
        data.extend(_split14(_field("target", target, FIELD_MAX)))
    return _packet(SET_MULTIPLE_TARGETS, data, device)


def encode_set_speed(channel: int, speed_qus_per_10ms: int, device: int | None = None) -> bytes:
    _field("channel", channel, MAX_CHANNEL)
    return _packet(SET_SPEED, (channel, *_split14(_field("speed", speed_qus_per_10ms, FIELD_MAX))), device)


def encode_set_acceleration(channel: int, accel_qus_per_10ms_80ms: int, device: int | None = None) -> bytes:
    _field("channel", channel, MAX_CHANNEL)
    accel = _field("acceleration", accel_qus_per_10ms_80ms, MAX_ACCELERATION)
    return _packet(SET_ACCELERATION, (channel, *_split14(accel)), device)


def encode_get_position(channel: int, device: int | None = None) -> bytes:
    return _packet(GET_POSITION, (_field("channel", channel, MAX_CHANNEL),), device)


def encode_get_moving_state(device: int | None = None) -> bytes:
    return _packet(GET_MOVING_STATE, (), device)


def encode_get_errors(device: int | None = None) -> bytes:
    return _packet(GET_ERRORS, (), device)


def encode_go_home(device: int | None = None) -> bytes:
    return _packet(GO_HOME, (), device)


def encode_mini_ssc(channel: int, position: int) -> bytes:
    return bytes((MINI_SSC_START, _field("Mini SSC channel", channel, 254),
                  _field("Mini SSC position", position, MINI_SSC_MAX_POSITION)))


def encode_command(command: MaestroCommand) -> bytes:
    """The bytes of any decoded command (round trips, replaying a dump)."""
    match command:
        case SetTarget():
            return encode_set_target(command.channel, command.target_qus, command.device)
        case SetMultipleTargets():
            return encode_set_multiple_targets(command.first_channel, command.targets_qus, command.device)
        case SetSpeed():
            return encode_set_speed(command.channel, command.speed_qus_per_10ms, command.device)
        case SetAcceleration():
            return encode_set_acceleration(command.channel, command.accel_qus_per_10ms_80ms, command.device)
        case GetPosition():
            return encode_get_position(command.channel, command.device)
        case GetMovingState():
            return encode_get_moving_state(command.device)
        case GetErrors():
            return encode_get_errors(command.device)
        case GoHome():
            return encode_go_home(command.device)
        case MiniSscSetTarget():
            return encode_mini_ssc(command.channel, command.position)
    raise TypeError(f"not a Maestro command: {command!r}")


def encode_position_reply(position_qus: int) -> bytes:
    """What the board answers to Get Position (device side: the emulator)."""
    return _field("position", position_qus, 0xFFFF).to_bytes(2, "little")


def encode_errors_reply(error_bits: int) -> bytes:
    return _field("error register", error_bits, 0xFFFF).to_bytes(2, "little")


def encode_moving_state_reply(moving: bool) -> bytes:
    return b"\x01" if moving else b"\x00"


# --- the codec the actuator output uses ----------------------------------------------------


@dataclass(frozen=True, slots=True)
class MaestroCodec:
    """Pulse widths in microseconds -> Maestro bytes, in either protocol (a ``ServoCodec``).

    ``channel_count`` and ``[min_us, max_us]`` describe the board as configured; anything
    outside them is refused at encode time. ``multiple_targets`` sends runs of consecutive
    channels as one Set Multiple Targets (Mini Maestro 12/18/24 only; off by default).
    """

    protocol: Literal["compact", "pololu"] = "compact"
    device_number: int = DEFAULT_DEVICE_NUMBER
    channel_count: int = 24
    min_us: float = FACTORY_MIN_US
    max_us: float = FACTORY_MAX_US
    multiple_targets: bool = False

    def __post_init__(self) -> None:
        if self.protocol not in ("compact", "pololu"):
            raise PwmRangeError(f"Maestro protocol {self.protocol!r}: expected 'compact' or 'pololu'")
        _field("device number", self.device_number, 0x7F)
        _field("channel count", self.channel_count, MAX_CHANNEL + 1)
        if not (HARDWARE_MIN_US <= self.min_us < self.max_us <= HARDWARE_MAX_US):
            raise PwmRangeError(f"Maestro limits {self.min_us}..{self.max_us} us: need "
                                f"{HARDWARE_MIN_US} <= min < max <= {HARDWARE_MAX_US}")

    @property
    def device(self) -> int | None:
        return self.device_number if self.protocol == "pololu" else None

    def _channel(self, channel: int) -> int:
        if isinstance(channel, bool) or not isinstance(channel, int) or not 0 <= channel < self.channel_count:
            raise PwmRangeError(f"Maestro channel {channel!r} is outside 0..{self.channel_count - 1}")
        return channel

    def target_qus(self, pulse_us: float) -> int:
        """A pulse width in quarter-microseconds, refused outside ``[min_us, max_us]``."""
        if not (math.isfinite(pulse_us) and self.min_us <= pulse_us <= self.max_us):
            raise PwmRangeError(f"pulse {pulse_us!r} us is outside the Maestro's {self.min_us}..{self.max_us} us")
        return int(round(pulse_us * QUS_PER_US))

    def set_target(self, channel: int, pulse_us: float) -> bytes:
        return encode_set_target(self._channel(channel), self.target_qus(pulse_us), self.device)

    def off(self, channel: int) -> bytes:
        """Target 0: the channel stops sending pulses (an ESC then goes to its own failsafe)."""
        return encode_set_target(self._channel(channel), 0, self.device)

    def encode_targets(self, targets: PulseTargets) -> bytes:
        pairs = [(self._channel(ch), self.target_qus(width)) for ch, width in targets.pulses_us]
        if len({ch for ch, _ in pairs}) != len(pairs):
            raise PwmRangeError(f"a channel appears twice in {targets.pulses_us}")
        if not self.multiple_targets:
            return b"".join(encode_set_target(ch, q, self.device) for ch, q in pairs)
        out = []
        run: list[tuple[int, int]] = []
        for ch, q in sorted(pairs):
            if run and ch != run[-1][0] + 1:
                out.append(self._run(run))
                run = []
            run.append((ch, q))
        if run:
            out.append(self._run(run))
        return b"".join(out)

    def _run(self, run: list[tuple[int, int]]) -> bytes:
        if len(run) == 1:
            return encode_set_target(run[0][0], run[0][1], self.device)
        return encode_set_multiple_targets(run[0][0], [q for _, q in run], self.device)

    def set_speed(self, channel: int, speed_qus_per_10ms: int) -> bytes:
        return encode_set_speed(self._channel(channel), speed_qus_per_10ms, self.device)

    def set_acceleration(self, channel: int, accel_qus_per_10ms_80ms: int) -> bytes:
        return encode_set_acceleration(self._channel(channel), accel_qus_per_10ms_80ms, self.device)

    def get_position(self, channel: int) -> bytes:
        return encode_get_position(self._channel(channel), self.device)

    def get_moving_state(self) -> bytes:
        return encode_get_moving_state(self.device)

    def get_errors(self) -> bytes:
        return encode_get_errors(self.device)

    def go_home(self) -> bytes:
        return encode_go_home(self.device)


# --- decoders ------------------------------------------------------------------------------

_FIXED_DATA = {SET_TARGET: 3, SET_SPEED: 3, SET_ACCELERATION: 3, GET_POSITION: 1,
               GET_MOVING_STATE: 0, GET_ERRORS: 0, GO_HOME: 0}


class MaestroCommandDecoder:
    """Host -> device bytes -> Maestro commands (the emulator's input, the ``dump`` tool).

    ``feed`` never raises; the result does not depend on how the bytes are split. Counters:
    ``frames`` commands decoded, ``resyncs``/``garbage_bytes`` runs and bytes dropped,
    ``malformed`` well-framed commands with impossible content (Set Multiple Targets of
    zero channels, an acceleration above 255); ``baud_indications`` lone 0xAA bytes.
    """

    def __init__(self, mini_ssc: bool = False) -> None:
        self.mini_ssc = mini_ssc
        self.counters = CodecCounters()
        self.baud_indications = 0
        self._buf = bytearray()
        self._dropping = False

    def _drop(self, n: int) -> None:
        self.counters.garbage_bytes += n
        if not self._dropping:
            self.counters.resyncs += 1
            self._dropping = True

    def feed(self, data: bytes, t_us: int) -> list[MaestroCommand]:
        self.counters.bytes_in += len(data)
        buf = self._buf
        buf += data
        out: list[MaestroCommand] = []
        pos, n = 0, len(buf)
        while pos < n:
            b = buf[pos]
            if b == MINI_SSC_START and self.mini_ssc:
                if n - pos < 3:
                    break
                if buf[pos + 1] == MINI_SSC_START:      # interrupted by a new Mini SSC command
                    self._drop(1)
                    pos += 1
                    continue
                if buf[pos + 2] == MINI_SSC_START:
                    self._drop(2)
                    pos += 2
                    continue
                self._emit(out, MiniSscSetTarget(t_us, buf[pos + 1], buf[pos + 2]))
                pos += 3
                continue
            if b < 0x80:                                # a data byte where a command belongs
                self._drop(1)
                pos += 1
                continue
            device: int | None = None
            header = 1
            command = b
            if b == POLOLU_START:
                if n - pos < 2:
                    break
                if buf[pos + 1] >= 0x80:                # a lone 0xAA: baud-rate indication
                    self.baud_indications += 1
                    pos += 1
                    continue
                if n - pos < 3:
                    break
                if buf[pos + 2] >= 0x80:                # interrupted after the device number
                    self._drop(2)
                    pos += 2
                    continue
                device, command, header = buf[pos + 1], buf[pos + 2] | 0x80, 3
            if command == SET_MULTIPLE_TARGETS:
                if n - pos < header + 1:
                    break
                count = buf[pos + header]
                length = 2 + 2 * count if count < 0x80 else 1   # a bit-7 count is caught below
            elif command in _FIXED_DATA:
                length = _FIXED_DATA[command]
            else:                                       # unknown (or unsupported) command byte
                self._drop(header)
                pos += header
                continue
            start = pos + header
            available = min(n, start + length)
            interrupt = next((j for j in range(start, available) if buf[j] >= 0x80), -1)
            if interrupt >= 0:
                self._drop(interrupt - pos)
                pos = interrupt
                continue
            if available < start + length:
                break
            self._emit(out, self._command(t_us, command, bytes(buf[start:start + length]), device))
            pos = start + length
        del buf[:pos]
        return out

    def _emit(self, out: list[MaestroCommand], command: MaestroCommand | None) -> None:
        self._dropping = False
        if command is None:
            self.counters.malformed += 1
        else:
            self.counters.frames += 1
            out.append(command)

    @staticmethod
    def _command(t_us: int, command: int, d: bytes, device: int | None) -> MaestroCommand | None:
        if command == SET_TARGET:
            return SetTarget(t_us, d[0], d[1] | d[2] << 7, device)
        if command == SET_SPEED:
            return SetSpeed(t_us, d[0], d[1] | d[2] << 7, device)
        if command == SET_ACCELERATION:
            accel = d[1] | d[2] << 7
            return SetAcceleration(t_us, d[0], accel, device) if accel <= MAX_ACCELERATION else None
        if command == GET_POSITION:
            return GetPosition(t_us, d[0], device)
        if command == GET_MOVING_STATE:
            return GetMovingState(t_us, device)
        if command == GET_ERRORS:
            return GetErrors(t_us, device)
        if command == GO_HOME:
            return GoHome(t_us, device)
        count, first = d[0], d[1]                       # SET_MULTIPLE_TARGETS
        if count == 0 or first + count - 1 > MAX_CHANNEL:
            return None
        targets = tuple(d[2 + 2 * i] | d[3 + 2 * i] << 7 for i in range(count))
        return SetMultipleTargets(t_us, first, targets, device)


@dataclass(frozen=True, slots=True)
class _Question:
    kind: Literal["position", "moving", "errors"]
    channel: int
    t_us: int
    length: int


class MaestroReplyDecoder:
    """Device -> host bytes -> replies, matched in order to the questions the host asked.

    Call ``expect_*`` when writing a query. Bytes that arrive while nothing is asked are
    garbage; a question unanswered ``timeout_us`` after it was asked is dropped with any
    partial reply (``timeouts``, and one resync). Never raises.
    """

    def __init__(self, timeout_us: int = 100_000) -> None:
        self.timeout_us = timeout_us
        self.counters = CodecCounters()
        self.timeouts = 0
        self._questions: deque[_Question] = deque()
        self._buf = bytearray()
        self._dropping = False       # inside a run of unasked-for bytes (one resync per run)

    @property
    def pending(self) -> int:
        return len(self._questions)

    def expect_position(self, channel: int, t_us: int) -> None:
        self._questions.append(_Question("position", channel, t_us, 2))

    def expect_moving_state(self, t_us: int) -> None:
        self._questions.append(_Question("moving", 0, t_us, 1))

    def expect_errors(self, t_us: int) -> None:
        self._questions.append(_Question("errors", 0, t_us, 2))

    def expire(self, t_us: int) -> None:
        """Drop the questions older than the timeout (also done by every ``feed``)."""
        while self._questions and t_us - self._questions[0].t_us > self.timeout_us:
            self._questions.popleft()
            self.timeouts += 1
            self.counters.resyncs += 1
            self.counters.garbage_bytes += len(self._buf)
            self._buf.clear()
            self._dropping = False

    def feed(self, data: bytes, t_us: int) -> list[MaestroReply]:
        self.counters.bytes_in += len(data)
        self.expire(t_us)
        out: list[MaestroReply] = []
        buf = self._buf
        buf += data
        while buf:
            if not self._questions:
                self.counters.garbage_bytes += len(buf)
                if not self._dropping:
                    self.counters.resyncs += 1
                    self._dropping = True
                buf.clear()
                break
            self._dropping = False
            q = self._questions[0]
            if len(buf) < q.length:
                break
            raw = bytes(buf[:q.length])
            del buf[:q.length]
            self._questions.popleft()
            if q.kind == "position":
                out.append(PositionReply(t_us, q.channel, int.from_bytes(raw, "little")))
            elif q.kind == "errors":
                out.append(ErrorsReply(t_us, int.from_bytes(raw, "little")))
            elif raw[0] in (0, 1):
                out.append(MovingStateReply(t_us, raw[0] == 1))
            else:
                self.counters.malformed += 1
                continue
            self.counters.frames += 1
        return out
