"""Crossbow MNAV100CA 'SS' servo packet: the MNAV's own servo outputs as a ``ServoCodec``.

Layout (24 bytes; protocols.md "Crossbow MNAV100CA", checked against the public
``mnav_send_servo_cmd``):

| bytes   | content                                                        |
|---------|----------------------------------------------------------------|
| 0-3     | ``55 55 53 53`` ('U' 'U' 'S' 'S')                              |
| 4-21    | 9 x uint16 big-endian servo values, neutral 32768              |
| 22-23   | checksum, uint16 big-endian = (0xA6 + sum of bytes [4..21]) & 0xFFFF |

0xA6 = 0x53 + 0x53: the checksum is the MNAV's usual sum of bytes [2 .. len-3].

*Unresolved in the docs: microseconds <-> servo units.* The public driver only writes
``32768 + normalised * 32768`` for a normalised command in [-1, 1]. Chosen here, and
configurable through ``SsScale``: a linear map with ``neutral_counts`` (32768) at
``neutral_us`` (1500 us) and ``counts_per_us`` = 32767 / 500, so 1000 us -> 1 and
2000 us -> 65535: the full uint16 range spans the usual 1000..2000 us servo range
symmetrically. A width that maps outside 0..65535 is refused (``PwmRangeError``).
Channels not in a ``PulseTargets`` are sent at neutral (the public driver pads the ninth
slot the same way).

``SsDecoder`` (for the MNAV emulator and ``dump``) finds ``55 55 53 53``, checks the
checksum, and resynchronises: bytes before a header are garbage; after a checksum failure
it skips one byte and searches again. Other MNAV host commands (``55 55 53 46 ...``)
are not 'SS' packets and count as garbage here. Never raises.
"""

from __future__ import annotations

import math
import struct
from dataclasses import dataclass
from typing import Sequence

from firmware_py.drivers.counters import CodecCounters
from firmware_py.drivers.pwm import PwmRangeError
from firmware_py.kernel.messages import PulseTargets

HEADER = b"\x55\x55\x53\x53"
PACKET_LENGTH = 24
CHANNEL_COUNT = 9
NEUTRAL_COUNTS = 32768
CHECKSUM_SEED = 0xA6
_VALUES = struct.Struct(">9H")


def checksum(values_bytes: bytes) -> int:
    """(0xA6 + sum of the 18 value bytes [4..21]) & 0xFFFF."""
    return (CHECKSUM_SEED + sum(values_bytes)) & 0xFFFF


@dataclass(frozen=True, slots=True)
class SsScale:
    """Microseconds <-> 'SS' servo units: linear, ``neutral_counts`` at ``neutral_us``."""

    neutral_us: float = 1500.0
    counts_per_us: float = 32767.0 / 500.0
    neutral_counts: int = NEUTRAL_COUNTS

    def __post_init__(self) -> None:
        if not (math.isfinite(self.neutral_us) and math.isfinite(self.counts_per_us) and self.counts_per_us > 0
                and 0 <= self.neutral_counts <= 0xFFFF):
            raise PwmRangeError(f"unusable 'SS' scale {self}")

    def to_counts(self, pulse_us: float) -> int:
        counts = round(self.neutral_counts + (pulse_us - self.neutral_us) * self.counts_per_us) \
            if math.isfinite(pulse_us) else -1
        if not 0 <= counts <= 0xFFFF:
            raise PwmRangeError(f"pulse {pulse_us!r} us is outside what an 'SS' packet carries "
                                f"({self.to_us(0):.2f}..{self.to_us(0xFFFF):.2f} us)")
        return int(counts)

    def to_us(self, counts: int) -> float:
        return self.neutral_us + (counts - self.neutral_counts) / self.counts_per_us


DEFAULT_SCALE = SsScale()


@dataclass(frozen=True, slots=True)
class SsPacket:
    """A decoded 'SS' packet: the nine raw servo values."""

    t_us: int
    channel_counts: tuple[int, ...]


def encode_counts(channel_counts: Sequence[int]) -> bytes:
    """The 24-byte packet of nine raw servo values."""
    if len(channel_counts) != CHANNEL_COUNT:
        raise PwmRangeError(f"an 'SS' packet carries {CHANNEL_COUNT} values, not {len(channel_counts)}")
    for v in channel_counts:
        if isinstance(v, bool) or not isinstance(v, int) or not 0 <= v <= 0xFFFF:
            raise PwmRangeError(f"'SS' servo value {v!r} is outside 0..65535")
    values = _VALUES.pack(*channel_counts)
    return HEADER + values + checksum(values).to_bytes(2, "big")


@dataclass(frozen=True, slots=True)
class SsCodec:
    """Pulse widths in microseconds -> one 'SS' packet (a ``ServoCodec``)."""

    scale: SsScale = DEFAULT_SCALE

    def encode_targets(self, targets: PulseTargets) -> bytes:
        counts = [self.scale.neutral_counts] * CHANNEL_COUNT
        seen = set()
        for channel, width in targets.pulses_us:
            if isinstance(channel, bool) or not isinstance(channel, int) or not 0 <= channel < CHANNEL_COUNT:
                raise PwmRangeError(f"'SS' channel {channel!r} is outside 0..{CHANNEL_COUNT - 1}")
            if channel in seen:
                raise PwmRangeError(f"channel {channel} appears twice in {targets.pulses_us}")
            seen.add(channel)
            counts[channel] = self.scale.to_counts(width)
        return encode_counts(counts)

    def targets(self, packet: SsPacket) -> PulseTargets:
        """The pulse widths a decoded packet asks for (every channel)."""
        return PulseTargets(packet.t_us, tuple((ch, self.scale.to_us(c)) for ch, c in enumerate(packet.channel_counts)))


def decode_packet(packet: bytes, scale: SsScale = DEFAULT_SCALE) -> tuple[float, ...] | None:
    """The nine pulse widths (us) of one complete packet, or None if it is not a valid one."""
    if len(packet) != PACKET_LENGTH or packet[:4] != HEADER:
        return None
    values = packet[4:22]
    if checksum(values) != int.from_bytes(packet[22:24], "big"):
        return None
    return tuple(scale.to_us(c) for c in _VALUES.unpack(values))


class SsDecoder:
    """Host -> MNAV bytes -> 'SS' packets. Never raises; independent of how bytes are split."""

    def __init__(self) -> None:
        self.counters = CodecCounters()
        self._buf = bytearray()
        self._dropping = False

    def _drop(self, n: int) -> None:
        if n <= 0:
            return
        self.counters.garbage_bytes += n
        if not self._dropping:
            self.counters.resyncs += 1
            self._dropping = True

    def feed(self, data: bytes, t_us: int) -> list[SsPacket]:
        self.counters.bytes_in += len(data)
        buf = self._buf
        buf += data
        out: list[SsPacket] = []
        while True:
            start = buf.find(HEADER)
            if start < 0:
                # keep the longest tail that may begin a header
                keep = next((k for k in (3, 2, 1) if len(buf) >= k and buf[-k:] == HEADER[:k]), 0)
                self._drop(len(buf) - keep)
                del buf[:len(buf) - keep]
                break
            self._drop(start)
            del buf[:start]
            if len(buf) < PACKET_LENGTH:
                break
            values = bytes(buf[4:22])
            if checksum(values) != int.from_bytes(buf[22:24], "big"):
                self.counters.checksum_errors += 1
                self._drop(1)
                del buf[:1]
                continue
            out.append(SsPacket(t_us, _VALUES.unpack(values)))
            self.counters.frames += 1
            self._dropping = False
            del buf[:PACKET_LENGTH]
        return out
