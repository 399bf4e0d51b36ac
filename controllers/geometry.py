"""Leader-follower formation geometry (thesis section 4, eqs 24-60), as pure functions.

Conventions: positions are of the centre of gravity (CG), which sits at d = L/2 from both
axles, so the rear point B of a robot is its rear axle and the front point A its front axle.
The separation L_LF runs from the rear point of the robot being followed to the front point
of the follower, and the bearing psi_LF is measured from the followed robot's heading.

Errata applied (docs/controllers.md lists every departure from the printed equations): eq (27) uses ``atan2`` and every
angle is wrapped to (-pi, pi].

Two definitions of the desired follower pose are offered:

* ``thesis`` (eqs 46-54): the follower's front point at the desired separation and bearing
  *and* its heading equal to the followed robot's. Exact when the follower is abreast
  (its rear axle on the followed robot's rear-axle normal); otherwise it cannot be held
  while the followed robot's curvature changes (the notes' centimetre error floor).
* ``front_point``: only the follower's front point is placed; its heading is free. The
  body-frame errors are the front-point position error in the follower's frame.
* ``virtual_leader`` (every controller): the follower follows a *virtual car* whose front
  point is the desired front point P and whose rear axle drags behind it as a car's does;
  each law then runs its own thesis design against that car with the setpoint (L, 0), which
  places the follower's front point on the virtual car's, that is on P. See
  ``virtual_leader``.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Literal, get_args

from firmware_py.kernel.angles import wrap_angle

Formation = Literal["thesis", "front_point", "virtual_leader"]
FORMATIONS: tuple[str, ...] = get_args(Formation)


def law_formation(formation: Formation) -> Formation:
    """The definition a law itself runs with: ``virtual_leader`` hands it a virtual car to
    follow with the thesis's definition (``virtual_leader``)."""
    return "thesis" if formation == "virtual_leader" else formation


def rear_point(x_m: float, y_m: float, heading_rad: float, d_m: float) -> tuple[float, float]:
    """Point B: the rear axle, d behind the CG."""
    return x_m - d_m * math.cos(heading_rad), y_m - d_m * math.sin(heading_rad)


def front_point(x_m: float, y_m: float, heading_rad: float, d_m: float) -> tuple[float, float]:
    """Point A: the front axle, d ahead of the CG."""
    return x_m + d_m * math.cos(heading_rad), y_m + d_m * math.sin(heading_rad)


def separation_bearing(
    x_l: float, y_l: float, th_l: float, x_f: float, y_f: float, th_f: float, d_m: float
) -> tuple[float, float]:
    """L_LF and psi_LF, eqs (24)-(27) with atan2 (erratum 1).

    (25)-(26) are the components from the follower's front point A to the leader's rear
    point B; (27) adds pi because the bearing is of A as seen from B.
    """
    llf_x = x_l - x_f - d_m * (math.cos(th_l) + math.cos(th_f))
    llf_y = y_l - y_f - d_m * (math.sin(th_l) + math.sin(th_f))
    separation = math.hypot(llf_x, llf_y)
    bearing = wrap_angle(math.atan2(llf_y, llf_x) - th_l + math.pi)
    return separation, bearing


def desired_pose(
    x_l: float, y_l: float, th_l: float, separation_m: float, bearing_rad: float, d_m: float
) -> tuple[float, float, float]:
    """The thesis's desired follower CG pose (x_FD, y_FD, theta_FD), eqs (46)-(48)."""
    th_fd = th_l
    x_fd = x_l - d_m * math.cos(th_l) + separation_m * math.cos(bearing_rad + th_l) - d_m * math.cos(th_fd)
    y_fd = y_l - d_m * math.sin(th_l) + separation_m * math.sin(bearing_rad + th_l) - d_m * math.sin(th_fd)
    return x_fd, y_fd, th_fd


def desired_front_point(
    x_l: float, y_l: float, th_l: float, separation_m: float, bearing_rad: float, d_m: float
) -> tuple[float, float]:
    """Where the follower's front point A belongs: B + L_LFD (cos, sin)(psi_LFD + theta_L)."""
    bx, by = rear_point(x_l, y_l, th_l, d_m)
    return bx + separation_m * math.cos(bearing_rad + th_l), by + separation_m * math.sin(bearing_rad + th_l)


@dataclass(frozen=True, slots=True)
class FormationErrors:
    """Measured formation geometry and the follower's body-frame errors."""

    separation_m: float      # L_LF
    bearing_rad: float       # psi_LF
    gamma_rad: float         # gamma_F = psi_LF + theta_L - theta_F, eq (38)
    e1_m: float              # e_F1: along the follower's heading
    e2_m: float              # e_F2: to the follower's left
    e3_rad: float            # e_F3 = theta_L - theta_F


def body_errors(
    separation_m: float, bearing_rad: float, desired_separation_m: float, desired_bearing_rad: float,
    e3_rad: float, d_m: float,
) -> tuple[float, float]:
    """e_F1, e_F2 of eq (54) from the measured and desired separation and bearing."""
    c3, s3 = math.cos(e3_rad), math.sin(e3_rad)
    e1 = (desired_separation_m * math.cos(desired_bearing_rad + e3_rad)
          - separation_m * math.cos(bearing_rad + e3_rad) - d_m * c3 + d_m)
    e2 = (desired_separation_m * math.sin(desired_bearing_rad + e3_rad)
          - separation_m * math.sin(bearing_rad + e3_rad) - d_m * s3)
    return e1, e2


def formation_errors(
    x_l: float, y_l: float, th_l: float, x_f: float, y_f: float, th_f: float,
    desired_separation_m: float, desired_bearing_rad: float, d_m: float,
    formation: Formation = "thesis",
) -> FormationErrors:
    """Separation, bearing, gamma_F and the body-frame errors for either formation definition."""
    sep, bearing = separation_bearing(x_l, y_l, th_l, x_f, y_f, th_f, d_m)
    e3 = wrap_angle(th_l - th_f)
    if formation == "thesis":
        e1, e2 = body_errors(sep, bearing, desired_separation_m, desired_bearing_rad, e3, d_m)
    elif formation in ("front_point", "virtual_leader"):
        px, py = desired_front_point(x_l, y_l, th_l, desired_separation_m, desired_bearing_rad, d_m)
        ax, ay = front_point(x_f, y_f, th_f, d_m)
        ex, ey = px - ax, py - ay
        c, s = math.cos(th_f), math.sin(th_f)
        e1, e2 = c * ex + s * ey, -s * ex + c * ey
    else:
        raise ValueError(f"unknown formation {formation!r}; expected one of {FORMATIONS}")
    return FormationErrors(sep, bearing, wrap_angle(bearing + e3), e1, e2, e3)


def front_point_velocity(
    x_l: float, y_l: float, th_l: float, v_l: float, w_l: float,
    separation_m: float, bearing_rad: float, d_m: float,
) -> tuple[float, float]:
    """World-frame velocity of the desired front point, moving rigidly with the followed robot.

    The followed robot's rear point moves at v_L along its heading (no side slip), and the
    desired point is carried around it at the yaw rate w_L.
    """
    ang = bearing_rad + th_l
    return (v_l * math.cos(th_l) - w_l * separation_m * math.sin(ang),
            v_l * math.sin(th_l) + w_l * separation_m * math.cos(ang))


def leashed_setpoint(
    x_l: float, y_l: float, th_l: float, x_f: float, y_f: float, th_f: float,
    separation_m: float, bearing_rad: float, d_m: float, leash_m: float,
) -> tuple[float, float]:
    """The separation and bearing of the point at most ``leash_m`` from the follower's front
    point on the way to its place (``separation_m``, ``bearing_rad``): the place itself when it
    is within the leash. A follower far from its place (after a stop: the followed robot drove
    on) then chases a point it can reach at the laws' gains, as a position controller's leash
    does, instead of an error the laws were not designed for."""
    px, py = desired_front_point(x_l, y_l, th_l, separation_m, bearing_rad, d_m)
    ax, ay = front_point(x_f, y_f, th_f, d_m)
    gap = math.hypot(px - ax, py - ay)
    if gap <= leash_m:
        return separation_m, bearing_rad
    k = leash_m / gap
    qx, qy = ax + k * (px - ax), ay + k * (py - ay)
    bx, by = rear_point(x_l, y_l, th_l, d_m)
    return math.hypot(qx - bx, qy - by), wrap_angle(math.atan2(qy - by, qx - bx) - th_l)


def virtual_heading_at_rest(
    x_l: float, y_l: float, th_l: float, v_l: float, w_l: float,
    separation_m: float, bearing_rad: float, d_m: float,
) -> tuple[float, float]:
    """The virtual car's heading in a steady manoeuvre at the followed robot's v_L, w_L, and
    the direction beta of P' (``virtual_heading_step``'s ``last_beta_rad``). The heading is
    the one at which its rear axle turns at w_L about the same centre, sin(beta - theta) =
    L w_L / |P'|; the followed robot's heading when that has no solution (standing, or P' too
    slow for the turn). Abreast it is theta_L exactly."""
    vx, vy = front_point_velocity(x_l, y_l, th_l, v_l, w_l, separation_m, bearing_rad, d_m)
    speed, beta = math.hypot(vx, vy), math.atan2(vy, vx)
    ratio = 2.0 * d_m * w_l / speed if speed > 1e-6 else math.inf
    if not abs(ratio) < 1.0 or vx * math.cos(th_l) + vy * math.sin(th_l) <= 0.0:
        return th_l, beta
    return wrap_angle(beta - math.asin(ratio)), beta


def virtual_heading_step(
    heading_rad: float, last_beta_rad: float, x_l: float, y_l: float, th_l: float, v_l: float, w_l: float,
    separation_m: float, bearing_rad: float, d_m: float, dt_s: float,
) -> tuple[float, float]:
    """The virtual car's heading ``dt_s`` later, and the direction beta of P' now (the next
    step's ``last_beta_rad``). Its front point moves with P' and its rear axle only along its
    heading, so theta' = (P' . n(theta)) / L = |P'| sin(beta - theta) / L. Over the step beta
    is held at its midpoint (between the last tick's and this one's) and the solution is
    exact: tan((beta - theta)/2) decays as exp(-|P'| dt / L), stable for any step; the
    midpoint keeps a steady turn's lag of the heading behind P' the continuous one (holding
    beta at either end would make it w dt / 2 too small or too large)."""
    vx, vy = front_point_velocity(x_l, y_l, th_l, v_l, w_l, separation_m, bearing_rad, d_m)
    speed = math.hypot(vx, vy)
    beta = math.atan2(vy, vx)
    if speed <= 1e-9 or dt_s <= 0.0:
        return heading_rad, beta
    mid = last_beta_rad + 0.5 * wrap_angle(beta - last_beta_rad)
    delta = wrap_angle(mid - heading_rad)
    delta = 2.0 * math.atan(math.tan(0.5 * delta) * math.exp(-speed * dt_s / (2.0 * d_m)))
    return wrap_angle(mid - delta), beta


def virtual_leader(
    heading_rad: float, x_l: float, y_l: float, th_l: float, v_l: float, w_l: float,
    separation_m: float, bearing_rad: float, d_m: float,
) -> tuple[float, float, float, float, float, float]:
    """The virtual car with heading ``heading_rad`` whose front point is the desired front
    point P: its CG pose (x, y, theta), speed, steering and yaw rate. Its rear axle
    B_V = P - L (cos, sin) theta moves at P' - L theta' n = (P' . t) t, along its heading,
    so it is a car's motion for any formation and manoeuvre (P' rigid with the followed
    robot); following it with the setpoint (L, 0) puts the follower's front point on P."""
    px, py = desired_front_point(x_l, y_l, th_l, separation_m, bearing_rad, d_m)
    vx, vy = front_point_velocity(x_l, y_l, th_l, v_l, w_l, separation_m, bearing_rad, d_m)
    c, s = math.cos(heading_rad), math.sin(heading_rad)
    length = 2.0 * d_m
    speed = vx * c + vy * s
    yaw_rate = (-vx * s + vy * c) / length
    steer = math.atan2(length * yaw_rate, speed) if speed > 0.0 else 0.0
    return px - d_m * c, py - d_m * s, heading_rad, speed, steer, yaw_rate
