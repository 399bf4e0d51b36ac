"""Codec for the Linux input-event stream of the GPIO ``rotary-encoder`` driver (no I/O).

Reading ``/dev/input/eventN`` gives a sequence of 64-bit ``struct input_event`` records,
24 bytes each, in the machine's byte order (little-endian on x86-64 and arm64):

    offset  size  field
    0       8     tv_sec   int64   } struct timeval: when the kernel stamped the event
    8       8     tv_usec  int64   }   (microseconds, 0..999999)
    16      2     type     uint16  EV_SYN = 0, EV_REL = 2, EV_ABS = 3
    18      2     code     uint16  REL_X / ABS_X = 0 (the DT property ``linux,axis``)
    20      4     value    int32   REL: signed steps; ABS: the position

Events come in packets closed by ``EV_SYN/SYN_REPORT``; the values of a packet take effect
together at the report. ``EV_SYN/SYN_DROPPED`` says the kernel's client buffer overflowed
and events were lost: everything up to and including the next SYN_REPORT is discarded and
the loss is counted in ``errors``.

The rotary-encoder driver reports either relative steps (DT ``rotary-encoder,relative-axis``:
``EV_REL REL_X +-1`` per step) or an absolute position (``EV_ABS ABS_X`` in ``[0, steps)``,
wrapping with ``rotary-encoder,rollover``; give ``abs_steps`` = that ``steps`` and the
decoder unwraps it). For x4 counts set ``rotary-encoder,steps-per-period = <4>``; with the
driver's default of 1 step per period the count is x1 (500 per HEDS-5500 revolution).

Nothing in the stream marks a frame boundary and there is no checksum, so garbage cannot be
found by its checksum; a record is *malformed* when its content is impossible -- an unknown
type or code, ``tv_usec`` outside 0..999999, a negative ``tv_sec``, a relative step larger
than ``max_step``, an absolute position outside ``[0, abs_steps)`` -- and it is counted and
skipped. A character device only ever returns whole records, so the decoder keeps the
24-byte alignment of the stream: a recording with a byte lost or inserted stays misaligned,
which shows as every later record being malformed.
"""

from __future__ import annotations

import struct
from dataclasses import dataclass
from typing import Iterable

from firmware_py.drivers.counters import CodecCounters
from firmware_py.drivers.encoder.quadrature import EncoderError
from firmware_py.drivers.encoder.unwrap import Unwrapper
from firmware_py.kernel.messages import WheelTicks

EVENT_FORMAT = "<qqHHi"
event_size = struct.calcsize(EVENT_FORMAT)    # 24
EVENT_SIZE = event_size
_EVENT = struct.Struct(EVENT_FORMAT)

EV_SYN, EV_REL, EV_ABS = 0, 2, 3
SYN_REPORT, SYN_CONFIG, SYN_MT_REPORT, SYN_DROPPED = 0, 1, 2, 3
REL_X = 0
ABS_X = 0

_US_PER_S = 1_000_000


class EvdevError(EncoderError):
    """An input event that cannot be encoded (a field outside its C type)."""


@dataclass(frozen=True, slots=True)
class InputEvent:
    """One ``struct input_event``: the kernel's time stamp and the event."""

    tv_sec: int
    tv_usec: int
    type: int
    code: int
    value: int

    @classmethod
    def at(cls, t_us: int, type: int, code: int, value: int) -> "InputEvent":
        """The event stamped at ``t_us`` microseconds (split into tv_sec, tv_usec)."""
        sec, usec = divmod(int(t_us), _US_PER_S)
        return cls(sec, usec, type, code, value)

    @property
    def t_us(self) -> int:
        return self.tv_sec * _US_PER_S + self.tv_usec


def encode_events(events: Iterable[InputEvent]) -> bytes:
    """The byte stream a reader of ``/dev/input/eventN`` would get for ``events``."""
    out = bytearray()
    for ev in events:
        try:
            out += _EVENT.pack(ev.tv_sec, ev.tv_usec, ev.type, ev.code, ev.value)
        except struct.error as exc:
            raise EvdevError(f"cannot encode {ev}: {exc}") from None
    return bytes(out)


def step_events(t_us: int, steps: int, code: int = REL_X) -> list[InputEvent]:
    """One rotary-encoder report: ``EV_REL code steps`` then ``SYN_REPORT``, both at ``t_us``."""
    return [InputEvent.at(t_us, EV_REL, code, steps), InputEvent.at(t_us, EV_SYN, SYN_REPORT, 0)]


class EvdevDecoder:
    """Bytes of the event stream in, ``WheelTicks`` out: one per SYN_REPORT that carried a
    count event (or closed a SYN_DROPPED gap), with the cumulative count and the number of
    SYN_DROPPED gaps as ``errors``.

    Time stamps. ``WheelTicks.t_us`` is the kernel's stamp of the packet, the time of the
    edge to within the interrupt latency -- what makes an edge-timed (T or M/T method) speed
    possible when the stream is only read at 50 Hz. The stamp is on the clock the reader
    chose for the device: CLOCK_MONOTONIC if it issued ``EVIOCSCLOCKID`` (as
    ``firmware_py.drivers.transport.EvdevDeviceTransport`` does), the same base as ``firmware_py.kernel.clock.MonotonicClock``;
    else the kernel's default, CLOCK_REALTIME. With ``align_clock=True`` the stamps are
    moved onto the caller's clock, the one ``t_us`` of ``feed`` is read on: the offset is the
    smallest ``arrival - stamp`` seen (the packet that was read soonest after it happened),
    so no stamp is ever later than the feed that delivered it, and it is re-learnt when the
    stamps jump backwards (a stepped realtime clock, a replay from another boot). Aligned
    stamps are made non-decreasing.

    Counters: ``frames`` counts valid records, ``malformed`` the impossible ones (skipped).
    ``feed`` never raises on any input bytes; records split across calls are reassembled.
    """

    def __init__(self, *, axis_code: int = REL_X, abs_steps: int | None = None, max_step: int = 64,
                 align_clock: bool = False) -> None:
        if abs_steps is not None and abs_steps < 2:
            raise EvdevError(f"abs_steps must be at least 2, got {abs_steps}")
        if max_step < 1:
            raise EvdevError(f"max_step must be at least 1, got {max_step}")
        self.counters = CodecCounters()
        self.count = 0
        self.errors = 0                  # SYN_DROPPED gaps: events the kernel threw away
        self.packets = 0                 # reports that carried a count event
        self.last_edge_t_us: int | None = None
        self._axis = axis_code
        self._abs_steps = abs_steps
        self._max_step = max_step
        self._align = align_clock
        self._buf = bytearray()
        self._rel = 0                    # steps of the open packet
        self._abs: int | None = None     # last absolute position of the open packet
        self._has_count = False
        self._dropping = False
        self._abs_unwrap = Unwrapper(modulus=abs_steps) if abs_steps is not None else None
        self._abs_position = 0           # cumulative absolute position already applied
        self._offset_us: int | None = None
        self._last_event_us: int | None = None
        self._last_stamp_us: int | None = None

    @property
    def quality(self) -> float:
        """``1 - errors / (packets + errors)``: the share of reports not lost to SYN_DROPPED
        (a coarse figure: one gap may hide many steps)."""
        total = self.packets + self.errors
        return 1.0 if total == 0 else 1.0 - self.errors / total

    def feed(self, data: bytes, t_us: int) -> list[WheelTicks]:
        """Decode whatever whole records ``data`` completes; ``t_us`` is when it was read."""
        self.counters.bytes_in += len(data)
        buf = self._buf
        buf += data
        whole = len(buf) - len(buf) % event_size
        out: list[WheelTicks] = []
        for offset in range(0, whole, event_size):
            tick = self._event(*_EVENT.unpack_from(buf, offset), t_us)
            if tick is not None:
                out.append(tick)
        del buf[:whole]
        return out

    def _event(self, tv_sec: int, tv_usec: int, type_: int, code: int, value: int, arrival_us: int
               ) -> WheelTicks | None:
        if tv_sec < 0 or not 0 <= tv_usec < _US_PER_S:
            self.counters.malformed += 1
            return None
        if type_ == EV_SYN:
            if code == SYN_REPORT:
                self.counters.frames += 1
                return self._report(tv_sec * _US_PER_S + tv_usec, arrival_us)
            if code == SYN_DROPPED:
                self.counters.frames += 1
                self.errors += 1
                self._dropping = True
                self._clear_packet()
                return None
            if code in (SYN_CONFIG, SYN_MT_REPORT):      # valid, nothing for an encoder
                self.counters.frames += 1
                return None
        elif type_ == EV_REL and code == self._axis:
            if abs(value) <= self._max_step:
                self.counters.frames += 1
                if not self._dropping:
                    self._rel += value
                    self._has_count = True
                return None
        elif type_ == EV_ABS and code == self._axis:
            if self._abs_steps is None or 0 <= value < self._abs_steps:
                self.counters.frames += 1
                if not self._dropping:
                    self._abs = value
                    self._has_count = True
                return None
        self.counters.malformed += 1
        return None

    def _clear_packet(self) -> None:
        self._rel = 0
        self._abs = None
        self._has_count = False

    def _report(self, event_us: int, arrival_us: int) -> WheelTicks | None:
        if self._dropping:
            self._dropping = False
            self._clear_packet()
            return WheelTicks(self._stamp(event_us, arrival_us), self.count, self.errors)
        if not self._has_count:
            return None
        delta = self._rel
        if self._abs is not None:
            if self._abs_unwrap is not None:
                position = self._abs_unwrap.feed(self._abs)
            else:
                position = self._abs
            delta += position - self._abs_position
            self._abs_position = position
        self._clear_packet()
        self.packets += 1
        stamp = self._stamp(event_us, arrival_us)
        if delta != 0:
            self.count += delta
            self.last_edge_t_us = stamp
        return WheelTicks(stamp, self.count, self.errors)

    def _stamp(self, event_us: int, arrival_us: int) -> int:
        stepped_back = self._last_event_us is not None and event_us < self._last_event_us
        self._last_event_us = event_us
        if not self._align:
            return event_us
        latency = arrival_us - event_us
        if self._offset_us is None or stepped_back or latency < self._offset_us:
            self._offset_us = latency
        stamp = event_us + self._offset_us
        if self._last_stamp_us is not None and stamp < self._last_stamp_us:
            stamp = self._last_stamp_us
        self._last_stamp_us = stamp
        return stamp
