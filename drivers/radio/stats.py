"""What arrived over a link from one system: frames received and rejected, frames lost
(from MAVLink sequence gaps, per component), the receive rate and the time since the last
frame. Pure: the times (integer microseconds on a monotonic clock) are passed in.

The robot keeps one for the robot it follows (``LinkStats(2.0, max_kept=100)``: the rate of
leader states over the last 2 s); the base station one per system it hears
(``LinkStats(5.0, min_span_s=1.0)``: every frame, with sequence numbers).
"""

from __future__ import annotations

from collections import deque
from typing import Any


def seq_gap(last_seq: int | None, seq: int) -> int:
    """Frames lost between two consecutive frames of one (sysid, compid) stream, from their
    MAVLink sequence numbers (modulo 256); 0 for a stream's first frame."""
    return 0 if last_seq is None else (seq - last_seq - 1) % 256


class LinkStats:
    """Counts of one system's frames and its receive rate.

    The rate counts the frames that arrived within the last ``window_s`` (an arrival exactly
    ``window_s`` old included) and divides by the window, or, while the first frame is
    younger than the window, by its age but at least ``min_span_s`` (default: the window,
    so the rate is always over the whole window). ``max_kept``: at most this many of the
    newest arrivals are kept and counted (None: no limit besides the window)."""

    def __init__(self, window_s: float, min_span_s: float | None = None, max_kept: int | None = None) -> None:
        if not window_s > 0:
            raise ValueError(f"window_s must be positive, got {window_s!r}")
        self.window_s = window_s
        self.min_span_s = window_s if min_span_s is None else min_span_s
        self._window_us = window_s * 1e6
        self.received = 0               # frames counted (every accepted frame, or leader states)
        self.rejected = 0               # frames from the system that could not be used
        self.lost = 0                   # frames missing from sequence gaps
        self.streams: dict[int, dict[str, int]] = {}     # compid -> frames, lost, last_seq
        self._arrivals_us: deque[int] = deque(maxlen=max_kept)
        self.first_us: int | None = None
        self.last_us: int | None = None

    def record(self, t_us: int, compid: int | None = None, seq: int | None = None) -> int:
        """Count one frame that arrived at ``t_us``; with its component and sequence number,
        count its stream's sequence gap too. Returns the frames lost just before it."""
        gap = 0
        if compid is not None and seq is not None:
            stream = self.streams.setdefault(compid, {"frames": 0, "lost": 0, "last_seq": -1})
            gap = seq_gap(None if stream["last_seq"] < 0 else stream["last_seq"], seq)
            stream["frames"] += 1
            stream["lost"] += gap
            stream["last_seq"] = seq
            self.lost += gap
        self.received += 1
        self._arrivals_us.append(t_us)
        self.first_us = t_us if self.first_us is None else self.first_us
        self.last_us = t_us
        self._trim(t_us)
        return gap

    def _trim(self, now_us: int) -> None:
        arrivals = self._arrivals_us
        while arrivals and now_us - arrivals[0] > self._window_us:
            arrivals.popleft()

    def rate_hz(self, now_us: int) -> float:
        """Frames per second over the window ending at ``now_us`` (see the class)."""
        if self.first_us is None:
            return 0.0
        self._trim(now_us)
        span_s = min(self.window_s, max((now_us - self.first_us) / 1e6, self.min_span_s))
        return len(self._arrivals_us) / span_s

    def loss_pct(self) -> float:
        """Lost frames as a percentage of those sent (received + lost)."""
        total = self.received + self.lost
        return 100.0 * self.lost / total if total else 0.0

    def age_s(self, now_us: int) -> float | None:
        """Seconds since the last frame; None before the first."""
        return None if self.last_us is None else (now_us - self.last_us) / 1e6

    def as_dict(self, now_us: int) -> dict[str, Any]:
        age = self.age_s(now_us)
        return {"frames": self.received, "lost": self.lost, "loss_pct": round(self.loss_pct(), 3),
                "rx_per_s": round(self.rate_hz(now_us), 3), "age_s": None if age is None else round(age, 3),
                "streams": {str(c): {"frames": s["frames"], "lost": s["lost"]}
                            for c, s in sorted(self.streams.items())}}
