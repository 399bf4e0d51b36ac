"""Crossbow MNAV100CA codec: pure bytes <-> messages, no I/O.

Device -> host frames: ``0x55 0x55``, a type byte, the payload, and a big-endian uint16
checksum = sum of bytes [2 .. len-3].

* 'S' (51 bytes): IMU block, 'F', servo status, 8 R/C channels.
* 'N' (86 bytes): IMU block, GPS sub-packet (its own 0x55 0x55 'G' header and checksum),
  'F', servo status, 8 R/C channels.
* 'I' (93 bytes): as 'N' with the attitude ('A', roll, pitch, yaw) before 'F'.
* 's' and 'n' are reported 100 Hz variants of the same lengths (unresolved): decoded with the
  same layouts.

Decisions on the unresolved points (configurable where it matters):

* ITOW: uint16 little-endian at [58-59] (``itow_bytes=2``, the documented layout); one later
  driver reads a uint32 at [58-61] (``itow_bytes=4``).
* A frame whose outer checksum passes but whose GPS sub-checksum fails still yields its IMU
  and R/C data; its GPS fields are dropped and counted in ``gps_checksum_errors``.
* A frame with a valid checksum but wrong markers ('F', 'G', 'A' in their places) is
  ``malformed``: skipped and counted.
* After a checksum failure the decoder skips one byte and searches again (a 0x55 0x55 inside
  a payload is not taken for a frame that does not check out).
* GPS fields are ``fresh`` only when they differ from the previous GPS fields (the receiver
  refreshes at about 4 Hz inside 50 Hz packets) and hold a position: all-zero latitude and
  longitude is the receiver's "no fix yet", never fresh.
* Manual override: R/C channel index 4 above 12000 means the hardwired pass-through is on.

Host -> device: the three documented commands (scaled mode, change baud, sample rate), built
by ``command`` with their checksums, and the 'SS' servo packet (``firmware_py.drivers.pwm.mnav_ss``).
The device drops commands that arrive back to back: ``COMMAND_SPACING_S`` apart at least.
"""

from __future__ import annotations

import struct
from dataclasses import dataclass

from firmware_py.drivers.counters import CodecCounters
from firmware_py.kernel.messages import AttitudeSample, GpsFix, ImuSample, RcInput

SYNC = b"\x55\x55"
LENGTHS = {ord("S"): 51, ord("s"): 51, ord("N"): 86, ord("n"): 86, ord("I"): 93}
MAX_LENGTH = max(LENGTHS.values())
COMMAND_SPACING_S = 0.2
MANUAL_OVERRIDE_THRESHOLD = 12000   # R/C channel index 4 above this: manual pass-through

# scale factors of the IMU block, SI per count
ACCEL_MPS2 = 5.98755e-4
GYRO_RADPS = 1.06526e-4
MAG_T = 6.10352e-5 * 1e-4          # 6.10352e-5 gauss per count; 1 gauss = 1e-4 tesla
TEMP_DEGC = 6.10352e-3
PRESSURE_ALT_M = 0.305176
AIRSPEED_MPS = 2.44141e-3
ATTITUDE_RAD = 1.06526e-4
GPS_VEL_MPS = 0.01
GPS_DEG = 1e-7
GPS_ALT_M = 1e-3

_IMU = struct.Struct(">14h")        # bytes [3..30]
_CHANNELS = struct.Struct(">8H")
_GPS = struct.Struct("<3i3i")       # vn ve vd lon lat alt at [34..57]
_ATT = struct.Struct(">3h")


def checksum(data: bytes | bytearray | memoryview) -> int:
    return sum(data) & 0xFFFF


def command(body: bytes) -> bytes:
    """A host -> device command frame: 0x55 0x55, ``body``, checksum of ``body``."""
    return SYNC + body + checksum(body).to_bytes(2, "big")


# the three documented commands (their checksums are checked by the tests)
CMD_SCALED_MODE = command(bytes.fromhex("53460100030053"))
CMD_CHANGE_BAUD = command(bytes.fromhex("57460100020003"))
CMD_SAMPLE_RATE = command(bytes.fromhex("53460100010002"))
FRAME_RATE_HZ = 50.0        # the sensor frames' rate in public use (the manual claims 100 Hz)


@dataclass(frozen=True)
class GpsFields:
    """The raw GPS sub-packet fields (counts), for the emulator and for staleness."""

    vn: int
    ve: int
    vd: int
    lon: int
    lat: int
    alt: int
    itow: int


class MnavDecoder:
    """Feed it bytes as they arrive; it returns the messages of every complete frame
    (``feed``: all stamped with one time; ``split`` then ``decode``: each frame with its own)."""

    def __init__(self, itow_bytes: int = 2) -> None:
        if itow_bytes not in (2, 4):
            raise ValueError(f"itow_bytes must be 2 or 4, got {itow_bytes}")
        self.itow_bytes = itow_bytes
        self.counters = CodecCounters()
        self.gps_checksum_errors = 0
        self.no_fix_frames = 0             # frames whose GPS block says "no fix" (zeros)
        self._buf = bytearray()
        self._skipped = 0                  # bytes skipped since the last good frame
        self._last_gps: GpsFields | None = None

    def feed(self, data: bytes, t_us: int) -> list[ImuSample | GpsFix | AttitudeSample | RcInput]:
        """The messages of every frame completed by ``data``, all stamped ``t_us``."""
        out: list = []
        for frame, _ in self.split(data):
            out.extend(self.decode(frame, t_us))
        return out

    def split(self, data: bytes) -> list[tuple[bytes, int]]:
        """The frames completed by ``data`` whose checksum passes, oldest first, each with the
        bytes skipped since the previous one (garbage, corrupted frames): ``decode`` each."""
        self.counters.bytes_in += len(data)
        buf = self._buf
        buf += data
        out: list[tuple[bytes, int]] = []
        pos = 0
        n = len(buf)
        while True:
            start = buf.find(SYNC, pos)
            if start < 0:
                # keep a trailing 0x55 that may begin the next sync (not one that ended a frame)
                keep = max(pos, n - 1) if n and buf[-1] == 0x55 else n
                self._drop(pos, keep)
                pos = keep
                break
            if start > pos:
                self._drop(pos, start)
            if start + 3 > n:
                pos = start
                break
            length = LENGTHS.get(buf[start + 2])
            if length is None:
                self._drop(start, start + 1)
                pos = start + 1
                continue
            if start + length > n:
                pos = start
                break
            frame = bytes(buf[start:start + length])
            if checksum(frame[2:-2]) != int.from_bytes(frame[-2:], "big"):
                self.counters.checksum_errors += 1
                self._drop(start, start + 1)
                pos = start + 1
                continue
            out.append((frame, self._skipped))
            self._skipped = 0
            pos = start + length
        del buf[:pos]
        if len(buf) > 4 * MAX_LENGTH:            # cannot happen with the logic above; bound anyway
            self._drop(0, len(buf) - MAX_LENGTH)
            del buf[:len(buf) - MAX_LENGTH]
        return out

    def decode(self, frame: bytes, t_us: int) -> list[ImuSample | GpsFix | AttitudeSample | RcInput]:
        """One frame of ``split`` -> its messages stamped ``t_us`` (none if it is malformed)."""
        messages = self._parse(frame, t_us)
        if messages is None:
            self.counters.malformed += 1
            return []
        self.counters.frames += 1
        return messages

    def _drop(self, start: int, end: int) -> None:
        if end > start:
            self.counters.resyncs += 1
            self.counters.garbage_bytes += end - start
            self._skipped += end - start

    def _parse(self, f: bytes, t_us: int) -> list | None:
        kind = chr(f[2]).upper()
        raw = _IMU.unpack_from(f, 3)
        imu = ImuSample(t_us, raw[0] * ACCEL_MPS2, raw[1] * ACCEL_MPS2, raw[2] * ACCEL_MPS2,
                        raw[3] * GYRO_RADPS, raw[4] * GYRO_RADPS, raw[5] * GYRO_RADPS,
                        raw[6] * MAG_T, raw[7] * MAG_T, raw[8] * MAG_T,
                        raw[9] * TEMP_DEGC, raw[10] * TEMP_DEGC, raw[11] * TEMP_DEGC,
                        raw[12] * PRESSURE_ALT_M, raw[13] * AIRSPEED_MPS)
        out: list = [imu]
        if kind == "S":
            tail = 31
        else:
            if f[31:33] != SYNC or f[33] != ord("G"):
                return None
            gps = self._gps(f, t_us)
            if gps is not None:
                out.append(gps)
            if kind == "N":
                tail = 66
            else:
                if f[66] != ord("A"):
                    return None
                roll, pitch, yaw = _ATT.unpack_from(f, 67)
                out.append(AttitudeSample(t_us, roll * ATTITUDE_RAD, pitch * ATTITUDE_RAD, yaw * ATTITUDE_RAD))
                tail = 73
        if f[tail] != ord("F"):
            return None
        channels = _CHANNELS.unpack_from(f, tail + 2)
        out.append(RcInput(t_us, channels, f[tail + 1], channels[4] > MANUAL_OVERRIDE_THRESHOLD))
        return out

    def _gps(self, f: bytes, t_us: int) -> GpsFix | None:
        if checksum(f[33:64]) != int.from_bytes(f[64:66], "big"):
            self.gps_checksum_errors += 1
            return None
        vn, ve, vd, lon, lat, alt = _GPS.unpack_from(f, 34)
        itow = int.from_bytes(f[58:58 + self.itow_bytes], "little")
        fields = GpsFields(vn, ve, vd, lon, lat, alt, itow)
        # a receiver without a fix yet sends zeros: not a fix at 0 N 0 E
        fixed = lat != 0 or lon != 0
        self.no_fix_frames += not fixed
        fresh = fields != self._last_gps and fixed
        self._last_gps = fields
        return GpsFix(t_us, lat * GPS_DEG, lon * GPS_DEG, alt * GPS_ALT_M, vn * GPS_VEL_MPS, ve * GPS_VEL_MPS,
                      vd * GPS_VEL_MPS, itow, fresh)


def _clip16(x: float) -> int:
    return max(-32768, min(32767, int(round(x))))


def imu_counts(imu: ImuSample) -> tuple[int, ...]:
    """SI -> the 14 int16 counts of the IMU block (rounded, saturated like the device)."""
    return tuple(_clip16(v / s) for v, s in (
        (imu.accel_x_mps2, ACCEL_MPS2), (imu.accel_y_mps2, ACCEL_MPS2), (imu.accel_z_mps2, ACCEL_MPS2),
        (imu.gyro_x_radps, GYRO_RADPS), (imu.gyro_y_radps, GYRO_RADPS), (imu.gyro_z_radps, GYRO_RADPS),
        (imu.mag_x_t, MAG_T), (imu.mag_y_t, MAG_T), (imu.mag_z_t, MAG_T),
        (imu.temp_x_degc, TEMP_DEGC), (imu.temp_y_degc, TEMP_DEGC), (imu.temp_z_degc, TEMP_DEGC),
        (imu.pressure_alt_m, PRESSURE_ALT_M), (imu.airspeed_mps, AIRSPEED_MPS)))


def gps_fields(gps: GpsFix) -> GpsFields:
    """SI -> the GPS sub-packet's counts."""
    return GpsFields(round(gps.vel_n_mps / GPS_VEL_MPS), round(gps.vel_e_mps / GPS_VEL_MPS),
                     round(gps.vel_d_mps / GPS_VEL_MPS), round(gps.lon_deg / GPS_DEG), round(gps.lat_deg / GPS_DEG),
                     round(gps.alt_m / GPS_ALT_M), gps.itow_ms)


def encode_frame(kind: str, imu: tuple[int, ...], channels: tuple[int, ...], servo_status: int = 0,
                 gps: GpsFields | None = None, attitude: tuple[int, int, int] | None = None,
                 itow_bytes: int = 2) -> bytes:
    """A device -> host frame from raw counts (the emulator's and the tests' encoder)."""
    if kind not in ("S", "s", "N", "n", "I"):
        raise ValueError(f"unknown MNAV packet type {kind!r}")
    body = bytearray([ord(kind)]) + _IMU.pack(*imu)
    if kind.upper() in ("N", "I"):
        if gps is None:
            raise ValueError(f"packet {kind!r} needs GPS fields")
        sub = bytearray(b"G") + _GPS.pack(gps.vn, gps.ve, gps.vd, gps.lon, gps.lat, gps.alt)
        sub += (gps.itow & (0xFFFF if itow_bytes == 2 else 0xFFFFFFFF)).to_bytes(itow_bytes, "little")
        sub += bytes(4 - (itow_bytes - 2))        # [60-63] zero (with a 2-byte ITOW)
        body += SYNC + sub + checksum(sub).to_bytes(2, "big")
        if kind == "I":
            if attitude is None:
                raise ValueError("packet 'I' needs the attitude")
            body += b"A" + _ATT.pack(*attitude)
    body += b"F" + bytes([servo_status & 0xFF]) + _CHANNELS.pack(*channels)
    frame = SYNC + body + checksum(body).to_bytes(2, "big")
    if len(frame) != LENGTHS[ord(kind)]:
        raise ValueError(f"internal: packet {kind!r} came out {len(frame)} bytes")   # a programming error
    return frame
