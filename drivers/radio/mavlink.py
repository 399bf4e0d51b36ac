"""MAVLink 2 codec for the radio modem and the base-station link (pymavlink, ardupilotmega
dialect): bytes in -> verified messages, messages -> frames. Pure: no I/O, no clock.

Framing is ours, decoding pymavlink's. pymavlink's own parser trusts a frame's length byte:
garbage holding a 0xFD (a modem banner, line noise) makes it swallow up to 280 bytes that
may hold good frames. ``feed`` instead finds a candidate frame at each magic byte, asks
pymavlink's ``decode`` to check its CRC (and signature) and unpack it, and on failure
moves on by one byte, so a good frame after garbage is never lost (``resyncs``,
``garbage_bytes``, ``checksum_errors`` as every codec here counts them).

Signing (MAVLink 2, a per-fleet 32-byte key): outgoing frames are signed; incoming frames
must carry a valid signature unless their message id is in ``unsigned_ok`` (by default
RADIO_STATUS, which a modem injects). Rejections are counted apart: ``unsigned_rejected``,
``bad_signature``, ``replayed`` (a signature timestamp not newer than the last one seen from
that link/system/component, or more than a minute behind ours for a new stream; or a frame
from our own system and component: one of ours sent back, since a modem never hears itself).
pymavlink's ``check_signature`` records a stream's timestamp *before* it checks the
signature, so one forged frame with a far-future timestamp would lock the real sender out;
ours checks the signature first. The signing timestamp (10 us units since 2015-01-01) is
advanced from the wall clock by ``set_time`` (injected; the runtime persists it) and by one
per signed frame.

Per-source sequence gaps give the link's loss (``lost``), per (system, component), from the
frames whose signature was verified (every frame on an unsigned link): a frame taken unsigned
(``unsigned_ok``) may carry anyone's system id, and is not counted in its sequence.
"""

from __future__ import annotations

import hashlib
import struct
from dataclasses import asdict, dataclass

from pymavlink.dialects.v20 import ardupilotmega as mavlink2

from firmware_py.drivers.radio.stats import seq_gap

MAV = mavlink2
V1, V2 = mavlink2.PROTOCOL_MARKER_V1, mavlink2.PROTOCOL_MARKER_V2
SIGNED = mavlink2.MAVLINK_IFLAG_SIGNED
SIGNATURE_LEN = mavlink2.MAVLINK_SIGNATURE_BLOCK_LEN
EPOCH_2015_UNIX_US = 1_420_070_400_000_000
NEW_STREAM_MAX_BEHIND = 6_000_000          # one minute, in 10 us units (the MAVLink signing spec)


class MavlinkError(ValueError):
    """A codec setting that cannot work (bad key, system id)."""


@dataclass
class MavCounters:
    bytes_in: int = 0
    frames: int = 0             # verified and decoded
    checksum_errors: int = 0
    resyncs: int = 0
    garbage_bytes: int = 0
    unknown_ids: int = 0        # candidates with an id the dialect does not know (skipped as garbage)
    unsigned_rejected: int = 0
    bad_signature: int = 0
    replayed: int = 0
    lost: int = 0               # frames missing from sequence-number gaps
    frames_out: int = 0
    bytes_out: int = 0

    def as_dict(self) -> dict[str, int]:
        return asdict(self)


class _Mavlink(mavlink2.MAVLink):
    """pymavlink's MAVLink with the signature checked before the replay bookkeeping."""

    codec: "MavCodec"

    def check_signature(self, msgbuf, src_system, src_component) -> bool:
        counters = self.codec.counters
        self.codec.signature_failed = True
        key = self.signing.secret_key
        if hashlib.sha256(key + bytes(msgbuf[:-6])).digest()[:6] != bytes(msgbuf[-6:]):
            counters.bad_signature += 1
            return False
        if src_system == self.codec.system_id and src_component == self.codec.component_id:
            counters.replayed += 1           # our own stream is never a new one to us
            return False
        link_id = msgbuf[-13]
        tlow, thigh = struct.unpack("<IH", bytes(msgbuf[-12:-6]))
        timestamp = tlow + (thigh << 32)
        stream = (link_id, src_system, src_component)
        last = self.signing.stream_timestamps.get(stream)
        if (timestamp <= last) if last is not None else (timestamp + NEW_STREAM_MAX_BEHIND < self.signing.timestamp):
            counters.replayed += 1
            return False
        self.signing.stream_timestamps[stream] = timestamp
        self.signing.timestamp = max(self.signing.timestamp, timestamp)
        self.codec.signature_failed = False
        return True


@dataclass
class StreamStats:
    """Frames received from one (system, component), and the gaps in their sequence numbers."""

    seq: int
    received: int = 1
    lost: int = 0


class MavCodec:
    def __init__(self, system_id: int, component_id: int = 1, key: bytes | None = None, link_id: int = 0,
                 unsigned_ok: frozenset[int] = frozenset({mavlink2.MAVLINK_MSG_ID_RADIO_STATUS})) -> None:
        if not (1 <= system_id <= 255 and 0 <= component_id <= 255):
            raise MavlinkError(f"system id {system_id} / component id {component_id} out of range")
        self.system_id, self.component_id = system_id, component_id
        self.counters = MavCounters()
        self.signature_failed = False
        self.unsigned_accepted = False       # the frame being decoded was taken unsigned
        self._mav = _Mavlink(None, srcSystem=system_id, srcComponent=component_id)
        self._mav.codec = self
        self._buf = bytearray()
        self.streams: dict[tuple[int, int], StreamStats] = {}
        self.unsigned_ok = unsigned_ok
        self.signing = key is not None
        if key is not None:
            if len(key) != 32:
                raise MavlinkError(f"a MAVLink signing key is 32 bytes, got {len(key)}")
            s = self._mav.signing
            s.secret_key = bytes(key)
            s.link_id = link_id
            s.sign_outgoing = True
            s.allow_unsigned_callback = self._allow_unsigned

    def _allow_unsigned(self, _mav, msg_id: int) -> bool:
        if msg_id in self.unsigned_ok and not self.signature_failed:
            self.unsigned_accepted = True
            return True
        if not self.signature_failed:
            self.counters.unsigned_rejected += 1
        return False

    # -- time -------------------------------------------------------------------------------

    @property
    def signing_timestamp(self) -> int:
        return self._mav.signing.timestamp

    def set_time(self, unix_us: int) -> None:
        """Move the signing timestamp up to the wall clock (it never goes back)."""
        s = self._mav.signing
        s.timestamp = max(s.timestamp, (int(unix_us) - EPOCH_2015_UNIX_US) // 10)

    # -- out --------------------------------------------------------------------------------

    def encode(self, msg) -> bytes:
        """The frame for ``msg`` from this system: sequence number, and signature if keyed."""
        frame = msg.pack(self._mav)
        self._mav.seq = (self._mav.seq + 1) % 256
        self.counters.frames_out += 1
        self.counters.bytes_out += len(frame)
        return bytes(frame)

    # -- in ---------------------------------------------------------------------------------

    def feed(self, data: bytes, t_us: int = 0) -> list:
        """Every verified message completed by ``data``, in order (``t_us`` is not used by
        the decoding; it is there for the common codec signature)."""
        buf = self._buf
        buf.extend(data)
        self.counters.bytes_in += len(data)
        out = []
        i = 0
        n = len(buf)
        skipping = False
        while i < n:
            magic = buf[i]
            if magic not in (V1, V2):
                i += 1
                self.counters.garbage_bytes += 1
                if not skipping:
                    self.counters.resyncs += 1
                    skipping = True
                continue
            length, flags_ok = self._candidate(buf, i)
            if length is None or n - i < length:
                # not all here yet; unless a whole good frame follows, which a real frame
                # would have to contain to its last CRC bit: then this magic was noise
                j = self._next_good(buf, i + 1)
                if j is None:
                    break
                self.counters.garbage_bytes += j - i
                if not skipping:
                    self.counters.resyncs += 1
                i = j
                skipping = False
                continue
            msg = self._decode(buf[i:i + length]) if flags_ok else None
            if msg is None:
                i += 1                       # not a frame here: look again from the next byte
                self.counters.garbage_bytes += 1
                if not skipping:
                    self.counters.resyncs += 1
                    skipping = True
                continue
            skipping = False
            i += length
            if msg is not False:
                out.append(msg)
        del buf[:i]
        return out

    @staticmethod
    def _candidate(buf: bytearray, i: int) -> tuple[int | None, bool]:
        """(frame length, flags valid) of a candidate frame at the magic byte ``i``; the
        length is None while the header is incomplete."""
        if buf[i] == V2:
            if len(buf) - i < 3:
                return None, False
            return 10 + buf[i + 1] + 2 + (SIGNATURE_LEN if buf[i + 2] & SIGNED else 0), not (buf[i + 2] & ~SIGNED)
        if len(buf) - i < 2:
            return None, False
        return 6 + buf[i + 1] + 2, True

    def _next_good(self, buf: bytearray, start: int) -> int | None:
        """The first position from ``start`` where a complete frame passes its CRC."""
        for j in range(start, len(buf)):
            if buf[j] not in (V1, V2):
                continue
            length, flags_ok = self._candidate(buf, j)
            if length is None or not flags_ok or len(buf) - j < length:
                continue
            if self._verifies(buf[j:j + length]):
                return j
        return None

    def _verifies(self, frame: bytearray) -> bool:
        """The CRC (with the message's CRC extra) holds; nothing is decoded or counted."""
        if frame[0] == V2:
            msg_id = frame[7] | frame[8] << 8 | frame[9] << 16
            sig = SIGNATURE_LEN if frame[2] & SIGNED else 0
        else:
            msg_id, sig = frame[5], 0
        kind = mavlink2.mavlink_map.get(msg_id)
        if kind is None:
            return False
        crc = mavlink2.x25crc(frame[1:len(frame) - 2 - sig])
        crc.accumulate(bytes((kind.crc_extra,)))
        return crc.crc == (frame[-2 - sig] | frame[-1 - sig] << 8)

    def _decode(self, frame: bytearray):
        """The message, False for a valid frame to drop (refused signature), or None when
        these bytes are not a frame (bad CRC or length, an id we cannot check)."""
        self.signature_failed = self.unsigned_accepted = False
        try:
            msg = self._mav.decode(bytearray(frame))
        except mavlink2.MAVError as exc:
            if "signature" in str(exc):
                return False
            self.counters.checksum_errors += "CRC" in str(exc)
            return None
        except Exception:                    # a payload pymavlink cannot unpack: not a frame
            return None
        if isinstance(msg, mavlink2.MAVLink_unknown):
            # pymavlink cannot check the CRC of a message it does not know (no CRC extra):
            # these bytes may be anything, so they are not taken as a frame
            self.counters.unknown_ids += 1
            return None
        if not self.unsigned_accepted:
            self._count_sequence(msg)
        self.counters.frames += 1
        return msg

    def _count_sequence(self, msg) -> None:
        key = (msg.get_srcSystem(), msg.get_srcComponent())
        seq = msg.get_seq()
        stream = self.streams.get(key)
        if stream is not None:
            gap = seq_gap(stream.seq, seq)
            stream.lost += gap
            stream.received += 1
            stream.seq = seq
            self.counters.lost += gap
        else:
            self.streams[key] = StreamStats(seq)
