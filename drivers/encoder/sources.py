"""The wheel-count sources a PC/104 Linux computer really has, each giving ``WheelTicks``.

* ``SysfsCounterSource``: a hardware counter behind the kernel's Generic Counter subsystem,
  read from ``/sys/bus/counter/devices/counterX/countY/count`` (function "quadrature x4";
  the ACCES 104-QUAD-8 counts in 24 bits). Polled: no edge times.
* ``EvdevSource``: the GPIO ``rotary-encoder`` driver's input events, from any byte
  transport (``firmware_py.drivers.transport.EvdevDeviceTransport`` (``evdev://``) for the real ``/dev/input/eventN``, ``sim://`` or
  ``replay://`` in HIL and tests). Edge-timed: the kernel stamps every step.
* ``SampledLinesSource``: the A/B lines sampled on a DIO port and decoded in software.
  Edge-timed to the sampling period.

This is the thin I/O shell around the pure pieces (``Unwrapper``, ``EvdevDecoder``,
``QuadratureDecoder``). Every source has ``poll(t_us) -> WheelTicks | None`` (the count as
known at ``t_us``), ``last_edge_t_us`` (None when the source cannot time edges) and
``quality``; feed ``SpeedEstimator.update`` with them. Time is always passed in; nothing
here reads a clock, and an I/O error or unreadable value is counted and skipped, never raised.
"""

from __future__ import annotations

import os
from pathlib import Path
from typing import Callable, Iterable

from firmware_py.drivers.counters import CodecCounters
from firmware_py.drivers.encoder.evdev import EvdevDecoder
from firmware_py.drivers.encoder.quadrature import QuadratureDecoder
from firmware_py.drivers.encoder.unwrap import Unwrapper, UnwrapError
from firmware_py.drivers.transport import Transport
from firmware_py.kernel.messages import WheelTicks


class SysfsCounterSource:
    """A Generic Counter ``count`` file: a decimal count, wrapping at ``2**bits``.

    Each ``poll`` opens and reads the file afresh (sysfs generates the value on every read,
    and a device that was unbound and rebound gets a new inode). A failed read counts in
    ``read_errors``, unparsable content or a value outside ``[0, 2**bits)`` in
    ``counters.malformed``; both return None and leave the count as it was. Nothing is lost
    by a missed read: the hardware keeps counting and the next read catches up, provided it
    comes before the counter moved half its range.
    """

    _MAX_BYTES = 64

    def __init__(self, path: str | os.PathLike[str], bits: int = 24) -> None:
        self.path = Path(path)
        self.counters = CodecCounters()
        self.read_errors = 0
        self.last: WheelTicks | None = None
        self._unwrap = Unwrapper(bits)

    @property
    def bits(self) -> int:
        return self._unwrap.bits

    last_edge_t_us = None           # polled: the time of an edge is unknown
    quality = 1.0                   # the counter hardware reports no decoding errors here

    def poll(self, t_us: int) -> WheelTicks | None:
        try:
            with open(self.path, "rb", buffering=0) as f:
                data = f.read(self._MAX_BYTES)
        except OSError:
            self.read_errors += 1
            return None
        self.counters.bytes_in += len(data)
        text = data.strip()
        if not text.isdigit():                  # bytes.isdigit: ASCII 0-9 only, no sign
            self.counters.malformed += 1
            return None
        try:
            count = self._unwrap.feed(int(text))
        except UnwrapError:
            self.counters.malformed += 1
            return None
        self.counters.frames += 1
        self.last = WheelTicks(t_us, count, 0)
        return self.last


class EvdevSource:
    """``EvdevDecoder`` over a transport's non-blocking ``read()``.

    ``poll(t_us)`` reads what has arrived, decodes it and returns the count as known at
    ``t_us``; the per-report ticks of that poll (stamped with the edges' own times) are in
    ``ticks`` for the recorder.
    """

    def __init__(self, transport: Transport, decoder: EvdevDecoder | None = None) -> None:
        self.transport = transport
        self.decoder = decoder if decoder is not None else EvdevDecoder()
        self.ticks: list[WheelTicks] = []

    @property
    def counters(self) -> CodecCounters:
        return self.decoder.counters

    @property
    def last_edge_t_us(self) -> int | None:
        return self.decoder.last_edge_t_us

    @property
    def quality(self) -> float:
        return self.decoder.quality

    def poll(self, t_us: int) -> WheelTicks:
        self.ticks = self.decoder.feed(self.transport.read(), t_us)
        return WheelTicks(t_us, self.decoder.count, self.decoder.errors)


class SampledLinesSource:
    """``QuadratureDecoder`` over A/B line samples.

    Samples come either from the caller (``feed``/``feed_samples``, e.g. a DIO sampling loop
    or the emulator) or from ``read_lines``, a callable returning the two levels, which
    ``sample(t_us)`` calls; an ``OSError`` from it is counted in ``read_errors`` and the
    sample skipped. The lines must be sampled faster than the count rate (5 m/s is 11 kcount/s:
    sample at 25 kHz or more), else steps are missed and show as ``errors``.
    """

    def __init__(self, read_lines: Callable[[], tuple[bool, bool]] | None = None, *,
                 invert: bool = False) -> None:
        self.decoder = QuadratureDecoder(invert=invert)
        self.read_errors = 0
        self._read_lines = read_lines

    @property
    def last_edge_t_us(self) -> int | None:
        return self.decoder.last_edge_t_us

    @property
    def quality(self) -> float:
        return self.decoder.quality

    def feed(self, t_us: int, a: bool, b: bool) -> int:
        return self.decoder.feed(t_us, a, b)

    def feed_samples(self, t_us: Iterable[int], a: Iterable[bool], b: Iterable[bool]) -> int:
        return self.decoder.feed_samples(t_us, a, b)

    def sample(self, t_us: int) -> None:
        if self._read_lines is None:
            raise TypeError("this source has no read_lines callable; use feed()")
        try:
            a, b = self._read_lines()
        except OSError:
            self.read_errors += 1
            return
        self.decoder.feed(t_us, a, b)

    def poll(self, t_us: int) -> WheelTicks:
        return WheelTicks(t_us, self.decoder.count, self.decoder.errors)


# --- the real /dev/input/eventN ---------------------------------------------------------
