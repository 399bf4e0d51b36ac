"""Formation geometry (thesis eqs 24-60) against independent computations."""

import math

import numpy as np
import pytest
from hypothesis import given, settings, strategies as st

from firmware_py.controllers import geometry as g
from firmware_py.kernel.angles import wrap_angle


def error_dynamics(
    e1_m: float, e2_m: float, e3_rad: float, separation_m: float, gamma_rad: float,
    v_l: float, w_l: float, v_f: float, w_f: float, d_m: float,
) -> tuple[float, float, float]:
    """Time derivatives of (e_F1, e_F2, e_F3), eq (60), with L = 2d.

    (59) is written as the notes simplify it:
    e2' = v_L sin e3 + w_L (e1 - d) + w_L L_LF cos(gamma) - w_F (e1 + d).
    """
    de1 = v_l * math.cos(e3_rad) - v_f + w_l * (-separation_m * math.sin(gamma_rad) - e2_m) + w_f * e2_m
    de2 = (v_l * math.sin(e3_rad) + w_l * (e1_m - d_m) + w_l * separation_m * math.cos(gamma_rad)
           - w_f * (e1_m + d_m))
    de3 = w_l - w_f
    return de1, de2, de3


L = 0.790575
D = L / 2

angles = st.floats(-20.0, 20.0, allow_nan=False)


@given(angles)
def test_wrap_angle_range_and_equivalence(a):
    w = wrap_angle(a)
    assert -math.pi < w <= math.pi
    k = (a - w) / (2 * math.pi)
    assert abs(k - round(k)) < 1e-9


def test_wrap_angle_pi_boundary():
    assert wrap_angle(math.pi) == pytest.approx(math.pi)
    assert wrap_angle(-math.pi) == pytest.approx(math.pi)


def test_thesis_separation_and_bearing():
    """Follower CG 4 m to the leader's left with the same heading: 4.0774 m, 78.8199 deg."""
    for heading in (0.0, 1.0, math.pi, -2.5):       # the atan2 erratum bites for half of these
        c, s = math.cos(heading), math.sin(heading)
        xf, yf = 10.0 - 4.0 * s, -3.0 + 4.0 * c
        sep, bearing = g.separation_bearing(10.0, -3.0, heading, xf, yf, heading, D)
        assert sep == pytest.approx(4.0774, abs=5e-5)
        assert math.degrees(bearing) == pytest.approx(78.8199, abs=5e-5)


@settings(max_examples=200)
@given(st.floats(-50, 50), st.floats(-50, 50), angles, st.floats(0.5, 20), st.floats(-3.1, 3.1))
def test_desired_pose_has_desired_separation_and_bearing(xl, yl, thl, sep_d, psi_d):
    xd, yd, thd = g.desired_pose(xl, yl, thl, sep_d, psi_d, D)
    sep, bearing = g.separation_bearing(xl, yl, thl, xd, yd, thd, D)
    assert sep == pytest.approx(sep_d, rel=1e-9, abs=1e-9)
    assert wrap_angle(bearing - psi_d) == pytest.approx(0.0, abs=1e-9)
    err = g.formation_errors(xl, yl, thl, xd, yd, thd, sep_d, psi_d, D)
    assert abs(err.e1_m) < 1e-9 and abs(err.e2_m) < 1e-9 and abs(err.e3_rad) < 1e-12


def random_pose(rng):
    return rng.uniform(-30, 30), rng.uniform(-30, 30), rng.uniform(-math.pi, math.pi)


def test_body_errors_equal_rotated_inertial_errors():
    """(54) is T_R applied to (51), with the desired pose of (46)-(48)."""
    rng = np.random.default_rng(0)
    for _ in range(500):
        xl, yl, thl = random_pose(rng)
        xf, yf, thf = random_pose(rng)
        sep_d, psi_d = rng.uniform(1, 10), rng.uniform(-math.pi, math.pi)
        xd, yd, thd = g.desired_pose(xl, yl, thl, sep_d, psi_d, D)
        c, s = math.cos(thf), math.sin(thf)
        e1 = c * (xd - xf) + s * (yd - yf)
        e2 = -s * (xd - xf) + c * (yd - yf)
        err = g.formation_errors(xl, yl, thl, xf, yf, thf, sep_d, psi_d, D)
        assert err.e1_m == pytest.approx(e1, abs=1e-9)
        assert err.e2_m == pytest.approx(e2, abs=1e-9)
        assert err.e3_rad == pytest.approx(wrap_angle(thl - thf), abs=1e-12)


def flow(x, y, th, v, phi, t):
    """Exact pose after t of the kinematics (30)/(31) at constant v and phi."""
    w = v * math.tan(phi) / L
    bx, by = x - D * math.cos(th), y - D * math.sin(th)       # the rear axle moves on an arc
    th_t = th + w * t
    if abs(w) < 1e-12:
        bx, by = bx + v * t * math.cos(th), by + v * t * math.sin(th)
    else:
        r = v / w
        bx, by = bx + r * (math.sin(th_t) - math.sin(th)), by - r * (math.cos(th_t) - math.cos(th))
    return bx + D * math.cos(th_t), by + D * math.sin(th_t), th_t


def test_flow_matches_kinematics_16():
    x, y, th, v, phi, h = 1.0, 2.0, 0.3, 4.0, 0.2, 1e-6
    w = v * math.tan(phi) / L
    xp, yp, thp = flow(x, y, th, v, phi, h)
    xm, ym, thm = flow(x, y, th, v, phi, -h)
    assert (xp - xm) / (2 * h) == pytest.approx(v * math.cos(th) - D * w * math.sin(th), rel=1e-8)
    assert (yp - ym) / (2 * h) == pytest.approx(v * math.sin(th) + D * w * math.cos(th), rel=1e-8)


def test_error_dynamics_60_matches_finite_differences_of_54():
    """Along random trajectories, (60) equals d/dt of (54) to 1e-6."""
    rng = np.random.default_rng(1)
    h = 1e-5
    worst = 0.0
    for _ in range(2000):
        xl, yl, thl = random_pose(rng)
        vl, phil = rng.uniform(-6, 6), rng.uniform(-0.6, 0.6)
        sep_d, psi_d = rng.uniform(1, 10), rng.uniform(-math.pi, math.pi)
        xd, yd, thd = g.desired_pose(xl, yl, thl, sep_d, psi_d, D)
        # follower near its desired pose (where e3 stays away from the wrap at +-pi)
        xf, yf, thf = xd + rng.uniform(-3, 3), yd + rng.uniform(-3, 3), thd + rng.uniform(-1, 1)
        vf, phif = rng.uniform(-6, 6), rng.uniform(-0.6, 0.6)

        def errors(t):
            lx, ly, lth = flow(xl, yl, thl, vl, phil, t)
            fx, fy, fth = flow(xf, yf, thf, vf, phif, t)
            return g.formation_errors(lx, ly, lth, fx, fy, fth, sep_d, psi_d, D)

        e0, ep, em = errors(0.0), errors(h), errors(-h)
        fd = [(ep.e1_m - em.e1_m) / (2 * h), (ep.e2_m - em.e2_m) / (2 * h), (ep.e3_rad - em.e3_rad) / (2 * h)]
        wl, wf = vl * math.tan(phil) / L, vf * math.tan(phif) / L
        an = error_dynamics(e0.e1_m, e0.e2_m, e0.e3_rad, e0.separation_m, e0.gamma_rad, vl, wl, vf, wf, D)
        worst = max(worst, max(abs(a - b) for a, b in zip(an, fd)))
    assert worst < 1e-6


def test_front_point_velocity_is_the_derivative_of_the_desired_front_point():
    rng = np.random.default_rng(2)
    h = 1e-6
    for _ in range(200):
        xl, yl, thl = random_pose(rng)
        vl, phil = rng.uniform(-6, 6), rng.uniform(-0.6, 0.6)
        sep_d, psi_d = rng.uniform(1, 10), rng.uniform(-math.pi, math.pi)
        p_plus = g.desired_front_point(*flow(xl, yl, thl, vl, phil, h), sep_d, psi_d, D)
        p_minus = g.desired_front_point(*flow(xl, yl, thl, vl, phil, -h), sep_d, psi_d, D)
        vx, vy = g.front_point_velocity(xl, yl, thl, vl, vl * math.tan(phil) / L, sep_d, psi_d, D)
        assert vx == pytest.approx((p_plus[0] - p_minus[0]) / (2 * h), abs=1e-6)
        assert vy == pytest.approx((p_plus[1] - p_minus[1]) / (2 * h), abs=1e-6)


def test_front_point_errors_vanish_at_the_desired_front_point_whatever_the_heading():
    xl, yl, thl = 3.0, 4.0, 0.7
    px, py = g.desired_front_point(xl, yl, thl, 3.6, 2.5, D)
    for thf in (-1.0, 0.0, 0.7, 2.0):
        xf, yf = px - D * math.cos(thf), py - D * math.sin(thf)
        err = g.formation_errors(xl, yl, thl, xf, yf, thf, 3.6, 2.5, D, "front_point")
        assert abs(err.e1_m) < 1e-12 and abs(err.e2_m) < 1e-12
        assert err.separation_m == pytest.approx(3.6)
        assert err.bearing_rad == pytest.approx(2.5)


def test_unknown_formation_is_refused():
    with pytest.raises(ValueError, match="unknown formation"):
        g.formation_errors(0, 0, 0, 1, 1, 0, 4, 1, D, "wedge")


@settings(max_examples=200, deadline=None)
@given(st.floats(-50, 50), st.floats(-50, 50), st.floats(-math.pi, math.pi), st.floats(-50, 50), st.floats(-50, 50),
       st.floats(-math.pi, math.pi), st.floats(0.5, 10.0), st.floats(-math.pi, math.pi), st.floats(0.5, 10.0))
def test_the_leashed_point_is_the_place_or_the_leash_away_on_the_way(xl, yl, thl, xf, yf, thf, sep_d, psi_d, leash):
    d = 0.4
    px, py = g.desired_front_point(xl, yl, thl, sep_d, psi_d, d)
    ax, ay = g.front_point(xf, yf, thf, d)
    sep, psi = g.leashed_setpoint(xl, yl, thl, xf, yf, thf, sep_d, psi_d, d, leash)
    qx, qy = g.desired_front_point(xl, yl, thl, sep, psi, d)
    gap = math.hypot(px - ax, py - ay)
    if gap <= leash:
        assert (sep, psi) == (sep_d, psi_d)
    else:
        assert math.hypot(qx - ax, qy - ay) == pytest.approx(leash, abs=1e-6)
        # on the straight way from the follower to its place
        assert math.hypot(px - qx, py - qy) == pytest.approx(gap - leash, abs=1e-6)


def leader_path(duration_s: float, h: float):
    """A car leading through changing speed and steering (rear axle at v along its heading,
    theta' = v tan(phi) / L), sampled every ``h``: (t, x_CG, y_CG, theta, v, w) rows."""
    bx = by = th = 0.0
    rows = []
    for k in range(int(round(duration_s / h)) + 1):
        t = k * h
        v, phi = 3.0 + math.sin(0.7 * t), 0.25 * math.sin(1.3 * t)
        w = v * math.tan(phi) / L
        rows.append((t, bx + D * math.cos(th), by + D * math.sin(th), th, v, w))
        bx, by, th = bx + h * v * math.cos(th + 0.5 * h * w), by + h * v * math.sin(th + 0.5 * h * w), th + h * w
    return rows


def virtual_cars(rows, sep_d, psi_d, h):
    """The virtual car along ``rows``, its heading carried by ``virtual_heading_step``."""
    out, heading, beta = [], None, None
    for t, x, y, th, v, w in rows:
        args = (x, y, th, v, w, sep_d, psi_d, D)
        if heading is None:
            heading, beta = g.virtual_heading_at_rest(*args)
        else:
            heading, beta = g.virtual_heading_step(heading, beta, *args, h)
        out.append(g.virtual_leader(heading, *args))
    return out


@pytest.mark.parametrize("sep_d, psi_deg", [(3.6056, 146.31), (3.6056, -33.69), (6.0, 180.0), (2.0, 90.0)])
def test_the_virtual_leader_is_a_cars_motion_with_its_front_point_on_the_desired_place(sep_d, psi_deg):
    """Behind, ahead, in line and abreast, along a manoeuvre of changing speed and curvature:
    central differences of the virtual car's rear axle are its speed along its heading (no
    side slip), of its heading its yaw rate, and its front point is the desired one."""
    h, psi = 2e-4, math.radians(psi_deg)
    rows = leader_path(8.0, h)
    cars = virtual_cars(rows, sep_d, psi, h)
    worst_v = worst_w = worst_p = 0.0
    for k in range(2, len(rows) - 1):
        x, y, th, v, _, w = cars[k]
        (xm, ym, thm), (xp, yp, thp) = cars[k - 1][:3], cars[k + 1][:3]
        bxp, byp = g.rear_point(xp, yp, thp, D)
        bxm, bym = g.rear_point(xm, ym, thm, D)
        vx, vy = (bxp - bxm) / (2 * h), (byp - bym) / (2 * h)
        worst_v = max(worst_v, math.hypot(vx - v * math.cos(th), vy - v * math.sin(th)))
        worst_w = max(worst_w, abs(wrap_angle(thp - thm) / (2 * h) - w))
        px, py = g.desired_front_point(*rows[k][1:4], sep_d, psi, D)
        ax, ay = g.front_point(x, y, th, D)
        worst_p = max(worst_p, math.hypot(px - ax, py - ay))
    assert worst_p < 1e-9
    assert worst_v < 2e-3 and worst_w < 5e-3


def test_abreast_the_virtual_leader_is_the_thesis_desired_pose():
    """A follower whose rear axle is on the leader's rear-axle normal: the virtual car's
    heading stays the leader's through the whole manoeuvre, so the definitions agree (to the
    heading integration's error at a 0.2 ms step)."""
    h = 2e-4
    psi = math.atan2(2.0, L)                      # front point L ahead of B_L, 2 m to the left
    rows = leader_path(8.0, h)
    sep = math.hypot(2.0, L)
    cars = virtual_cars(rows, sep, psi, h)
    for row, car in zip(rows[::500], cars[::500]):
        xd, yd, thd = g.desired_pose(*row[1:4], sep, psi, D)
        assert car[0] == pytest.approx(xd, abs=2e-5) and car[1] == pytest.approx(yd, abs=2e-5)
        assert wrap_angle(car[2] - thd) == pytest.approx(0.0, abs=1e-4)


def test_in_a_steady_turn_the_stepped_heading_keeps_the_steady_one():
    """On a circle at the control rate (20 ms), the heading carried from tick to tick stays
    the steady turn's: holding P's direction at either end of the step would lag or lead it
    by w dt / 2 (1.7 mrad here)."""
    v, w, dt, sep_d, psi = 5.0, 5.0 / 30.0, 0.02, 3.6056, math.radians(146.31)
    bx = by = th = 0.0
    heading = beta = None
    for _ in range(500):
        x, y = bx + D * math.cos(th), by + D * math.sin(th)
        args = (x, y, th, v, w, sep_d, psi, D)
        if heading is None:
            heading, beta = g.virtual_heading_at_rest(*args)
        else:
            heading, beta = g.virtual_heading_step(heading, beta, *args, dt)
        steady = g.virtual_heading_at_rest(*args)[0]
        assert abs(wrap_angle(heading - steady)) < 1e-4
        # the exact circle: the rear axle rotates about the centre at w
        r = v / w
        cx, cy = bx - r * math.sin(th), by + r * math.cos(th)
        th += w * dt
        bx, by = cx + r * math.sin(th), cy - r * math.cos(th)
