"""Commissioning: the robot drives designed manoeuvres in a declared area and finds out what it
is (``docs/commissioning.md``).

Three pure parts, each behind the runtime's thin shell:

* ``Program``: the drive. In a circle of the operator's ``radius_m`` around where the robot
  stands, at most ``speed_mps``, it laps a stadium (two straights of 1.1 R joined by half
  circles of 0.25 R, the start on the middle of the right-hand straight, counter-clockwise),
  following it by pure pursuit with a speed PI, and adds the excitation of each phase (the
  ``PHASES`` table). It ends in a controlled stop, and aborts into one when the robot leaves
  the area or runs faster than the cap.
* ``Record``: what the runtime measured while the program drove (every IMU sample, every fix,
  the encoder's count and the command at every control tick).
* ``identify``: the record -> each parameter with its 95 % interval (``estimator.commissioning_fit``),
  refused with the reason where the data cannot support it; ``fragment``: the values that passed
  as the configuration tables the robot loads at its next start.

| phase | speed | drives | identifies |
|---|---|---|---|
| ``still`` | 0 | nothing, 3 s | the gyro's bias (the dead reckoning's) |
| ``low`` | ``LOW_SPEED_MPS`` | steering steps of +-``LOW_STEP_RAD`` on the path's command, 0.5-1.5 s each, 40 s | steering trim and gain, servo time constant, actuation latency |
| ``drive`` | 40, 70, 100 % of cruise | at each: hold, coast 2.5 s, torque steps up and down, a slow torque ramp through the ESC's dead band | effective mass, rolling and viscous resistance, ESC dead band |
| ``cruise`` | cruise | steering steps (a lateral acceleration of about 0.8 m/s^2), 40 s | the latency and lag at speed (tire slip) |
| ``stop`` | to 0 | controlled stop, 2 s standing | |

Cruise is the speed cap, or the fastest the half circles allow at ``lateral_accel_mps2``
(``sqrt(a 0.25 R)``), whichever is lower. The wheel radius (wheel distance against GPS
distance on the straights) and the GPS latency (the fixes against the dead-reckoned track)
come from the whole drive.
"""

from __future__ import annotations

import dataclasses
import io
import json
import math
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from firmware_py.controllers.vehicle import VehicleModel
from firmware_py.estimator import commissioning_fit as fit
from firmware_py.estimator.commissioning_fit import Estimate
from firmware_py.kernel.angles import wrap_angle
from firmware_py.kernel.files import write_atomic
from firmware_py.kernel.messages import DriveCommand, VehicleState
from firmware_py.kernel.tables import positive, ranged

LOW_SPEED_MPS = 1.0           # the low-speed steering test: slow enough for the tires to follow the wheels
LOW_STEP_RAD = 0.05
STILL_S = 3.0
LOW_S = 40.0
CRUISE_S = 40.0
COAST_S = 2.5
STOP_HOLD_S = 2.0
LEVELS = (0.4, 0.7, 1.0)      # the drive phase's speeds, of cruise
STEP_UP_MPS2 = 2.0            # the drive phase's torque steps, as accelerations on the configured body
STEP_DOWN_MPS2 = 2.5
RAMP_TOP = 0.08               # the torque ramp's top, of the torque limit (ESC dead bands are a few %)
CRUISE_OF_CAP = 0.9           # cruise below the cap: room for the steps and the PI's overshoot
CRUISE_LATERAL_STEP_MPS2 = 0.8     # the cruise steering steps' size, as a lateral acceleration
MIN_CRUISE_MPS = 1.5
STRAIGHT_HALF = 0.55          # of the area's radius: the straights' half length
TURN_RADIUS = 0.25            # of the area's radius: the half circles'
SPEED_MARGIN = 1.2            # faster than the cap by this: abort
GPS_STALE_S = 0.6             # no fix this long (two of the MNAV's 4 Hz fixes missed): abort
IMU_STALE_S = 0.1             # no IMU sample this long (five of its 50 Hz): abort
SPEED_P_PER_S = 1.5           # the speed PI: m/s^2 per m/s of error
SPEED_I_PER_S2 = 1.0
SPEED_I_LIMIT_MPS2 = 12.0     # its integral's limit: a resistance three times the configured one, an ESC dead band


@dataclass(frozen=True)
class CommissioningTable:
    """The config's ``[commissioning]``: the area and speed when the operator does not declare
    them with the command (0: none; commissioning then needs them from the command), where the
    results go, and the drive's limits."""

    radius_m: float = ranged(0.0, 0.0)
    speed_mps: float = ranged(0.0, 0.0)
    # the configuration fragment written on success, and loaded at every start when it exists;
    # the report (JSON) and the record (.npz) beside it. "": commissioning writes nothing
    fragment: str = "/var/lib/firmware_py/commissioned.toml"
    lateral_accel_mps2: float = positive(2.0)     # the most the half circles may ask
    link_timeout_s: float = positive(3.0)         # a base station that started it, unheard this long: stop
    seed: int = 0                       # the excitation's step sequence


@dataclass(frozen=True)
class Area:
    """Where the operator lets the robot drive: a circle around where it stood, a speed cap."""

    x_m: float
    y_m: float
    heading_rad: float
    radius_m: float
    speed_mps: float

    def check(self, length_m: float) -> str | None:
        """Why the robot cannot be commissioned in it (None: it can), short enough for a
        STATUSTEXT: the radius must allow half circles of two lengths, the cap the cruise."""
        if not (math.isfinite(self.radius_m) and math.isfinite(self.speed_mps)):
            return "area radius and speed must be finite"
        least = 2.0 * length_m / TURN_RADIUS
        if self.radius_m < least:
            return f"radius {self.radius_m:g} m < {least:.0f} m"
        if self.speed_mps < MIN_CRUISE_MPS:
            return f"speed cap {self.speed_mps:g} < {MIN_CRUISE_MPS:g} m/s"
        return None


def least_radius_m(speed_mps: float, lateral_accel_mps2: float) -> float:
    """The area radius whose half circles allow ``speed_mps`` at ``lateral_accel_mps2``."""
    return speed_mps ** 2 / lateral_accel_mps2 / TURN_RADIUS


class Stadium:
    """The path: two straights joined by half circles, counter-clockwise, arc length ``s`` from
    the start (the middle of the right-hand straight, heading along the robot's start heading)."""

    def __init__(self, area: Area) -> None:
        self.a = STRAIGHT_HALF * area.radius_m
        self.rho = TURN_RADIUS * area.radius_m
        self.lap_m = 4.0 * self.a + 2.0 * math.pi * self.rho
        c, s = math.cos(area.heading_rad), math.sin(area.heading_rad)
        self._f, self._n = (c, s), (-s, c)
        self._o = (area.x_m, area.y_m)
        self.heading0 = area.heading_rad

    def _local(self, s: float) -> tuple[float, float, float, float]:
        """(along, left, heading from the start heading, curvature) at arc length ``s``."""
        a, rho = self.a, self.rho
        s = s % self.lap_m
        if s < a:
            return s, 0.0, 0.0, 0.0
        s -= a
        turn = math.pi * rho
        if s < turn:
            ang = s / rho
            return a + rho * math.sin(ang), rho - rho * math.cos(ang), ang, 1.0 / rho
        s -= turn
        if s < 2.0 * a:
            return a - s, 2.0 * rho, math.pi, 0.0
        s -= 2.0 * a
        if s < turn:
            ang = s / rho
            return -a - rho * math.sin(ang), rho + rho * math.cos(ang), math.pi + ang, 1.0 / rho
        s -= turn
        return -a + s, 0.0, 0.0, 0.0

    def straight_ahead_m(self, s: float) -> float:
        """How much of the straight the arc length ``s`` lies on is still ahead (0 in a turn)."""
        a, turn = self.a, math.pi * self.rho
        s = s % self.lap_m
        for start, end in ((-a, a), (a + turn, 3.0 * a + turn), (3.0 * a + 2.0 * turn, 5.0 * a + 2.0 * turn)):
            if start <= s < end:
                return end - s
        return 0.0

    def point(self, s: float) -> tuple[float, float, float, float]:
        """(x, y, heading, curvature) of the path at ``s``, world frame."""
        along, left, th, k = self._local(s)
        (fx, fy), (nx, ny) = self._f, self._n
        return (self._o[0] + along * fx + left * nx, self._o[1] + along * fy + left * ny,
                wrap_angle(self.heading0 + th), k)

    def project(self, x: float, y: float, s_guess: float, window_m: float = 5.0) -> float:
        """The arc length nearest (x, y) within ``window_m`` of ``s_guess`` (0.1 m steps)."""
        grid = s_guess + np.arange(-window_m, window_m + 1e-9, 0.1)
        d = [(px - x) ** 2 + (py - y) ** 2 for px, py, _, _ in (self.point(s) for s in grid)]
        return float(grid[int(np.argmin(d))])


@dataclass(frozen=True)
class Plan:
    """The drive's speeds, derived from the area and the configuration."""

    cruise_mps: float
    low_mps: float
    cruise_step_rad: float

    @classmethod
    def for_area(cls, area: Area, model: VehicleModel, lateral_accel_mps2: float) -> "Plan":
        cruise = min(CRUISE_OF_CAP * area.speed_mps, math.sqrt(lateral_accel_mps2 * TURN_RADIUS * area.radius_m))
        step = min(LOW_STEP_RAD, CRUISE_LATERAL_STEP_MPS2 * model.length_m / cruise ** 2)
        return cls(cruise, min(LOW_SPEED_MPS, 0.5 * cruise), step)


class Program:
    """The commissioning drive, tick by tick (see the module docstring). ``step`` gives the
    command for the robot's own state; ``phase`` is what it is doing ("done" or "aborted" at
    the end, ``reason`` then says why)."""

    def __init__(self, area: Area, model: VehicleModel, table: CommissioningTable, t_us: int) -> None:
        self.area, self.model = area, model
        self.plan = Plan.for_area(area, model, table.lateral_accel_mps2)
        self.path = Stadium(area)
        self._rng = np.random.default_rng(table.seed)
        self.started_us = t_us
        self.phase = "still"
        self.reason = ""
        self._phase_us = t_us
        self._s = 0.0
        self._integral = 0.0
        self._last_us = t_us
        self._excite, self._excite_until_us = 0.0, t_us
        self._level = 0
        self._drive_step = 0
        self._drive_step_us = t_us
        self._stood_us: int | None = None
        self._open_loop_from_us = t_us           # the drive step waiting for a straight (-1: started)
        self.phases: list[tuple[str, int]] = [("still", t_us)]   # each phase and when it began

    # -- the schedule ---------------------------------------------------------------------------

    @property
    def finished(self) -> bool:
        return self.phase in ("done", "aborted")

    def _enter(self, phase: str, t_us: int) -> None:
        self.phase, self._phase_us = phase, t_us
        self.phases.append((phase, t_us))

    def abort(self, reason: str, t_us: int) -> None:
        """End the drive now (a controlled stop follows: the caller's)."""
        if not self.finished:
            self.reason = reason
            self._enter("aborted", t_us)

    def step(self, t_us: int, own: VehicleState) -> DriveCommand:
        dt = max((t_us - self._last_us) * 1e-6, 0.0)
        self._last_us = t_us
        since = (t_us - self._phase_us) * 1e-6
        area, plan = self.area, self.plan
        if math.hypot(own.x_m - area.x_m, own.y_m - area.y_m) > area.radius_m:
            self.abort(f"left the area ({area.radius_m:g} m)", t_us)
        elif own.speed_mps > SPEED_MARGIN * area.speed_mps:
            self.abort(f"speed {own.speed_mps:.1f} m/s above the cap {area.speed_mps:g}", t_us)
        if self.finished:
            return self._stop(t_us, own)
        if self.phase == "still":
            if since >= STILL_S:
                self._enter("low", t_us)
            return DriveCommand(t_us, 0.0, 0.0)
        steer = self._pursue(own)
        if self.phase == "low":
            tau = self._speed(plan.low_mps, own, dt)
            if own.speed_mps >= 0.8 * plan.low_mps:
                steer += self._steps(t_us, LOW_STEP_RAD, 0.5, 1.5)
            if since >= LOW_S:
                self._enter("drive", t_us)
                self._level, self._drive_step, self._drive_step_us = 0, 0, t_us
                self._open_loop_from_us = t_us
            return DriveCommand(t_us, tau, steer)
        if self.phase == "drive":
            return DriveCommand(t_us, self._drive(t_us, own, dt), steer)
        if self.phase == "cruise":
            tau = self._speed(plan.cruise_mps, own, dt)
            if own.speed_mps >= 0.9 * plan.cruise_mps:
                steer += self._steps(t_us, plan.cruise_step_rad, 0.4, 1.2)
            if since >= CRUISE_S:
                self._enter("stop", t_us)
            return DriveCommand(t_us, tau, steer)
        # stop: brake to a stand, then stand
        if abs(own.speed_mps) >= 0.05:
            self._stood_us = None
        elif self._stood_us is None:
            self._stood_us = t_us
        elif (t_us - self._stood_us) * 1e-6 >= STOP_HOLD_S:
            self._enter("done", t_us)
        return self._stop(t_us, own)

    # the drive phase: per level, (what, seconds): hold the speed, coast, torque steps, a ramp
    DRIVE_STEPS = (("hold", 4.0), ("coast", COAST_S), ("hold", 2.0), ("up", 0.7), ("hold", 2.0),
                   ("down", 0.6), ("hold", 2.0), ("ramp", 2.5), ("hold", 1.5))

    def _drive(self, t_us: int, own: VehicleState, dt: float) -> float:
        m = self.model
        level = LEVELS[self._level] * self.plan.cruise_mps
        what, length_s = self.DRIVE_STEPS[self._drive_step]
        since = (t_us - self._drive_step_us) * 1e-6
        if what != "hold" and self._drive_step_us == self._open_loop_from_us:
            # an open-loop piece starts only on a straight long enough for it (the drive's model
            # is the straight line's): until then the speed is held
            if self.path.straight_ahead_m(self._s) < abs(own.speed_mps) * length_s + 2.0 * m.length_m:
                self._drive_step_us = self._open_loop_from_us = t_us
                return self._speed(level, own, dt)
            self._open_loop_from_us = -1
        limit = m.drive_torque_limit_n_m
        hold = self._hold_torque(own.speed_mps)
        if what == "hold":
            tau = self._speed(level, own, dt)
        elif what == "coast":
            tau = 0.0
        elif what == "up":
            tau = hold + m.mass_kg * m.wheel_radius_m * STEP_UP_MPS2
        elif what == "down":
            tau = hold - m.mass_kg * m.wheel_radius_m * STEP_DOWN_MPS2
        else:                                   # ramp: from 0 through the ESC's dead band
            tau = RAMP_TOP * limit * since / length_s
        if what != "hold" and (own.speed_mps > self.area.speed_mps
                               or (what in ("coast", "down") and own.speed_mps < 0.3 * level)):
            since = length_s                      # too fast, or too slow to learn anything more: on
        if since >= length_s:
            self._drive_step += 1
            self._drive_step_us = self._open_loop_from_us = t_us
            if self._drive_step == len(self.DRIVE_STEPS):
                self._drive_step = 0
                self._level += 1
                if self._level == len(LEVELS):
                    self._enter("cruise", t_us)
        return tau

    def _steps(self, t_us: int, size_rad: float, shortest_s: float, longest_s: float) -> float:
        """A random sequence of steering steps of +-``size_rad`` (and none), each held for a
        random while: what the steering fit needs (every frequency the servo passes)."""
        if t_us >= self._excite_until_us:
            self._excite = float(self._rng.choice((-size_rad, 0.0, size_rad)))
            self._excite_until_us = t_us + int(1e6 * self._rng.uniform(shortest_s, longest_s))
        return self._excite

    # -- the path and the speed ---------------------------------------------------------------

    def _pursue(self, own: VehicleState) -> float:
        """Pure pursuit from the rear axle to a point ``lookahead`` ahead on the path."""
        m = self.model
        rear_x = own.x_m - m.d_m * math.cos(own.heading_rad)
        rear_y = own.y_m - m.d_m * math.sin(own.heading_rad)
        self._s = self.path.project(rear_x, rear_y, self._s)
        lookahead = max(2.0 * m.length_m, 1.0 * abs(own.speed_mps))
        gx, gy, _, _ = self.path.point(self._s + lookahead)
        alpha = wrap_angle(math.atan2(gy - rear_y, gx - rear_x) - own.heading_rad)
        dist = max(math.hypot(gx - rear_x, gy - rear_y), 1e-3)
        steer = math.atan(2.0 * m.length_m * math.sin(alpha) / dist)
        return max(-m.steer_limit_rad, min(m.steer_limit_rad, steer))

    def _hold_torque(self, speed_mps: float) -> float:
        m = self.model
        return m.wheel_radius_m * (m.rolling_resistance_n + m.viscous_resistance_n_per_mps * max(speed_mps, 0.0))

    def _speed(self, target_mps: float, own: VehicleState, dt: float) -> float:
        """A speed PI (``SPEED_P_PER_S``, ``SPEED_I_PER_S2``) about the torque that holds the
        speed against the configured resistance, within half the torque limit (the integral
        held while the torque is at that limit)."""
        m = self.model
        error = target_mps - own.speed_mps
        scale = m.mass_kg * m.wheel_radius_m
        limit = 0.5 * m.drive_torque_limit_n_m
        integral = max(-SPEED_I_LIMIT_MPS2, min(SPEED_I_LIMIT_MPS2, self._integral + SPEED_I_PER_S2 * error * dt))
        tau = self._hold_torque(own.speed_mps) + scale * (SPEED_P_PER_S * error + integral)
        if abs(tau) < limit:
            self._integral = integral
        return max(-limit, min(limit, tau))

    def _stop(self, t_us: int, own: VehicleState) -> DriveCommand:
        """Brake at 1 m/s^2 (less below 0.5 m/s), wheels straight."""
        m = self.model
        v = own.speed_mps
        return DriveCommand(t_us, -m.mass_kg * m.wheel_radius_m * max(-1.0, min(1.0, v / 0.5)), 0.0)


# -- what the runtime measured --------------------------------------------------------------------

@dataclass
class Record:
    """The drive as measured: every IMU sample ``(t_us, yaw rate, forward acceleration)``, every
    fresh fix ``(t_us, east, north, ground speed)`` (local frame), and at every control tick ``(t_us, encoder
    count so far, drive torque and steering commanded, the estimate's x, y, heading, speed)``;
    the program's phases ``(name, t_us began)``."""

    imu: list[tuple[int, float, float]] = field(default_factory=list)
    fixes: list[tuple[int, float, float, float]] = field(default_factory=list)
    ticks: list[tuple[int, int, float, float, float, float, float, float]] = field(default_factory=list)
    phases: list[tuple[str, int]] = field(default_factory=list)

    def imu_sample(self, t_us: int, yaw_rate_radps: float, accel_mps2: float) -> None:
        if math.isfinite(yaw_rate_radps) and math.isfinite(accel_mps2):
            self.imu.append((t_us, yaw_rate_radps, accel_mps2))

    def fix(self, t_us: int, east_m: float, north_m: float, speed_mps: float) -> None:
        if math.isfinite(east_m) and math.isfinite(north_m) and math.isfinite(speed_mps):
            self.fixes.append((t_us, east_m, north_m, speed_mps))

    def tick(self, t_us: int, count: int, command: DriveCommand, own: VehicleState) -> None:
        """A control tick: ``count`` the encoder's count (its source's, cumulative)."""
        self.ticks.append((t_us, count, command.tau_drive_n_m, command.steer_cmd_rad,
                           own.x_m, own.y_m, own.heading_rad, own.speed_mps))

    def arrays(self) -> dict[str, np.ndarray]:
        return {"imu": np.asarray(self.imu, float).reshape(-1, 3), "fixes": np.asarray(self.fixes, float).reshape(-1, 4),
                "ticks": np.asarray(self.ticks, float).reshape(-1, 8),
                "phase_names": np.asarray([p for p, _ in self.phases]),
                "phase_t_us": np.asarray([t for _, t in self.phases], float)}

    @classmethod
    def load(cls, path: str | Path) -> "Record":
        with np.load(path) as z:
            rec = cls([tuple(r) for r in z["imu"]], [tuple(r) for r in z["fixes"]],
                      [tuple(r) for r in z["ticks"]],
                      [(str(n), int(t)) for n, t in zip(z["phase_names"], z["phase_t_us"])])
        return rec


# -- identification -----------------------------------------------------------------------------

KEYS = ("wheel_radius_m", "gps_latency_s", "steer_gain", "steer_trim_rad", "steer_tau_s", "actuation_latency_s",
        "cruise_steer_gain", "cruise_steer_tau_s", "cruise_actuation_latency_s", "effective_mass_kg",
        "rolling_resistance_n", "viscous_resistance_n_per_mps", "drive_deadband")
SMOOTH_TICKS = 7              # the encoder's distance: a quadratic over +-7 ticks (0.28 s at 50 Hz)
STRETCH_S = 4.0               # wheel-radius stretches: this long, nearly straight
STRAIGHT_RAD = 0.15           # a stretch turning less than this is straight
STEADY = 0.1                  # ... and one whose speed varies less than this fraction is steady
TORQUE_EDGE_S = 0.2           # drive samples this near a torque step are left out (the smoothing's reach)
DRIVE_LATENCY_STEP_S = 0.005 # the ESC's latency grid: 0 to the steering's and this above it
DRIVE_LATENCY_ABOVE_S = 0.04
DRIVE_MIN_SPEED_MPS = 0.5     # slower, the resistance fades (the wheels' stiction): not the drive's model
JACKKNIFE_BLOCKS = 6          # the stretches of a phase whose spread widens its intervals (the model's misfit)


@dataclass(frozen=True)
class Findings:
    """Every parameter identified (or refused), what the drive covered, and the derived figures."""

    estimates: dict[str, Estimate]
    derived: dict[str, float | None]
    phases: dict[str, float]                  # seconds per phase

    def as_dict(self) -> dict[str, Any]:
        return {"estimates": {k: dataclasses.asdict(e) for k, e in self.estimates.items()},
                "derived": dict(self.derived), "phases_s": dict(self.phases)}


def _local_quadratic(t: np.ndarray, y: np.ndarray, half: int) -> tuple[np.ndarray, np.ndarray]:
    """First and second derivatives of ``y`` at each ``t`` from a least-squares quadratic over
    the ``2 half + 1`` samples about it (the ends: their nearest full window's)."""
    n = t.size
    if n < 2 * half + 1:
        g = np.gradient(y, t) if n > 1 else np.zeros(n)
        return g, np.gradient(g, t) if n > 1 else np.zeros(n)
    idx = np.clip(np.arange(n), half, n - 1 - half)
    win = idx[:, None] + np.arange(-half, half + 1)[None, :]
    dt = t[win] - t[:, None]
    yy = y[win] - y[:, None]
    s1, s2, s3, s4 = (np.sum(dt ** k, axis=1) for k in (1, 2, 3, 4))
    s0 = np.full(n, 2 * half + 1.0)
    b0, b1, b2 = yy.sum(axis=1), (yy * dt).sum(axis=1), (yy * dt ** 2).sum(axis=1)
    m = np.stack([np.stack([s0, s1, s2], -1), np.stack([s1, s2, s3], -1), np.stack([s2, s3, s4], -1)], -2)
    c = np.linalg.solve(m, np.stack([b0, b1, b2], -1)[..., None])[..., 0]
    return c[:, 1], 2.0 * c[:, 2]


def _dead_reckon(t: np.ndarray, v: np.ndarray, w: np.ndarray, lever_m: float,
                 x0: float, y0: float, th0: float) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """The reference point's track from the wheel speed and the yaw rate alone (trapezoids)."""
    dt = np.diff(t)
    th = th0 + np.concatenate([[0.0], np.cumsum(0.5 * (w[1:] + w[:-1]) * dt)])
    vx = v * np.cos(th) - lever_m * w * np.sin(th)
    vy = v * np.sin(th) + lever_m * w * np.cos(th)
    x = x0 + np.concatenate([[0.0], np.cumsum(0.5 * (vx[1:] + vx[:-1]) * dt)])
    y = y0 + np.concatenate([[0.0], np.cumsum(0.5 * (vy[1:] + vy[:-1]) * dt)])
    return x, y, th


def _phase_mask(t_us: np.ndarray, phases: list[tuple[str, int]], name: str) -> np.ndarray:
    mask = np.zeros(t_us.size, bool)
    for i, (p, start) in enumerate(phases):
        if p == name:
            end = phases[i + 1][1] if i + 1 < len(phases) else math.inf
            mask |= (t_us >= start) & (t_us < end)
    return mask


def _widened(e: Estimate, rel: float) -> Estimate:
    """``e`` with ``rel`` of its value added to its interval's half-widths in quadrature."""
    if not e.ok:
        return e
    extra = rel * abs(e.value)
    lo = e.value - math.hypot(e.value - e.low, extra)
    hi = e.value + math.hypot(e.high - e.value, extra)
    return dataclasses.replace(e, low=lo, high=hi)


def _jackknifed(fit_on, mask: np.ndarray, local=None) -> dict[str, Estimate]:
    """``fit_on(mask)``'s estimates, each interval widened to at least the 95 % interval of a
    delete-one-block jackknife over ``JACKKNIFE_BLOCKS`` stretches of the samples in time:
    the spread of what the stretches say is the model's own misfit (a world that is not quite
    the fit's model), which the residuals' statistics do not see. ``local(full)``: the fit
    to run on the stretches, given the full fit (a narrower grid about its optimum)."""
    full = fit_on(mask)
    idx = np.flatnonzero(mask)
    if idx.size < JACKKNIFE_BLOCKS * 50 or not any(e.ok for e in full.values()):
        return full
    part_fit = fit_on if local is None else local(full)
    values: dict[str, list[float]] = {k: [] for k in full}
    for block in np.array_split(idx, JACKKNIFE_BLOCKS):
        m = mask.copy()
        m[block] = False
        for k, e in part_fit(m).items():
            if e.ok:
                values[k].append(e.value)
    out = {}
    for k, e in full.items():
        vals = np.asarray(values[k], float)
        if not e.ok or vals.size < JACKKNIFE_BLOCKS:
            out[k] = e
            continue
        k_blocks = vals.size
        half = 1.96 * math.sqrt((k_blocks - 1) / k_blocks * float(np.sum((vals - vals.mean()) ** 2)))
        low = e.value - half
        if e.low >= 0.0:
            low = max(low, 0.0)
        out[k] = dataclasses.replace(e, low=min(e.low, low), high=max(e.high, e.value + half))
    return out


def _steering_jackknifed(t, u, v, w, mask: np.ndarray, length_m: float) -> dict[str, Estimate]:
    """The steering fit over ``mask``, jackknifed (the stretches on a grid about the full fit's
    latency and time constant)."""
    def local(full: dict[str, Estimate]):
        d, tau = full["actuation_latency_s"], full["steer_tau_s"]
        if not (d.ok and tau.ok):
            return lambda m: fit.fit_steering(t[m], u[m], v[m], w[m], length_m)
        delays = np.arange(max(d.value - 0.02, 0.0), d.value + 0.0205, 0.001)
        taus = tau.value * np.geomspace(0.7, 1.4, 40)
        return lambda m: fit.fit_steering(t[m], u[m], v[m], w[m], length_m, latencies_s=delays, taus_s=taus)
    return _jackknifed(lambda m: fit.fit_steering(t[m], u[m], v[m], w[m], length_m), mask, local)


def identify(record: Record, model: VehicleModel, counts_per_rev: int, lever_m: float, gps_latency_s: float,
             gps_sigma_m: float) -> Findings:
    """Each parameter from the drive (see the module docstring), with what the robot was
    configured with where a step needs another's value before it is found."""
    a = record.arrays()
    ticks, imu, fixes = a["ticks"], a["imu"], a["fixes"]
    phases = record.phases
    refused: dict[str, Estimate] = {}
    if ticks.shape[0] < 100 or imu.shape[0] < 100:
        e = fit._refused("the drive recorded too little (it ended early)", int(ticks.shape[0]))
        return Findings({k: e for k in KEYS}, {}, {})
    t_us = ticks[:, 0]
    t = (t_us - t_us[0]) * 1e-6
    keep = np.concatenate([[True], np.diff(t) > 0.0])
    ticks, t_us, t = ticks[keep], t_us[keep], t[keep]
    r0 = model.wheel_radius_m
    dist = (ticks[:, 1] - ticks[0, 1]) * 2.0 * math.pi * r0 / counts_per_rev
    v0, a0 = _local_quadratic(t, dist, SMOOTH_TICKS)        # at the configured radius
    tau_cmd, u_cmd = ticks[:, 2], ticks[:, 3]
    t_imu = (imu[:, 0] - t_us[0]) * 1e-6
    still = _phase_mask(imu[:, 0], phases, "still") & (t_imu >= t_imu[0] + 0.5)
    bias, bias_se = 0.0, 0.0
    if np.count_nonzero(still) >= 20:
        at_rest = imu[still, 1]
        bias = float(np.mean(at_rest))
        bias_se = float(np.std(at_rest, ddof=1) * math.sqrt(fit._inflation(at_rest) / at_rest.size))
    w = np.interp(t, t_imu, imu[:, 1] - bias)
    moving = ~_phase_mask(t_us, phases, "still")
    start = int(np.argmax(moving)) if moving.any() else 0
    x0, y0, th0 = ticks[start, 4], ticks[start, 5], ticks[start, 6]
    t_fix = (fixes[:, 0] - t_us[0]) * 1e-6 if fixes.size else np.zeros(0)

    def track(scale: float) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        x, y, th = _dead_reckon(t[start:], scale * v0[start:], w[start:], lever_m, x0, y0, th0)
        return x, y, th

    def radius(latency_s: float) -> Estimate:
        x, y, th = track(1.0)
        ts = t[start:]
        segments = []
        tf = t_fix - latency_s
        inside = (tf >= ts[0]) & (tf <= ts[-1])
        tf_in, fx, fy = tf[inside], fixes[inside, 1], fixes[inside, 2]
        i = 0
        while i < tf_in.size:
            j = int(np.searchsorted(tf_in, tf_in[i] + STRETCH_S))
            if j >= tf_in.size:
                break
            a_s, b_s = tf_in[i], tf_in[j]
            turn = abs(float(np.interp(b_s, ts, th) - np.interp(a_s, ts, th)))
            sel = (ts >= a_s) & (ts <= b_s)
            speeds = v0[start:][sel]
            if turn < STRAIGHT_RAD and speeds.size and speeds.min() > 0.5 and np.ptp(speeds) < STEADY * speeds.mean():
                wheel = math.hypot(np.interp(b_s, ts, x) - np.interp(a_s, ts, x), np.interp(b_s, ts, y) - np.interp(a_s, ts, y))
                gps = math.hypot(fx[j] - fx[i], fy[j] - fy[i])
                segments.append((wheel, gps))
            i = j
        return fit.fit_wheel_radius(segments, r0, gps_sigma_m) if segments else \
            fit._refused("no straight stretch of the drive had GPS fixes at both ends", 0)

    def gps_latency(scale: float) -> Estimate:
        # the reference point's speed from the wheels and the gyro (what the GPS's velocity is of)
        ts = t[start:]
        speed = np.hypot(scale * v0[start:], lever_m * w[start:])
        return fit.fit_gps_latency(t_fix, fixes[:, 3], ts, speed)

    r_est = radius(gps_latency_s)
    scale = r_est.value / r0 if r_est.ok else 1.0
    lat_est = gps_latency(scale)
    if lat_est.ok:
        r_est = radius(lat_est.value)
        scale = r_est.value / r0 if r_est.ok else 1.0
    v, acc = scale * v0, scale * a0
    est: dict[str, Estimate] = {"wheel_radius_m": r_est, "gps_latency_s": lat_est}
    low = _phase_mask(t_us, phases, "low")
    steering = _steering_jackknifed(t, u_cmd, v, w, low, model.length_m)
    est.update(steering)
    cruise = _phase_mask(t_us, phases, "cruise")
    at_speed = _steering_jackknifed(t, u_cmd, v, w, cruise, model.length_m)
    for k in ("steer_gain", "steer_tau_s", "actuation_latency_s"):
        est[f"cruise_{k}"] = at_speed[k]
    latency = est["actuation_latency_s"].value if est["actuation_latency_s"].ok else 0.0
    drive = _phase_mask(t_us, phases, "drive")
    idx = np.clip(np.searchsorted(t, t - latency, side="right") - 1, 0, t.size - 1)
    acting = tau_cmd[idx]                          # the torque the ESC held then, about (zero-order hold)
    jumps = np.abs(np.diff(acting, prepend=acting[0])) > 0.02 * model.drive_torque_limit_n_m
    near = np.zeros(t.size, bool)
    for tj in t[jumps]:
        near |= np.abs(t - tj) <= TORQUE_EDGE_S
    psi = np.arctan(w * model.length_m / np.maximum(v, 0.1))
    use = drive & ~near & (np.abs(psi) < 0.05)
    radius_m = r_est.value if r_est.ok else r0
    # the ESC's own latency (no servo frame): profiled with the dead band, up to the steering's and more
    lags = np.arange(0.0, latency + DRIVE_LATENCY_ABOVE_S + 1e-9, DRIVE_LATENCY_STEP_S)
    est.update(_jackknifed(lambda m: fit.fit_drive(t, tau_cmd, v, acc, radius_m, model.drive_torque_limit_n_m,
                                                   latencies_s=lags, use=m, min_speed_mps=DRIVE_MIN_SPEED_MPS),
                           use))
    if r_est.ok:
        # every speed is scaled by the radius found: its uncertainty is theirs too (the gain and
        # trim and the resistance go as 1 / r, the mass and the viscous resistance as 1 / r^2)
        rel = 0.5 * (r_est.high - r_est.low) / r_est.value
        for key, power in (("steer_gain", 1), ("steer_trim_rad", 1), ("cruise_steer_gain", 1),
                           ("effective_mass_kg", 2), ("rolling_resistance_n", 1), ("viscous_resistance_n_per_mps", 2)):
            est[key] = _widened(est[key], power * rel)
    if est["steer_trim_rad"].ok and np.any(low):
        # the gyro's bias, found at rest, is uncertain too: a yaw rate error of db reads as a
        # steering angle of db L / v at the low speed
        v_low = float(np.mean(v[low][v[low] > 0.5])) if np.any(v[low] > 0.5) else LOW_SPEED_MPS
        trim = est["steer_trim_rad"]
        extra = 1.96 * bias_se * model.length_m / v_low
        est["steer_trim_rad"] = dataclasses.replace(trim, low=trim.value - math.hypot(trim.value - trim.low, extra),
                                                    high=trim.value + math.hypot(trim.high - trim.value, extra))
    derived: dict[str, float | None] = {"gyro_bias_radps": bias, "gyro_bias_se_radps": bias_se}
    lo, hi = est["steer_tau_s"], est["cruise_steer_tau_s"]
    dl, dh = est["actuation_latency_s"], est["cruise_actuation_latency_s"]
    if lo.ok and hi.ok and dl.ok and dh.ok:
        derived["yaw_lag_at_speed_s"] = (hi.value + dh.value) - (lo.value + dl.value)
    gl, gh = est["steer_gain"], est["cruise_steer_gain"]
    if gl.ok and gh.ok:
        derived["understeer"] = 1.0 - gh.value / gl.value
    spent = {}
    for i, (p, s0) in enumerate(phases):
        end = phases[i + 1][1] if i + 1 < len(phases) else t_us[-1]
        spent[p] = spent.get(p, 0.0) + (end - s0) * 1e-6
    return Findings({k: est.get(k, refused.get(k)) for k in KEYS}, derived, spent)


# -- what the robot is told -------------------------------------------------------------------

# How wide an interval may be for its value to be written (half its width), and the values
# believable beside the configured ones: a value outside is refused as implausible.
ACCEPT: dict[str, tuple[float, float, float, str]] = {
    # key: (largest half-width, lowest, highest, "abs" | "rel": the half-width's and bounds' kind)
    "wheel_radius_m": (0.01, 0.8, 1.25, "rel"),
    "gps_latency_s": (0.03, 0.0, 0.5, "abs"),
    "steer_gain": (0.05, 0.5, 2.0, "abs"),
    "steer_trim_rad": (0.01, -0.2, 0.2, "abs"),
    "steer_tau_s": (0.3, 0.02, 2.0, "rel"),
    "actuation_latency_s": (0.02, 0.0, 0.5, "abs"),
    "effective_mass_kg": (0.1, 0.3, 3.0, "rel"),
    "rolling_resistance_n": (0.25, 0.0, 10.0, "rel"),
    "viscous_resistance_n_per_mps": (2.0, 0.0, 50.0, "abs"),
    "drive_deadband": (0.01, 0.0, 0.3, "abs"),
}
# what the bounds of a "rel" key are relative to: the configured value
CONFIGURED = {"wheel_radius_m": "wheel_radius_m", "effective_mass_kg": "mass_kg",
              "rolling_resistance_n": "rolling_resistance_n", "steer_tau_s": "steer_tau_s"}


def acceptable(key: str, e: Estimate, configured: float | None = None) -> str | None:
    """Why ``e`` is not to be written (None: it is)."""
    if not e.ok:
        return e.refused
    half, lo, hi, kind = ACCEPT[key]
    width = 0.5 * (e.high - e.low)
    scale = abs(e.value) if kind == "rel" else 1.0
    if key == "rolling_resistance_n":
        half_abs = max(half * abs(e.value), 2.0)
    else:
        half_abs = half * scale
    if width > half_abs:
        return f"interval +-{width:.4g} wider than +-{half_abs:.4g}"
    if kind == "rel" and configured is not None:
        lo, hi = lo * configured, hi * configured
    if not lo <= e.value <= hi:
        return f"{e.value:.4g} implausible (outside {lo:.4g}..{hi:.4g})"
    return None


def fragment(findings: Findings, vehicle: Any, steering: Any, drive: Any) -> tuple[dict[str, Any], dict[str, str]]:
    """The configuration tables the findings give (``[vehicle]``, ``[calibration]``,
    ``[estimator]``), from the robot's ``[vehicle]`` table and its steering and drive channel
    calibrations; and, per parameter, "written" or why not."""
    est = findings.estimates
    verdict: dict[str, str] = {}
    tables: dict[str, Any] = {}

    def take(key: str, source: str | None = None) -> Estimate | None:
        e = est[source or key]
        why = acceptable(key, e, getattr(vehicle, CONFIGURED[key]) if key in CONFIGURED else None)
        verdict[source or key] = "written" if why is None else why
        return e if why is None else None

    veh: dict[str, float] = {}
    if (e := take("wheel_radius_m")) is not None:
        veh["wheel_radius_m"] = e.value
    if (e := take("effective_mass_kg")) is not None:
        veh["mass_kg"] = e.value
    if (e := take("rolling_resistance_n")) is not None:
        veh["rolling_resistance_n"] = e.value
        c = est["viscous_resistance_n_per_mps"]
        if c.ok:
            if (c := take("viscous_resistance_n_per_mps")) is not None:
                veh["viscous_resistance_n_per_mps"] = max(c.value, 0.0)
        else:                                      # F holds the whole resistance at the speeds driven
            veh["viscous_resistance_n_per_mps"] = 0.0
            verdict["viscous_resistance_n_per_mps"] = f"{c.refused}; 0 written (the rolling resistance holds it)"
    # the servo and the latency as the laws meet them: at cruise where the drive found them, else low
    for key in ("steer_tau_s", "actuation_latency_s"):
        e = take(key, f"cruise_{key}")
        if e is None:
            e = take(key)
        else:
            verdict[key] = "measured again at cruise: the cruise value written"
        if e is not None:
            veh[key] = e.value
    if veh:
        tables["vehicle"] = veh
    cal: dict[str, Any] = {}
    g, trim = take("steer_gain"), take("steer_trim_rad")
    if g is not None and trim is not None:
        cal["steering"] = {**_channel(steering), **_steering_channel(steering, g.value, trim.value,
                                                                     vehicle.steer_limit_rad)}
    elif g is not None or trim is not None:
        verdict["steer_gain" if g is not None else "steer_trim_rad"] = "not written: the steering needs both gain and trim"
    if (b := take("drive_deadband")) is not None:
        span = drive.max_us - drive.centre_us - drive.dead_band_us
        cal["drive"] = {**_channel(drive), "dead_band_us": round(drive.dead_band_us + b.value * span, 2)}
    if cal:
        tables["calibration"] = cal
    if (e := take("gps_latency_s")) is not None:
        tables["estimator"] = {"gps_latency_s": e.value}
    verdict.setdefault("cruise_steer_gain", "reported (the laws' steering gain is the low-speed one)")
    return tables, verdict


def _channel(ch: Any) -> dict[str, Any]:
    """A channel calibration as its table (no rate limit: the default, none)."""
    return {k: v for k, v in dataclasses.asdict(ch).items() if not (k == "rate_limit_us_per_s" and math.isinf(v))}


def _steering_channel(ch: Any, gain: float, trim_rad: float, limit_rad: float) -> dict[str, float]:
    """The steering channel that makes the wheels turn as commanded: the servo turns ``gain``
    times the angle its pulse was mapped for, plus ``trim_rad``; the new centre is the pulse
    that gives straight wheels, the end points the old ones' spans over the gain."""
    up, down = ch.max_us - ch.centre_us, ch.centre_us - ch.min_us
    straight = -trim_rad / gain / limit_rad                    # the old map's normalised command for 0
    centre = ch.centre_us + ch.direction * straight * (up if straight * ch.direction > 0 else down)
    return {"centre_us": round(centre, 2), "max_us": round(centre + up / gain, 2),
            "min_us": round(centre - down / gain, 2)}


def toml_text(tables: dict[str, Any], header: str) -> str:
    """The tables as TOML (numbers only, one level of sub-tables): what the robot loads."""
    lines = [f"# {line}" for line in header.splitlines()]

    def emit(name: str, table: dict[str, Any]) -> None:
        plain = {k: v for k, v in table.items() if not isinstance(v, dict)}
        if plain:
            lines.extend(["", f"[{name}]"])
            lines.extend(f"{k} = {v if isinstance(v, int) else float(v)!r}" for k, v in plain.items())
        for k, v in table.items():
            if isinstance(v, dict):
                emit(f"{name}.{k}", v)
    for name, table in tables.items():
        emit(name, table)
    return "\n".join(lines) + "\n"


def write_results(fragment_path: str | Path, tables: dict[str, Any], report: dict[str, Any], record: Record,
                  header: str) -> dict[str, str]:
    """The fragment (when anything passed), the report and the record, each crash-safely; the
    paths written."""
    path = Path(fragment_path)
    report_path = path.with_name(path.stem + "-report.json")
    record_path = path.with_name(path.stem + "-record.npz")
    out = {"fragment": str(path)} if tables else {}
    out.update(report=str(report_path), record=str(record_path))
    report["files"] = out
    if tables:
        write_atomic(path, toml_text(tables, header))
    buf = io.BytesIO()
    np.savez_compressed(buf, **record.arrays())
    write_atomic(record_path, buf.getvalue())
    write_atomic(report_path, json.dumps(report, indent=1, default=_plain) + "\n")
    return out


def _plain(value: Any) -> Any:
    if isinstance(value, (np.floating, np.integer)):
        return value.item()
    if isinstance(value, float) and not math.isfinite(value):
        return None
    raise TypeError(f"not JSON: {value!r}")
