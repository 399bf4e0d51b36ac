"""When each robot's loop runs on the world's time line (the one-process full stack).

A robot's loop runs its tasks at its own deadlines, on its own clock
(``firmware_py.onboard.loop``; its clock: ``firmware_py.hil.world.clocks``). Each deadline,
mapped onto the world's time (``RobotClock.world_us_at``), is a *wake*: the stack runs the
loop then, between the world's sensor frames, so that the newest IMU sample at a control tick
is as old as the robot's phase behind the MNAV's frames makes it, as on a robot.

The timing faults move wakes (``firmware_py.hil.world.faults``):

* a ``tick_jitter`` acting at a deadline makes that wake late by a draw from an exponential
  distribution truncated at ``cap_us`` (one control period), whose rate is chosen so that the
  draws' mean is the fault's ``jitter_s`` (``truncated_rate``): a mean of at most half the cap
  can be had this way, and more is refused by the scenario check;
* a ``loop_stall`` holds every wake that falls in it to its end.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field

import numpy as np


def truncated_mean(rate_per_s: float, cap_s: float) -> float:
    """The mean of an exponential distribution of ``rate_per_s`` truncated at ``cap_s``."""
    x = rate_per_s * cap_s
    if x < 1e-9:
        return 0.5 * cap_s
    if x > 700.0:                         # the cap is far in the tail
        return 1.0 / rate_per_s
    return 1.0 / rate_per_s - cap_s / math.expm1(x)


def truncated_rate(mean_s: float, cap_s: float) -> float:
    """The rate whose exponential, truncated at ``cap_s``, has the mean ``mean_s`` (in (0,
    cap_s / 2)): found by bisection on the log of the rate (the mean falls as the rate grows)."""
    if not 0.0 < mean_s < 0.5 * cap_s:
        raise ValueError(f"a truncated exponential on [0, {cap_s:g}] s has a mean in (0, {0.5 * cap_s:g}) s, "
                         f"not {mean_s:g} s")
    lo, hi = math.log(1e-6 / cap_s), math.log(1e6 / mean_s)
    for _ in range(200):
        mid = 0.5 * (lo + hi)
        if truncated_mean(math.exp(mid), cap_s) > mean_s:
            lo = mid
        else:
            hi = mid
    return math.exp(0.5 * (lo + hi))


def draw_truncated_us(rng: np.random.Generator, rate_per_s: float, cap_s: float) -> int:
    """One draw of the truncated exponential (inverse transform), us."""
    u = rng.random()
    x = -math.log1p(-u * -math.expm1(-rate_per_s * cap_s)) / rate_per_s
    return int(round(min(x, cap_s) * 1e6))


@dataclass
class Jitter:
    """A tick_jitter on one robot: where it acts [from, to) (world us), its rate, its draws'
    stream and the lateness it applied (us)."""

    begin_us: int
    end_us: int
    rate_per_s: float
    rng: np.random.Generator
    samples: list[int] = field(default_factory=list)


@dataclass
class Stall:
    """One stall of a loop_stall on one robot, [from, to) (world us); ``held``: the wakes it
    held and ``held_us`` their total wait."""

    begin_us: int
    end_us: int
    held: int = 0
    held_us: int = 0


class LoopWakes:
    """One robot's wakes: ``plan`` (after each run of its loop) sets ``pending_us``, the world
    time of its next wake; ``wake`` gives the loop's local time then, for ``loop.run_due``."""

    def __init__(self, loop, clock, cap_us: int) -> None:
        self.loop, self.clock, self.cap_us = loop, clock, cap_us
        self.jitters: list[Jitter] = []
        self.stalls: list[Stall] = []
        self.pending_us = 0
        self.plan()

    def plan(self) -> None:
        """The next wake: the loop's next deadline on the world's time, late by the jitters
        acting then (at most ``cap_us`` in all), after the stalls."""
        deadline_us = self.clock.world_us_at(self.loop.next_deadline_us())
        late = 0
        for j in self.jitters:
            if j.begin_us <= deadline_us < j.end_us:
                draw = draw_truncated_us(j.rng, j.rate_per_s, self.cap_us * 1e-6)
                j.samples.append(draw)
                late += draw
        wake_us = deadline_us + min(late, self.cap_us)
        moved = True
        while moved:
            moved = False
            for s in self.stalls:
                if s.begin_us <= wake_us < s.end_us:
                    s.held += 1
                    s.held_us += s.end_us - wake_us
                    wake_us, moved = s.end_us, True
        self.pending_us = wake_us

    def wake(self) -> int:
        """The pending wake is run now: the loop's local time at it (never before its deadline)."""
        return max(self.clock.local_us(self.pending_us), self.loop.next_deadline_us())
