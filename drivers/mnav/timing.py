"""When each MNAV100CA frame was sent, on the host's clock, however late it was read.

The device's frames carry no time stamp: the IMU block, the GPS sub-packet and the R/C block
(``codec``) account for every byte; the GPS ITOW is the receiver's
fix epoch (4 Hz, only in 'N'/'I' frames), not the time of the frame's IMU sample. What the
device does have is its own clock's cadence: it samples and sends a frame every period (50 Hz
as configured). The frame count is the device's timer: frame n was sent at device time
d = n P. The host keeps the count (an unbounded integer: it does not wrap).

Mapping device time to the host's clock. A frame read at host time a (the poll that found
it complete) was sent at d + c, c the offset of the two clocks plus the shortest path from the
device (serialisation at the baud rate, the UART, the driver), so that o = a - d >= c for every
frame, with equality for a frame read as soon as it was complete. A reader that stalls reads
a backlog at once: every frame of it is late except the newest, which is at most one poll
period old. The offset is therefore the lower envelope of the observed offsets, a line
c + r d where the clocks drift (r, the device's rate against the host's clock minus 1: tens
of ppm for two crystals; more when the nominal rate is off):

* r, from the last ``rate_window_s``: the lowest offset in each ``BIN_S`` of device time, their
  lower convex hull, and the median of its edges' slopes weighted by the edges' spans (the
  skew of the lower envelope, as in Moon, Skelly and Towsley 1999). Fitted once the points span
  ``MIN_SPAN_S``; before that the rate last fitted (0 at first). Reads timed at a poll period's
  granularity resolve r only once the offsets have drifted by a poll period. A fit beyond
  ``MAX_RATE_ERROR`` is not taken: the device's clock and the host's are crystals (1e-4 at
  worst), and a step in the offsets (a frame lost unseen, see below) can tilt a fit that far;
  the nominal frame rate must be right to a tenth of a percent.
* c, the line of slope r below every offset of the last ``window_s`` and touching one.

A frame's time is d + min(c + r d, o): never after it was read. A backlog read at once keeps
its frames' spacing (the device's period) and ends at about its newest frame's arrival.

Where the count breaks:

* Frames lost in the stream (a corrupted frame, noise on the line) show as bytes skipped
  before the next good frame: ``lost`` frames (those bytes over the frame's length, rounded)
  are counted in, and as that may be off by one the map restarts at that frame.
* A device that falls silent (unplugged, reset) sends nothing and the count misses that
  time; so does a frame lost without a trace. Caught when a frame's time would fall before the
  previous poll by more than ``jitter_s`` (it would have been read then): the map restarts
  from that frame's read (``gaps``). A miss shorter than that holds for ``window_s`` at most.
* The link changing speed (the start-up's baud switch): ``restart``.

After a restart the offset is that of the reads since (a backlog read then is still timed by
its newest frame) and the rate the one fitted before.
"""

from __future__ import annotations

import math
from collections import deque
from collections.abc import Sequence
from itertools import pairwise

BIN_S = 0.25             # the envelope's points: the lowest offset in each BIN_S of device time
MIN_SPAN_S = 2.0         # the rate is fitted over at least this much device time
MAX_RATE_ERROR = 2e-3    # a fitted rate further off the nominal is not taken (crystals: 1e-4)


def _positive(name: str, value: float) -> float:
    value = float(value)
    if not (math.isfinite(value) and value > 0.0):
        raise ValueError(f"{name} must be a positive finite number, got {value!r}")
    return value


class FrameClock:
    """Device time (the frame count times the period) -> the host's clock, per poll.

    ``stamps(t_us, lost)`` at every poll, with the frames it read (oldest first; ``lost[i]``
    the frames estimated lost just before frame i) or none: their host times, us."""

    def __init__(self, period_s: float = 0.02, window_s: float = 2.0, rate_window_s: float = 60.0,
                 jitter_s: float = 0.03) -> None:
        self.period_us = _positive("period_s", period_s) * 1e6
        window_s = _positive("window_s", window_s)
        rate_window_s = _positive("rate_window_s", rate_window_s)
        if window_s < 2.0 * BIN_S:
            raise ValueError(f"window_s must be at least {2.0 * BIN_S:g} s, got {window_s!r}")
        if rate_window_s < MIN_SPAN_S:
            raise ValueError(f"rate_window_s must be at least {MIN_SPAN_S:g} s, got {rate_window_s!r}")
        jitter_s = float(jitter_s)
        if not (math.isfinite(jitter_s) and jitter_s >= 0.0):
            raise ValueError(f"jitter_s must be a finite number >= 0, got {jitter_s!r}")
        self._window_us = window_s * 1e6
        self._rate_window_us = rate_window_s * 1e6
        self._bin_us = BIN_S * 1e6
        self._jitter_us = jitter_s * 1e6
        self._n: int | None = None                    # the last frame's count
        self._bins: deque[list[float]] = deque()      # [bin, d, o]: the lowest offset of each bin
        self._c: float | None = None                  # the envelope: o = c + rate_error d
        self._last_poll_us: int | None = None
        self.gaps = 0              # misses of the count caught (the map restarted)
        self.lost = 0              # frames counted in for bytes lost in the stream
        self.restarts = 0          # every restart of the map (gaps, losses, ``restart``)
        self.rate_error = 0.0      # the fitted r (kept over restarts: the clocks' rates do not change)

    def restart(self) -> None:
        """Forget the offsets (the link changed; what comes next is timed afresh)."""
        self._bins.clear()
        self._c = None
        self.restarts += 1

    def offset_us(self, device_us: float) -> float | None:
        """The envelope at ``device_us`` (host time minus device time), None before any frame."""
        return None if self._c is None else self._c + self.rate_error * device_us

    def stamps(self, t_us: int, lost: Sequence[int]) -> list[int]:
        t_us = int(t_us)
        if not lost:
            self._last_poll_us = t_us
            return []
        n = -1 if self._n is None else self._n
        d: list[float] = []
        restart_at = None
        for i, k in enumerate(lost):
            k = max(int(k), 0)
            n += 1 + k
            d.append(n * self.period_us)
            if k and self._n is not None:
                self.lost += k
                restart_at = i
        self._n = n
        gap = self._c is not None and self._last_poll_us is not None and \
            d[0] + self.offset_us(d[0]) < self._last_poll_us - self._jitter_us
        if gap:
            self.gaps += 1           # it would have been read at the previous poll: the count missed time
        if gap or restart_at is not None:
            self.restart()
        closed = False
        for di in d[restart_at or 0:]:
            closed |= self._add(di, t_us - di)
        if closed:
            self._fit_rate()
        self._fit_offset()
        self._last_poll_us = t_us
        return [min(round(di + min(self.offset_us(di), t_us - di)), t_us) for di in d]

    def _add(self, d: float, o: float) -> bool:
        """Put the point in its bin; drop the bins older than the rate's window. Whether a
        bin was closed (a new one begun)."""
        b = math.floor(d / self._bin_us)
        bins = self._bins
        if bins and bins[-1][0] == b:
            if o < bins[-1][2]:
                bins[-1][1], bins[-1][2] = d, o
            return False
        bins.append([b, d, o])
        while len(bins) > 1 and d - bins[0][1] > self._rate_window_us:
            bins.popleft()
        return True

    def _fit_offset(self) -> None:
        """c: the line of the rate's slope below the last window's offsets, touching one."""
        r, newest = self.rate_error, self._bins[-1][1]
        c = math.inf
        for _, d, o in reversed(self._bins):
            if newest - d > self._window_us:
                break
            c = min(c, o - r * d)
        self._c = c

    def _fit_rate(self) -> None:
        """r: the span-weighted median slope of the lower hull of the bins' lowest offsets
        (the bin being filled left out)."""
        pts = [(p[1], p[2]) for p in list(self._bins)[:-1]]
        if len(pts) < 2 or pts[-1][0] - pts[0][0] < MIN_SPAN_S * 1e6:
            return
        hull: list[tuple[float, float]] = []          # the lower convex hull, by device time
        for p in pts:
            while len(hull) >= 2 and (hull[-1][0] - hull[-2][0]) * (p[1] - hull[-2][1]) \
                    - (hull[-1][1] - hull[-2][1]) * (p[0] - hull[-2][0]) <= 0.0:
                hull.pop()
            hull.append(p)
        edges = sorted(((b[1] - a[1]) / (b[0] - a[0]), b[0] - a[0]) for a, b in pairwise(hull))
        half, acc = 0.5 * sum(span for _, span in edges), 0.0
        for slope, span in edges:
            acc += span
            if acc >= half:
                if abs(slope) <= MAX_RATE_ERROR:
                    self.rate_error = slope
                return
