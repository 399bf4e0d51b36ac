"""Each robot's own monotonic clock, as the world gives it to the robot's runtime.

A robot's CLOCK_MONOTONIC starts at its boot (an arbitrary offset from the world's time) and
runs at its crystal's rate (a drift of tens of ppm). ``RobotClock`` reads the world's
simulated time t (a ``firmware_py.kernel.clock.Clock``, e.g. the run's ``SimClock``) and
answers the robot's local time

    offset_us + t + floor(t * drift_ppm / 1e6)

in integer microseconds, monotonic in t; with no offset and no drift it is t exactly.
``world_us_at`` is the inverse: the first world time at which the robot's clock reads a
given local time (where a robot's local deadline falls on the world's time line).

``robot_clocks`` draws every robot's offset and drift from the scenario seed (``[world]``
``clock_offset_s``, ``clock_drift_ppm``).
"""

from __future__ import annotations

import math
from collections.abc import Iterable

import numpy as np

from firmware_py.kernel.clock import Clock

MAX_DRIFT_PPM = 1e6          # a clock at -1e6 ppm stands still


class RobotClock:
    """A robot's monotonic clock on the world's time: ``now_us()`` (the kernel's ``Clock``)."""

    def __init__(self, world: Clock, offset_us: int = 0, drift_ppm: float = 0.0) -> None:
        if not (math.isfinite(drift_ppm) and abs(drift_ppm) < MAX_DRIFT_PPM):
            raise ValueError(f"drift_ppm must be finite and within +-{MAX_DRIFT_PPM:g}, got {drift_ppm!r}")
        self.world = world
        self.offset_us = int(offset_us)
        self.drift_ppm = float(drift_ppm)

    def local_us(self, world_us: int) -> int:
        """The robot's clock at world time ``world_us``."""
        w = int(world_us)
        return self.offset_us + w + math.floor(w * self.drift_ppm / 1e6)

    def world_us_at(self, local_us: int) -> int:
        """The first (integer) world time at which the robot's clock reads ``local_us`` or more."""
        w = math.ceil((int(local_us) - self.offset_us) / (1.0 + self.drift_ppm * 1e-6))
        while self.local_us(w) < local_us:
            w += 1
        while self.local_us(w - 1) >= local_us:
            w -= 1
        return w

    def now_us(self) -> int:
        return self.local_us(self.world.now_us())

    def __repr__(self) -> str:
        return f"RobotClock(offset_us={self.offset_us}, drift_ppm={self.drift_ppm:g})"


def robot_clocks(world: Clock, names: Iterable[str], seed: int, offset_s: float = 0.0,
                 drift_ppm: float = 0.0) -> dict[str, RobotClock]:
    """A clock per robot (in ``names``' order): its offset drawn uniformly in [0, ``offset_s``]
    and its drift in [-``drift_ppm``, +``drift_ppm``] ppm, from the scenario ``seed``."""
    names = list(names)
    rng = np.random.default_rng((seed, 7))
    offsets = rng.uniform(0.0, offset_s, len(names)) if offset_s > 0.0 else np.zeros(len(names))
    drifts = rng.uniform(-drift_ppm, drift_ppm, len(names)) if drift_ppm > 0.0 else np.zeros(len(names))
    return {name: RobotClock(world, int(round(float(off) * 1e6)), float(dr))
            for name, off, dr in zip(names, offsets, drifts)}


def clocks_report(clocks: dict[str, RobotClock]) -> dict[str, dict[str, float]]:
    """Each robot's clock as the world made it (for a run's result)."""
    return {name: {"offset_us": c.offset_us, "drift_ppm": c.drift_ppm} for name, c in clocks.items()}
