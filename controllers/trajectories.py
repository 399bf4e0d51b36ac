"""The leader's trajectories: a virtual reference robot driving a path at a speed profile.

The reference point is the rear axle (it moves along the heading, so a path's curvature
kappa gives the yaw rate w = v kappa and the steering angle atan(L kappa) directly). A
circle of radius 60 m is therefore the rear axle's circle, which is what makes the
thesis's numbers come out: v_FD = 4.6667 m/s and phi_FD = atan(L/56) for the follower on
the concentric 56 m circle.

Paths (``kind``):

* ``circle``: radius R, ``turn`` left (counter-clockwise) or right.
* ``line``: straight along the start heading.
* ``figure8``: two tangent circles of lobe radius R, the ``turn`` lobe first; the curvature
  steps from +1/R to -1/R where the lobes meet.
* ``lane_change``: y = A sin(2 pi x / (v T)) in the start frame (sinusoidal lateral motion
  of amplitude A and period T at speed v), driven at constant speed along its arc length.
* ``waypoints``: straight legs from the start through the given points, the corners rounded
  by arcs of radius R; the reference slows at ``stop_decel_mps2`` to stop at the last point.

Every path is exact in closed form (arcs and lines) or, for the sinusoid, through a table
of its arc length over one wavelength.
"""

from __future__ import annotations

import bisect
import math
from dataclasses import dataclass
from typing import ClassVar, Literal, Protocol, Sequence

import numpy as np

from firmware_py.kernel.angles import wrap_angle
from firmware_py.kernel.tables import Rule, positive, ranged

TRAJECTORIES: tuple[str, ...] = ("circle", "line", "figure8", "lane_change", "waypoints")


@dataclass(frozen=True, slots=True)
class ReferenceState:
    """The virtual reference robot at one instant (its rear axle)."""

    x_m: float
    y_m: float
    heading_rad: float
    speed_mps: float
    accel_mps2: float
    curvature_1pm: float
    curvature_ahead_1pm: float   # the curvature ``preview_s`` ahead (steering-lag preview)


class Path(Protocol):
    length_m: float      # math.inf for an unbounded path
    periodic: bool

    def pose_at(self, s_m: float) -> tuple[float, float, float, float]:
        """(x, y, heading, curvature) at arc length s."""
        ...


@dataclass(frozen=True)
class _Segment:
    s0: float
    length: float
    x0: float
    y0: float
    th0: float
    kappa: float

    def pose(self, sigma: float) -> tuple[float, float, float, float]:
        th = self.th0 + self.kappa * sigma
        if self.kappa == 0.0:
            return (self.x0 + sigma * math.cos(self.th0), self.y0 + sigma * math.sin(self.th0),
                    self.th0, 0.0)
        inv = 1.0 / self.kappa
        return (self.x0 + (math.sin(th) - math.sin(self.th0)) * inv,
                self.y0 - (math.cos(th) - math.cos(self.th0)) * inv, wrap_angle(th), self.kappa)


class SegmentPath:
    """Lines and arcs joined with continuous position and heading."""

    def __init__(self, x0: float, y0: float, th0: float, pieces: Sequence[tuple[float, float]],
                 periodic: bool = False) -> None:
        """``pieces``: (length_m, curvature_1pm) in order; the last may be infinitely long."""
        if not pieces:
            raise ValueError("a path needs at least one segment")
        segments: list[_Segment] = []
        s, x, y, th = 0.0, x0, y0, th0
        for length, kappa in pieces:
            if not length > 0.0:
                raise ValueError(f"segment length must be positive, got {length}")
            seg = _Segment(s, length, x, y, th, kappa)
            segments.append(seg)
            if math.isinf(length):
                break
            x, y, th, _ = seg.pose(length)
            s += length
        self._segments = segments
        self._starts = [seg.s0 for seg in segments]
        self.length_m = segments[-1].s0 + segments[-1].length
        self.periodic = periodic
        if periodic and math.isinf(self.length_m):
            raise ValueError("a periodic path must have a finite length")

    def pose_at(self, s_m: float) -> tuple[float, float, float, float]:
        if self.periodic:
            s_m = math.fmod(s_m, self.length_m)
            if s_m < 0.0:
                s_m += self.length_m
        s_m = min(max(s_m, 0.0), self.length_m)
        i = bisect.bisect_right(self._starts, s_m) - 1
        seg = self._segments[max(i, 0)]
        return seg.pose(s_m - seg.s0)


class SinePath:
    """y = A sin(k x) in the frame of the start pose, parameterised by arc length."""

    def __init__(self, x0: float, y0: float, th0: float, amplitude_m: float, wavelength_m: float,
                 samples: int = 4096) -> None:
        if not wavelength_m > 0.0:
            raise ValueError(f"lane_change wavelength must be positive, got {wavelength_m}")
        self.x0, self.y0, self.th0 = x0, y0, th0
        self.a = amplitude_m
        self.k = 2.0 * math.pi / wavelength_m
        self.wavelength = wavelength_m
        # arc length over one wavelength, Simpson-accurate on a fine grid
        xs = np.linspace(0.0, wavelength_m, 2 * samples + 1)
        ds_dx = np.sqrt(1.0 + (self.a * self.k * np.cos(self.k * xs)) ** 2)
        seg = (ds_dx[:-2:2] + 4.0 * ds_dx[1:-1:2] + ds_dx[2::2]) * (xs[2] - xs[0]) / 6.0
        self._x = xs[::2]
        self._s = np.concatenate(([0.0], np.cumsum(seg)))
        self.period_s = float(self._s[-1])
        self.length_m = math.inf
        self.periodic = False

    def _x_of_s(self, s_m: float) -> float:
        # the pose is evaluated exactly at this x; only the progress along the path carries
        # the table's interpolation error (about 1e-5 m at 4096 samples per wavelength)
        n, rem = divmod(s_m, self.period_s)
        return n * self.wavelength + float(np.interp(rem, self._s, self._x))

    def pose_at(self, s_m: float) -> tuple[float, float, float, float]:
        s_m = max(s_m, 0.0)
        xl = self._x_of_s(s_m)
        ak = self.a * self.k
        yl = self.a * math.sin(self.k * xl)
        dy = ak * math.cos(self.k * xl)
        ddy = -ak * self.k * math.sin(self.k * xl)
        kappa = ddy / (1.0 + dy * dy) ** 1.5
        c, s = math.cos(self.th0), math.sin(self.th0)
        return (self.x0 + c * xl - s * yl, self.y0 + s * xl + c * yl,
                wrap_angle(self.th0 + math.atan(dy)), kappa)


def waypoint_pieces(x0: float, y0: float, points: Sequence[Sequence[float]], radius_m: float,
                    ) -> tuple[float, list[tuple[float, float]], list[float]]:
    """(start heading, pieces, marks) of straight legs through ``points`` with rounded corners;
    ``marks[i]``: the arc length at which the path passes point i (the middle of its corner;
    the last point: the path's end)."""
    pts = [(float(x0), float(y0))] + [(float(p[0]), float(p[1])) for p in points]
    legs = []
    for (ax, ay), (bx, by) in zip(pts[:-1], pts[1:]):
        length = math.hypot(bx - ax, by - ay)
        if length < 1e-6:
            raise ValueError(f"waypoints ({ax}, {ay}) and ({bx}, {by}) coincide")
        legs.append((length, math.atan2(by - ay, bx - ax)))
    turns = [wrap_angle(b[1] - a[1]) for a, b in zip(legs[:-1], legs[1:])]
    cut = [radius_m * math.tan(abs(t) / 2.0) for t in turns]   # straight taken by each corner
    pieces: list[tuple[float, float]] = []
    marks: list[float] = []
    s_m = 0.0
    for i, (length, _) in enumerate(legs):
        before = cut[i - 1] if i > 0 else 0.0
        after = cut[i] if i < len(turns) else 0.0
        straight = length - before - after
        if straight < -1e-9:
            raise ValueError(
                f"waypoint {i + 1}: rounding its corners with radius {radius_m} m needs "
                f"{before + after:.2f} m of leg but the leg is {length:.2f} m; space the points "
                f"or lower radius_m")
        if straight > 1e-9:
            pieces.append((straight, 0.0))
            s_m += straight
        arc = radius_m * abs(turns[i]) if i < len(turns) else 0.0
        if arc > 1e-12:
            pieces.append((arc, math.copysign(1.0 / radius_m, turns[i])))
        marks.append(s_m + 0.5 * arc)
        s_m += arc
    return legs[0][1], pieces, marks


@dataclass(frozen=True)
class SpeedProfile:
    """Constant speed; on a finite open path, a constant deceleration to stop at its end."""

    speed_mps: float
    stop_at_m: float = math.inf
    stop_decel_mps2: float = 0.5

    def at(self, t_s: float) -> tuple[float, float, float]:
        """(s, v, a) at time t."""
        v, a_dec = self.speed_mps, self.stop_decel_mps2
        if math.isinf(self.stop_at_m):
            return v * t_s, v, 0.0
        d_brake = v * v / (2.0 * a_dec)
        t_brake = max(self.stop_at_m - d_brake, 0.0) / v
        if t_s <= t_brake:
            return v * t_s, v, 0.0
        tau = t_s - t_brake
        v_now = v - a_dec * tau
        if v_now <= 0.0:
            return self.stop_at_m, 0.0, 0.0
        return v * t_brake + v * tau - 0.5 * a_dec * tau * tau, v_now, -a_dec


@dataclass(frozen=True)
class Trajectory:
    path: Path
    profile: SpeedProfile

    def reference(self, t_s: float, preview_s: float = 0.0) -> ReferenceState:
        s, v, a = self.profile.at(t_s)
        x, y, th, kappa = self.path.pose_at(s)
        ahead = kappa if preview_s <= 0.0 else self.path.pose_at(self.profile.at(t_s + preview_s)[0])[3]
        return ReferenceState(x, y, th, v, a, kappa, ahead)


def build(kind: str, x0: float, y0: float, heading_rad: float, speed_mps: float, radius_m: float = 60.0,
          turn: str = "left", amplitude_m: float = 2.0, period_s: float = 20.0,
          waypoints: Sequence[Sequence[float]] = (), stop_decel_mps2: float = 0.5) -> Trajectory:
    """A trajectory starting with the rear axle at (x0, y0) heading ``heading_rad``.

    For ``waypoints`` the start heading is the first leg's direction (``heading_rad`` unused).
    """
    if not speed_mps > 0.0:
        raise ValueError(f"leader speed must be positive, got {speed_mps}")
    if turn not in ("left", "right"):
        raise ValueError(f"turn must be 'left' or 'right', got {turn!r}")
    if kind in ("circle", "figure8", "waypoints") and not radius_m > 0.0:
        raise ValueError(f"radius_m must be positive, got {radius_m}")
    sign = 1.0 if turn == "left" else -1.0
    profile = SpeedProfile(speed_mps)
    if kind == "circle":
        path: Path = SegmentPath(x0, y0, heading_rad, [(2.0 * math.pi * radius_m, sign / radius_m)], periodic=True)
    elif kind == "line":
        path = SegmentPath(x0, y0, heading_rad, [(math.inf, 0.0)])
    elif kind == "figure8":
        lobe = 2.0 * math.pi * radius_m
        path = SegmentPath(x0, y0, heading_rad, [(lobe, sign / radius_m), (lobe, -sign / radius_m)], periodic=True)
    elif kind == "lane_change":
        if not period_s > 0.0:
            raise ValueError(f"lane_change period_s must be positive, got {period_s}")
        path = SinePath(x0, y0, heading_rad, amplitude_m, speed_mps * period_s)
    elif kind == "waypoints":
        if len(waypoints) < 1:
            raise ValueError("trajectory 'waypoints' needs at least one point in waypoints = [[x_m, y_m], ...]")
        th0, pieces, _ = waypoint_pieces(x0, y0, waypoints, radius_m)
        path = SegmentPath(x0, y0, th0, pieces)
        profile = SpeedProfile(speed_mps, path.length_m, stop_decel_mps2)
    else:
        raise ValueError(f"unknown trajectory {kind!r}; expected one of {TRAJECTORIES}")
    return Trajectory(path, profile)


@dataclass(frozen=True)
class StartPose:
    """Where the leader's centre of gravity starts (m, m, rad)."""

    x_m: float = 0.0
    y_m: float = 0.0
    heading_rad: float = 0.0


@dataclass(frozen=True)
class TrajectorySpec:
    """The leader's reference trajectory as a robot's config (``[leader]``) and a scenario
    (``[leader]``) both declare it: one table, one way to build it."""

    trajectory: Literal["circle", "line", "figure8", "lane_change", "waypoints"] = "circle"
    speed_mps: float = positive(5.0, 50.0)
    radius_m: float = positive(60.0, 1e6)
    turn: Literal["left", "right"] = "left"
    start: StartPose = StartPose()
    waypoints: tuple[tuple[float, float], ...] = ()
    amplitude_m: float = ranged(2.0, 0.0, 1e4)
    period_s: float = positive(20.0, 1e6)
    stop_decel_mps2: float = positive(0.5, 50.0)

    RULES: ClassVar[tuple[Rule, ...]] = (
        Rule("waypoints", "trajectory = 'waypoints' needs them: [[x_m, y_m], ...]",
             lambda t: t.trajectory != "waypoints" or bool(t.waypoints)),)

    def build(self, length_m: float) -> Trajectory:
        """The trajectory of the rear axle of a robot ``length_m`` long whose CG starts at
        ``start`` (for ``waypoints``, heading along the first leg)."""
        heading = self.start.heading_rad
        if self.trajectory == "waypoints" and self.waypoints:
            first = self.waypoints[0]
            heading = math.atan2(first[1] - self.start.y_m, first[0] - self.start.x_m)
        d = 0.5 * length_m
        rx, ry = self.start.x_m - d * math.cos(heading), self.start.y_m - d * math.sin(heading)
        return build(self.trajectory, rx, ry, heading, self.speed_mps, self.radius_m, self.turn,
                     self.amplitude_m, self.period_s, self.waypoints, self.stop_decel_mps2)
