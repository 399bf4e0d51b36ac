"""Wheel speed and distance from encoder counts, accurate down to a few cm/s.

Two standard ways to turn counts into speed:

* M-method: counts in a fixed interval. Simple, but the count is quantised to +-1, so at
  0.05 m/s (111 counts/s) a 20 ms interval holds about 2 counts: +-50 %.
* T-method: time between edges. Exact at low speed, noisy at high speed when the time
  stamp resolution is comparable to the edge period.

``SpeedEstimator`` uses the M/T method (Ohmae et al., 1982) whenever the source can time
its edges (evdev stamps, sampled lines): it takes the last edge before this update,
``e_k`` with count ``c_k``, and an earlier edge ``e_j`` with count ``c_j`` at least
``window_s`` before it, and reports ``(c_k - c_j) / (e_k - e_j)``. Both ends are edges, so
the count between them is a whole number of edges and exactly right; only the edge times
carry error. Where it can, ``e_j`` is chosen so that ``c_k - c_j`` is a multiple of
``counts_per_cycle`` (4 for x4 decoding): the two ends are then the same physical edge of
the code wheel, which cancels the encoder's state-width and phase errors (an x4 edge can sit
tens of electrical degrees, up to about a third of a count, from its ideal place; over an
11-count span at 0.05 m/s that alone would be a 3 % error).

Errors of the M/T estimate, window T (>= ``window_s``):

* edge-time error dt: sampled lines are late by less than one sampling period, evdev by the
  interrupt latency; the error is (dt_k - dt_j) / T, e.g. < 20 us / 0.1 s = 0.02 % at 50 kHz;
* it is the mean speed over [e_j, e_k], so it lags by about T/2 (50 ms): an acceleration
  a adds an error of about a * T / 2 (0.05 m/s at 1 m/s^2). ``WheelSpeed.mean_age_s`` says
  how old the span's centre is, so that a filter that knows the acceleration can take the
  lag out (the navigation filter does);
* the code wheel's eccentricity (a position error of arc-minutes over a revolution) adds a
  once-per-revolution ripple well under 1 %.

When the source cannot time edges (a polled sysfs counter), the M-method is used with an
adaptive window: the shortest one that is at least ``window_s`` long *and* holds at least
``min_counts`` counts, up to ``max_window_s``. Its quantisation error is below one count in
``min_counts`` (1 % at 100), at the price of a longer window (and lag) at low speed: 0.9 s
at 0.05 m/s.

A stopped wheel. When no edge has come for a time s, the wheel cannot be faster than one
count in s (else the next edge would have arrived), so the estimate is limited to
``1 count / s`` and decays to ~0 once the wheel stops. Two corrections keep that bound from
clipping a wheel that is still turning: a real encoder's states are not all one count wide
(the HEDS-5500 datasheet allows a state-width error of some 35 electrical degrees, so a state
can be ~1.4 counts wide: ``widest_state_counts``), and an edge's stamp becomes visible only
after the interrupt latency or the sampling period, so the bound is
``widest_state_counts / (s - latency)``. The latency is measured as the wheel turns: while
edges come less than ``DENSE_EDGE_S`` apart, the newest edge seen at an update is about as
old as the path from the encoder to the reader is long, so its age then is a sample of that
latency; the latency used is the largest of the last ``LATENCY_SAMPLES`` samples, and never
less than ``edge_latency_s`` (the configured floor: an interrupt's). For polled counts there
is no latency and
s runs from the poll that first saw the current count (no earlier than the edge). After
``stop_timeout_s`` without an edge the speed is 0: speeds below one count per
``stop_timeout_s`` (1.8 mm/s at 0.25 s) read as standing still.

Speed is signed: negative when the count decreases (reverse).
"""

from __future__ import annotations

import math
from collections import deque

from firmware_py.drivers.encoder.quadrature import COUNTS_PER_REV, EncoderError
from firmware_py.kernel import thesis_robot
from firmware_py.kernel.messages import WheelSpeed

WHEEL_RADIUS_M = thesis_robot.WHEEL_RADIUS_M
DENSE_EDGE_S = 0.001            # edges this close: the newest one's age at a read is the path's latency
LATENCY_SAMPLES = 250           # the latency is the largest of this many recent samples (5 s at 50 Hz)


class SpeedError(EncoderError):
    """An estimator setting that cannot work, or an update older than the previous one."""


def _positive(name: str, value: float) -> float:
    value = float(value)
    if not (math.isfinite(value) and value > 0):
        raise SpeedError(f"{name} must be a positive finite number, got {value}")
    return value


class SpeedEstimator:
    """M/T-method wheel speed (M-method fallback) from cumulative counts; see the module
    docstring for the method and its errors.

    ``update(t_us, count, last_edge_t_us, quality)`` once per control tick: ``count`` is the
    cumulative count as known at ``t_us`` and ``last_edge_t_us`` the time of the edge that
    produced it (None when the source cannot say). ``method`` tells which method produced
    the last estimate ("M/T" or "M").
    """

    def __init__(self, counts_per_rev: int = COUNTS_PER_REV, radius_m: float = WHEEL_RADIUS_M,
                 window_s: float = 0.1, *, min_counts: int = 100, max_window_s: float = 1.0,
                 stop_timeout_s: float = 0.25, counts_per_cycle: int = 4,
                 widest_state_counts: float = 1.4, edge_latency_s: float = 0.001) -> None:
        if int(counts_per_rev) != counts_per_rev or counts_per_rev < 1:
            raise SpeedError(f"counts_per_rev must be a positive integer, got {counts_per_rev}")
        if int(min_counts) != min_counts or min_counts < 1:
            raise SpeedError(f"min_counts must be a positive integer, got {min_counts}")
        if int(counts_per_cycle) != counts_per_cycle or counts_per_cycle < 1:
            raise SpeedError(f"counts_per_cycle must be a positive integer, got {counts_per_cycle}")
        radius_m = _positive("radius_m", radius_m)
        window_s = _positive("window_s", window_s)
        max_window_s = _positive("max_window_s", max_window_s)
        stop_timeout_s = _positive("stop_timeout_s", stop_timeout_s)
        widest_state_counts = _positive("widest_state_counts", widest_state_counts)
        if widest_state_counts < 1.0:
            raise SpeedError(f"widest_state_counts cannot be below 1 count, got {widest_state_counts}")
        edge_latency_s = float(edge_latency_s)
        if not (math.isfinite(edge_latency_s) and 0.0 <= edge_latency_s < stop_timeout_s):
            raise SpeedError(f"edge_latency_s must be within [0, stop_timeout_s), got {edge_latency_s}")
        if max_window_s < window_s:
            raise SpeedError(f"max_window_s ({max_window_s}) must not be shorter than window_s ({window_s})")
        self.counts_per_rev = int(counts_per_rev)
        self.radius_m = radius_m
        self.distance_per_count_m = 2.0 * math.pi * radius_m / self.counts_per_rev
        self.min_counts = int(min_counts)
        self.counts_per_cycle = int(counts_per_cycle)
        self._window_us = window_s * 1e6
        self._max_window_us = max_window_s * 1e6
        self._stop_us = stop_timeout_s * 1e6
        self.stop_timeout_s = stop_timeout_s
        self.widest_state_counts = widest_state_counts
        self._floor_us = self._latency_us = edge_latency_s * 1e6
        self._latency_samples: deque[float] = deque(maxlen=LATENCY_SAMPLES)
        self.method = ""
        self.timed = False        # the last estimate had a time base (see ``update``)
        self._edges: deque[tuple[int, int]] = deque()     # (edge time, count after it)
        self._polls: deque[tuple[int, int]] = deque()     # (update time, count)
        self._last_t_us: int | None = None
        self._last_count: int | None = None
        self._change_t_us = 0

    def reset(self) -> None:
        """Forget all history (a source that restarted from zero)."""
        self._edges.clear()
        self._polls.clear()
        self._last_t_us = self._last_count = None
        self.method = ""

    def update(self, t_us: int, count: int, last_edge_t_us: int | None = None,
               quality: float = 1.0) -> WheelSpeed:
        t_us, count = int(t_us), int(count)
        if self._last_t_us is not None and t_us < self._last_t_us:
            raise SpeedError(f"update at {t_us} us is older than the previous one at {self._last_t_us} us")
        if self._last_count is None or count != self._last_count:
            self._change_t_us = t_us
        self._last_t_us, self._last_count = t_us, count
        self._remember(self._polls, t_us, count)
        if last_edge_t_us is not None:
            edge_us = int(last_edge_t_us)
            if self._edges and edge_us < self._edges[-1][0]:
                self._edges.clear()                       # the source's clock or history restarted
            elif self._edges and edge_us != self._edges[-1][0]:
                self._measure_latency(t_us, edge_us, count)
            self._remember(self._edges, edge_us, count)

        if last_edge_t_us is not None and len(self._edges) >= 2:
            self.method = "M/T"
            rate_cps, centre_us = self._mt_rate()
            since_us = t_us - self._edges[-1][0]
            unseen_us = since_us - self._latency_us       # time in which an edge would have shown
        else:
            self.method = "M"
            rate_cps, centre_us = self._m_rate(t_us, count)
            since_us = unseen_us = t_us - self._change_t_us
        # a source that stamps its edges, with one edge seen so far, has no time base yet: the
        # wheel began to turn somewhere in the last poll interval
        self.timed = last_edge_t_us is None or len(self._edges) >= 2 or since_us >= self._stop_us
        if since_us >= self._stop_us:
            rate_cps = 0.0
        elif unseen_us > 0:
            bound_cps = self.widest_state_counts * 1e6 / unseen_us
            if abs(rate_cps) > bound_cps:
                rate_cps = math.copysign(bound_cps, rate_cps)
        dpc = self.distance_per_count_m
        return WheelSpeed(t_us, rate_cps * dpc, count * dpc, min(1.0, max(0.0, float(quality))),
                          max(0.0, (t_us - centre_us) * 1e-6))

    @property
    def latency_s(self) -> float:
        """The edges' latency the stop bound allows for (measured, at least the floor)."""
        return self._latency_us * 1e-6

    def _measure_latency(self, t_us: int, edge_us: int, count: int) -> None:
        """A new newest edge at a read: with dense edges, its age is a latency sample."""
        prev_us, prev_count = self._edges[-1]
        counts = abs(count - prev_count)
        if counts and (edge_us - prev_us) <= DENSE_EDGE_S * 1e6 * counts and t_us >= edge_us:
            self._latency_samples.append(float(t_us - edge_us))
            self._latency_us = max(self._floor_us, max(self._latency_samples))

    def _remember(self, history: deque[tuple[int, int]], t_us: int, count: int) -> None:
        """Append (t, count), or update the count of an entry with the same time; keep one
        entry at least ``max_window_s`` old and nothing older."""
        if history and history[-1][0] == t_us:
            history[-1] = (t_us, count)
        else:
            history.append((t_us, count))
        while len(history) >= 2 and t_us - history[1][0] >= self._max_window_us:
            history.popleft()

    def _mt_rate(self) -> tuple[float, float]:
        """Counts per second between the newest edge and a suitable earlier one, and the
        centre of that span."""
        edges = self._edges
        e_k, c_k = edges[-1]
        plain = whole = None
        for i in range(len(edges) - 2, -1, -1):
            e_j, c_j = edges[i]
            span = e_k - e_j
            if span < self._window_us:
                continue
            if plain is None:
                plain = (e_j, c_j)
            if (c_k - c_j) % self.counts_per_cycle == 0:
                whole = (e_j, c_j)
                break
            if span > 2 * self._window_us:
                break
        e_j, c_j = whole or plain or edges[0]
        return (c_k - c_j) * 1e6 / (e_k - e_j), 0.5 * (e_k + e_j)

    def _m_rate(self, t_us: int, count: int) -> tuple[float, float]:
        """Counts per second over the shortest past interval that is long enough and holds
        enough counts (or the longest kept one), and the centre of that interval."""
        polls = self._polls
        for i in range(len(polls) - 2, -1, -1):
            t_i, c_i = polls[i]
            if t_us - t_i >= self._window_us and abs(count - c_i) >= self.min_counts:
                t_j, c_j = t_i, c_i
                break
        else:
            # the longest kept interval; but counts unchanged since its start mean the wheel
            # stood still until the last of those polls: starting from rest, the motion
            # began after it (spreading the first counts over the standstill reads ~0)
            j = 0
            while j + 2 < len(polls) and polls[j + 1][1] == polls[0][1]:
                j += 1
            t_j, c_j = polls[j]
        if t_j >= t_us:
            return 0.0, float(t_us)
        return (count - c_j) * 1e6 / (t_us - t_j), 0.5 * (t_us + t_j)
