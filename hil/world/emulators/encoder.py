"""HEDS-5500 wheel-encoder emulator: a simulated wheel's travelled distance in, exactly
what each count source of the robot would see out.

The wheel's path is a piecewise-linear distance over time -- the samples of the plant
(``(t_us, distance_m)`` pairs, e.g. one per 1 ms RK4 step) or a callable ``f(t_s) -> m``
sampled every ``step_us``. From it the emulator computes the exact time of every x4 edge
(where the distance crosses an edge position of the code wheel) and then renders:

* ``lines``: A/B levels sampled at a given rate, optionally with glitches (a sample that
  shows the diagonally opposite state: both lines jumped, an illegal transition);
* ``evdev_bytes`` / ``EvdevSimDevice``: the ``rotary-encoder`` input-event stream, one
  ``EV_REL REL_X +-1`` (or ``EV_ABS ABS_X``) and one ``SYN_REPORT`` per edge, stamped
  with the edge time (plus an optional interrupt latency) on the device's clock;
* ``sysfs_text`` / ``write_sysfs``: the Generic Counter ``count`` file, a hardware
  counter of 24 or 32 bits starting at a preset value and wrapping.

Edge positions. Edge k of the ideal code wheel sits at ``k * d`` (d = 2 pi r / 2000);
``edge_offsets_counts`` moves the four edges of each cycle by a fixed fraction of a count
(the datasheet's state-width and phase errors), so a speed estimator can be tested against
a real encoder's uneven edges. Count ``n`` is shown on the lines as Gray phase ``n mod 4``
(see ``firmware_py.drivers.encoder.quadrature``).

Randomness (glitches, latency) comes only from ``numpy.random.default_rng(seed)``; nothing
reads the wall clock: ``EvdevSimDevice`` follows an injected (simulated) clock.
"""

from __future__ import annotations

import math
import os
from dataclasses import dataclass
from pathlib import Path
from typing import Callable, Sequence

import numpy as np

from firmware_py.drivers.encoder.evdev import ABS_X, EV_ABS, EV_REL, EV_SYN, REL_X, SYN_REPORT, event_size
from firmware_py.drivers.encoder.quadrature import COUNTS_PER_REV, EncoderError
from firmware_py.drivers.encoder.speed import WHEEL_RADIUS_M
from firmware_py.kernel.clock import Clock

_EVENT_DTYPE = np.dtype([("tv_sec", "<i8"), ("tv_usec", "<i8"), ("type", "<u2"), ("code", "<u2"),
                         ("value", "<i4")])


class EmulatorError(EncoderError):
    """A wheel path or emulator setting that cannot be rendered."""


@dataclass(frozen=True)
class LineSamples:
    """Sampled A/B levels: equally long arrays; ``glitch`` marks the corrupted samples."""

    t_us: np.ndarray
    a: np.ndarray
    b: np.ndarray
    glitch: np.ndarray
    count: np.ndarray      # the true count at each sample


def _lattice_crossings(t_us: np.ndarray, d: np.ndarray, spacing: float, origin: float):
    """Where a piecewise-linear path d(t) crosses the points ``origin + m * spacing``:
    (crossing times, lattice index m, direction +1/-1), in path order."""
    m = np.floor((d - origin) / spacing).astype(np.int64)
    m0, m1 = m[:-1], m[1:]
    n = np.abs(m1 - m0)
    total = int(n.sum())
    if total == 0:
        return np.empty(0), np.empty(0, np.int64), np.empty(0, np.int64)
    seg = np.repeat(np.arange(len(n)), n)
    k = np.arange(total) - np.repeat(np.cumsum(n) - n, n)
    direction = np.sign(m1 - m0)[seg]
    lattice = np.where(direction > 0, m0[seg] + 1 + k, m0[seg] - k)
    d0, d1 = d[:-1][seg], d[1:][seg]
    t0, t1 = t_us[:-1][seg], t_us[1:][seg]
    p = origin + lattice * spacing
    times = t0 + (p - d0) / (d1 - d0) * (t1 - t0)
    return times, lattice, direction


class WheelEncoderEmulator:
    """Renders a wheel's path as the encoder's outputs (see the module docstring)."""

    def __init__(self, path: Callable[[float], float] | Sequence[tuple[int, float]], *,
                 t_end_us: int | None = None, t_start_us: int = 0, step_us: int = 1000,
                 counts_per_rev: int = COUNTS_PER_REV, radius_m: float = WHEEL_RADIUS_M,
                 edge_offsets_counts: Sequence[float] = (0.0, 0.0, 0.0, 0.0),
                 seed: int = 0) -> None:
        if callable(path):
            if t_end_us is None or t_end_us <= t_start_us or step_us <= 0:
                raise EmulatorError("a callable path needs t_end_us > t_start_us and step_us > 0")
            t = np.arange(t_start_us, t_end_us + step_us, step_us, dtype=np.float64)
            d = np.array([float(path(ti * 1e-6)) for ti in t])
        else:
            samples = np.asarray(path, dtype=np.float64)
            if samples.ndim != 2 or samples.shape[1] != 2 or len(samples) < 2:
                raise EmulatorError("a path is a callable or at least two (t_us, distance_m) pairs")
            t, d = samples[:, 0], samples[:, 1]
            if np.any(np.diff(t) <= 0):
                raise EmulatorError("path times must increase")
        if not np.all(np.isfinite(d)):
            raise EmulatorError("the path has non-finite distances")
        offsets = np.asarray(edge_offsets_counts, dtype=np.float64)
        if offsets.shape != (4,) or np.any(np.abs(offsets) >= 0.5):
            raise EmulatorError("edge_offsets_counts: four offsets, each within (-0.5, 0.5) counts")
        self.counts_per_rev = counts_per_rev
        self.distance_per_count_m = 2.0 * math.pi * radius_m / counts_per_rev
        self.t_us = t
        self.distance = d
        self._offsets = offsets
        self._seed = int(seed)
        self._rng = np.random.default_rng(seed)          # glitches
        self._stamp_cache: tuple[float, np.ndarray] | None = None
        self.edge_t_us, self.edge_count = self._edges()

    # --- the truth ----------------------------------------------------------------------

    def distance_m(self, t_us) -> np.ndarray | float:
        """The wheel's distance at ``t_us`` (linear between path samples, held outside)."""
        return np.interp(t_us, self.t_us, self.distance)

    def count_at(self, t_us) -> np.ndarray | int:
        """The true x4 count at ``t_us``: the number of edge positions at or below the distance."""
        x = np.asarray(self.distance_m(t_us)) / self.distance_per_count_m
        out = np.zeros(np.shape(x), dtype=np.int64)
        for i in range(4):
            out += np.floor((x - i - self._offsets[i]) / 4.0).astype(np.int64)
        out += 3
        return int(out) if out.ndim == 0 else out

    def speed_mps(self, t_us) -> np.ndarray | float:
        """The wheel's speed at ``t_us`` (the slope of the path segment holding it)."""
        i = np.clip(np.searchsorted(self.t_us, t_us, side="right") - 1, 0, len(self.t_us) - 2)
        return (self.distance[i + 1] - self.distance[i]) / ((self.t_us[i + 1] - self.t_us[i]) * 1e-6)

    def _edges(self) -> tuple[np.ndarray, np.ndarray]:
        """Every edge of the path: its time and the count just after it, in time order."""
        dpc = self.distance_per_count_m
        times, counts = [], []
        for i in range(4):
            t, m, direction = _lattice_crossings(self.t_us, self.distance, 4 * dpc, (i + self._offsets[i]) * dpc)
            times.append(t)
            counts.append(np.where(direction > 0, 4 * m + i, 4 * m + i - 1))
        t = np.concatenate(times)
        c = np.concatenate(counts)
        order = np.argsort(t, kind="stable")
        return t[order], c[order]

    # --- what the sources see -----------------------------------------------------------

    def lines(self, rate_hz: float, t_start_us: int | None = None, t_end_us: int | None = None,
              glitch_prob: float = 0.0) -> LineSamples:
        """A/B levels sampled every ``1e6 / rate_hz`` us over [t_start_us, t_end_us]; each
        sample is independently a glitch (the opposite state) with ``glitch_prob``."""
        if not rate_hz > 0 or not 0.0 <= glitch_prob <= 1.0:
            raise EmulatorError("rate_hz must be positive and glitch_prob within [0, 1]")
        start = self.t_us[0] if t_start_us is None else t_start_us
        end = self.t_us[-1] if t_end_us is None else t_end_us
        period = 1e6 / rate_hz
        t = np.round(start + np.arange(int((end - start) // period) + 1) * period).astype(np.int64)
        count = self.count_at(t)
        glitch = self._rng.random(len(t)) < glitch_prob if glitch_prob > 0 else np.zeros(len(t), bool)
        phase = (count + 2 * glitch) % 4
        a = (phase == 2) | (phase == 3)
        b = (phase == 1) | (phase == 2)
        return LineSamples(t, a, b, glitch, count)

    def evdev_bytes(self, t_from_us: float, t_to_us: float, *, mode: str = "rel",
                    abs_steps: int | None = None, clock_offset_us: int = 0,
                    irq_latency_us: float = 0.0) -> bytes:
        """The input events of the edges stamped in (t_from_us, t_to_us] (simulation time).

        ``mode="rel"``: REL_X +-1 per edge; ``mode="abs"``: ABS_X = count mod ``abs_steps``
        (the driver's rollover). The stamps written into the events are the simulation time
        plus ``clock_offset_us``: a device left on CLOCK_REALTIME is about 1.7e15 us ahead of
        a fresh boot's CLOCK_MONOTONIC. Interrupt latency: a seeded exponential delay with
        mean ``irq_latency_us`` (the stamps stay in order)."""
        stamps = self._stamps(irq_latency_us)
        lo, hi = np.searchsorted(stamps, [t_from_us, t_to_us], side="right")
        return self._render(stamps[lo:hi], self.edge_count[lo:hi], lo, mode, abs_steps, clock_offset_us)

    def _stamps(self, irq_latency_us: float) -> np.ndarray:
        """Edge stamps in whole microseconds, computed once per latency and cached, so the
        stream is the same however it is cut into calls."""
        cache = self._stamp_cache
        if cache is not None and cache[0] == irq_latency_us:
            return cache[1]
        t = self.edge_t_us
        if irq_latency_us > 0:
            t = t + np.random.default_rng((self._seed, 1)).exponential(irq_latency_us, len(t))
        stamps = np.maximum.accumulate(np.floor(t)).astype(np.int64) if len(t) else np.empty(0, np.int64)
        self._stamp_cache = (irq_latency_us, stamps)
        return stamps

    def _render(self, stamps: np.ndarray, counts: np.ndarray, first: int, mode: str,
                abs_steps: int | None, clock_offset_us: int) -> bytes:
        if mode not in ("rel", "abs"):
            raise EmulatorError(f"mode must be 'rel' or 'abs', got {mode!r}")
        if mode == "abs" and (abs_steps is None or abs_steps < 2):
            raise EmulatorError("mode 'abs' needs abs_steps >= 2 (the driver's rotary-encoder,steps)")
        n = len(stamps)
        events = np.zeros(2 * n, dtype=_EVENT_DTYPE)
        sec, usec = np.divmod(stamps + int(clock_offset_us), 1_000_000)
        events["tv_sec"][0::2] = events["tv_sec"][1::2] = sec
        events["tv_usec"][0::2] = events["tv_usec"][1::2] = usec
        if mode == "rel":
            before = np.concatenate(([self._count_before(first)], counts[:-1])) if n else counts
            events["type"][0::2], events["code"][0::2] = EV_REL, REL_X
            events["value"][0::2] = counts - before
        else:
            events["type"][0::2], events["code"][0::2] = EV_ABS, ABS_X
            events["value"][0::2] = np.mod(counts, abs_steps)
        events["type"][1::2], events["code"][1::2] = EV_SYN, SYN_REPORT
        data = events.tobytes()
        if len(data) != 2 * n * event_size:
            raise EmulatorError("event layout does not match struct input_event")
        return data

    def _count_before(self, edge_index: int) -> int:
        if edge_index > 0:
            return int(self.edge_count[edge_index - 1])
        return int(self.count_at(self.t_us[0]))

    def sysfs_value(self, t_us: float, bits: int = 24, preset: int = 0) -> int:
        """The raw hardware counter at ``t_us``: (preset + count) mod 2**bits."""
        return (int(preset) + int(self.count_at(t_us))) % (1 << bits)

    def sysfs_text(self, t_us: float, bits: int = 24, preset: int = 0) -> str:
        """The ``countY/count`` file content at ``t_us`` (decimal and a newline)."""
        return f"{self.sysfs_value(t_us, bits, preset)}\n"

    def write_sysfs(self, path: str | os.PathLike[str], t_us: float, bits: int = 24, preset: int = 0) -> None:
        """Write the count file atomically (a reader never sees half a number)."""
        path = Path(path)
        tmp = path.with_name(path.name + ".tmp")
        tmp.write_text(self.sysfs_text(t_us, bits, preset))
        os.replace(tmp, path)


class EvdevSimDevice:
    """The encoder's ``/dev/input/eventN`` as a ``sim://`` device (``firmware_py.drivers.transport
    .register_sim``): each ``device_output()`` returns the events stamped since the previous
    call, up to the injected clock's now. Writes to an input device are ignored."""

    def __init__(self, emulator: WheelEncoderEmulator, clock: Clock, **evdev_options) -> None:
        self._emulator = emulator
        self._clock = clock
        self._options = evdev_options
        self._sent_to_us = -math.inf

    def device_output(self) -> bytes:
        now = self._clock.now_us()
        data = self._emulator.evdev_bytes(self._sent_to_us, now, **self._options)
        self._sent_to_us = now
        return data

    def device_input(self, data: bytes) -> None:
        return None
