"""The fixed-rate loop: a declared task table run on absolute deadlines (PX4's work queues,
ArduPilot's scheduler table, in a few lines).

Each ``Task`` has a name, a rate, a time budget and a callable taking the time it runs at.
Deadlines are absolute (``t0 + k / rate``), so the loop never drifts; a task that falls more
than a period behind skips the periods it missed (counted in ``skipped``) instead of running
them back to back. Per task: runs, overruns (a run longer than its budget), skipped periods,
and the distributions of its run time and of its wake lateness (how late it started after its
deadline). ``run_due(now)`` is the whole scheduler and is what HIL calls on its simulated
clock; ``run()`` adds the sleeping for the robot.

The run times are measured with ``cost_ns`` (``time.perf_counter_ns`` on the robot; the
one-process HIL gives a clock without its in-process devices' work): they are statistics,
never an input to the control, so a HIL run stays deterministic.

Real-time settings (``apply_realtime``): SCHED_FIFO priority, CPU affinity and locked memory
from the config, each refused politely (a warning, the loop runs on) without the privilege.
"""

from __future__ import annotations

import math
import os
import time
from dataclasses import dataclass, field
from typing import Callable

import numpy as np

from firmware_py.kernel.clock import Clock

SAMPLES = 6000          # the last 2 minutes of a 50 Hz task, for the percentiles


@dataclass(frozen=True)
class Task:
    name: str
    rate_hz: float
    budget_us: float
    fn: Callable[[int], None]

    def __post_init__(self) -> None:
        if not (math.isfinite(self.rate_hz) and self.rate_hz > 0.0):
            raise ValueError(f"task {self.name}: rate_hz must be positive, got {self.rate_hz!r}")
        if not self.budget_us > 0.0:
            raise ValueError(f"task {self.name}: budget_us must be positive, got {self.budget_us!r}")


def percentile(a: np.ndarray, q: float) -> float | None:
    """``np.percentile(a, q)`` (its default, linear interpolation between the order statistics),
    None for no values. By hand: numpy's own calls ``np.unique``, which imports ``numpy.ma``,
    a megabyte of a robot process, at its first summary."""
    n = a.size
    if n == 0:
        return None
    s = np.sort(a, axis=None)
    pos = (n - 1) * q / 100.0
    lo = int(pos)
    hi = min(lo + 1, n - 1)
    return float(s[lo] + (s[hi] - s[lo]) * (pos - lo))


class Samples:
    """The last ``size`` values of a series, oldest first, in one preallocated float array (a
    deque of Python floats takes four times the memory: 190 KiB for 6000 against 47)."""

    __slots__ = ("_a", "_n")

    def __init__(self, size: int = SAMPLES) -> None:
        self._a = np.zeros(size)
        self._n = 0                     # values appended, ever

    def append(self, value: float) -> None:
        self._a[self._n % self._a.size] = value
        self._n += 1

    def __len__(self) -> int:
        return min(self._n, self._a.size)

    def last(self, n: int) -> np.ndarray:
        """The newest ``n`` values (fewer if fewer were kept), oldest first."""
        a, end = self._a, self._n % self._a.size
        if self._n <= a.size:
            return a[max(self._n - n, 0):self._n].copy()
        ordered = np.concatenate((a[end:], a[:end]))
        return ordered[ordered.size - min(n, ordered.size):]

    def __array__(self, dtype=None, copy=None) -> np.ndarray:
        out = self.last(self._a.size)
        return out if dtype is None else out.astype(dtype)

    def __getitem__(self, k):
        return self.last(self._a.size)[k]


@dataclass
class TaskStats:
    runs: int = 0
    overruns: int = 0
    skipped: int = 0
    run_us: Samples = field(default_factory=Samples)
    late_us: Samples = field(default_factory=Samples)

    def summary(self) -> dict[str, float | int | None]:
        run, late = np.asarray(self.run_us, float), np.asarray(self.late_us, float)

        def pct(a, q):
            return percentile(a, q)
        return {"runs": self.runs, "overruns": self.overruns, "skipped": self.skipped,
                "run_us_mean": float(run.mean()) if run.size else None, "run_us_p50": pct(run, 50), "run_us_p99": pct(run, 99), "run_us_max": pct(run, 100),
                "late_us_p50": pct(late, 50), "late_us_p99": pct(late, 99), "late_us_max": pct(late, 100)}


class Loop:
    def __init__(self, tasks: list[Task], t0_us: int = 0,
                 cost_ns: Callable[[], int] = time.perf_counter_ns) -> None:
        names = [t.name for t in tasks]
        if len(set(names)) != len(names):
            raise ValueError(f"task names must be unique: {names}")
        self.tasks = list(tasks)
        self.period_us = {t.name: 1e6 / t.rate_hz for t in tasks}
        self.t0_us = t0_us
        self._k = {t.name: 0 for t in tasks}                # deadline index: t0 + k * period
        self.stats = {t.name: TaskStats() for t in tasks}
        self._cost_ns = cost_ns

    def deadline_us(self, task: Task) -> int:
        return self.t0_us + int(round(self._k[task.name] * self.period_us[task.name]))

    def next_deadline_us(self) -> int:
        return min(self.deadline_us(t) for t in self.tasks)

    def run_due(self, now_us: int) -> int:
        """Run every task whose deadline has come, in table order; the next deadline."""
        for task in self.tasks:
            deadline = self.deadline_us(task)
            if deadline > now_us:
                continue
            st = self.stats[task.name]
            t0 = self._cost_ns()
            task.fn(now_us)
            run_us = (self._cost_ns() - t0) / 1000.0
            st.runs += 1
            st.run_us.append(run_us)
            st.late_us.append(now_us - deadline)
            st.overruns += run_us > task.budget_us
            period = self.period_us[task.name]
            behind = int((now_us - deadline) // period)       # whole periods missed
            st.skipped += behind
            self._k[task.name] += 1 + behind
        return self.next_deadline_us()

    def run(self, clock: Clock, stop: Callable[[], bool], sleep: Callable[[float], None] = time.sleep) -> None:
        """The robot's loop: run what is due, sleep until the next deadline, until ``stop()``."""
        while not stop():
            nxt = self.run_due(clock.now_us())
            delay = (nxt - clock.now_us()) * 1e-6
            if delay > 0:
                sleep(delay)

    def summary(self) -> dict[str, dict]:
        return {name: st.summary() for name, st in self.stats.items()}


@dataclass(frozen=True)
class RealtimeSettings:
    priority: int = 0                    # SCHED_FIFO priority 1..99; 0: the normal scheduler
    cpus: tuple[int, ...] = ()           # CPU affinity; empty: any
    lock_memory: bool = False            # mlockall(MCL_CURRENT | MCL_FUTURE)


def apply_realtime(settings: RealtimeSettings) -> list[str]:
    """Apply what is permitted; a line per setting saying what happened (warnings for the
    refused ones)."""
    notes: list[str] = []
    if settings.cpus:
        try:
            os.sched_setaffinity(0, set(settings.cpus))
            notes.append(f"cpu affinity {sorted(settings.cpus)}")
        except (OSError, ValueError) as exc:
            notes.append(f"warning: cpu affinity {list(settings.cpus)} refused: {exc}")
    if settings.priority:
        try:
            os.sched_setscheduler(0, os.SCHED_FIFO, os.sched_param(settings.priority))
            notes.append(f"SCHED_FIFO priority {settings.priority}")
        except (OSError, ValueError) as exc:
            notes.append(f"warning: SCHED_FIFO priority {settings.priority} refused ({exc}); normal scheduling")
    if settings.lock_memory:
        try:
            import ctypes
            libc = ctypes.CDLL(None, use_errno=True)
            if libc.mlockall(3) != 0:                     # MCL_CURRENT | MCL_FUTURE
                raise OSError(ctypes.get_errno(), os.strerror(ctypes.get_errno()))
            notes.append("memory locked")
        except OSError as exc:
            notes.append(f"warning: mlockall refused ({exc}); memory may be paged")
    return notes
