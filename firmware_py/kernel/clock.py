"""Injectable clocks. Controllers and codecs never read time: they are given it.

``MonotonicClock`` is the robot's clock; ``SimClock`` is advanced by the HIL runner so that a
simulated run is deterministic and faster than real time.
"""

from __future__ import annotations

import time
from typing import Protocol


class Clock(Protocol):
    def now_us(self) -> int:
        """Microseconds on a monotonic time base."""
        ...


class MonotonicClock:
    """The operating system's monotonic clock (never jumps with NTP or the GPS)."""

    def now_us(self) -> int:
        return time.monotonic_ns() // 1000


class SimClock:
    """A clock that only moves when the simulation advances it."""

    def __init__(self, start_us: int = 0) -> None:
        self._now_us = int(start_us)

    def now_us(self) -> int:
        return self._now_us

    def advance_us(self, delta_us: int) -> None:
        if delta_us < 0:
            raise ValueError(f"a simulated clock cannot go back ({delta_us} us)")
        self._now_us += int(delta_us)

    def set_us(self, t_us: int) -> None:
        if t_us < self._now_us:
            raise ValueError(f"a simulated clock cannot go back (from {self._now_us} to {t_us} us)")
        self._now_us = int(t_us)
