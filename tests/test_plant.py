"""The plant: steady circle with the exact feed-forward, RK4 order, limits, friction."""

import math

import pytest

from firmware_py.hil.world import plant as pl


def steady_circle_torque(speed_mps: float, steer_rad: float, p: pl.PlantParams) -> float:
    """Drive torque that holds (v, phi) constant, from (75): v' = 0."""
    d = 0.5 * p.length_m
    friction = (p.friction_rear_n + p.friction_front_n * math.cos(steer_rad)
                + p.friction_lateral_n * abs(math.sin(steer_rad)))
    return p.wheel_radius_m * (friction - p.mass_kg * d * (speed_mps * math.tan(steer_rad) / p.length_m) ** 2)


P = pl.PlantParams()
L, D = P.length_m, P.length_m / 2
PHI_FD = math.atan(L / 56.0)
V_FD = 5.0 - (5.0 / 60.0) * 4.0


def test_thesis_feed_forward_numbers():
    assert V_FD == pytest.approx(4.6667, abs=1e-4)
    assert PHI_FD == pytest.approx(0.01412, abs=1e-5)
    assert steady_circle_torque(V_FD, PHI_FD, P) == pytest.approx(4.344, abs=5e-4)


def test_steady_circle_holds_with_the_exact_feed_forward():
    tau = steady_circle_torque(V_FD, PHI_FD, P)
    s = (0.0, 0.0, 0.0, V_FD, PHI_FD)
    for _ in range(3000):           # 60 s at 50 Hz, 1 ms RK4
        s = pl.integrate(s, tau, PHI_FD, P, 0.001, 20)
    assert s[3] == pytest.approx(V_FD, abs=1e-9)
    assert s[4] == pytest.approx(PHI_FD, abs=1e-12)
    # rear axle on the 56 m circle whose centre is 56 m left of the start
    bx, by = s[0] - D * math.cos(s[2]), s[1] - D * math.sin(s[2])
    assert math.hypot(bx - (-D), by - 56.0) == pytest.approx(56.0, abs=1e-6)
    assert pl.yaw_rate(s, P) == pytest.approx(V_FD / 56.0, rel=1e-9)


def test_integrate_agrees_with_derivative():
    s = (1.0, 2.0, 0.4, 3.0, 0.2)
    h = 1e-4
    nxt = pl.integrate(s, 10.0, -0.3, P, h, 1)
    der = pl.derivative(s, 10.0, -0.3, P)
    for a, b, dd in zip(nxt, s, der):
        assert (a - b) / h == pytest.approx(dd, rel=1e-3, abs=1e-6)


def test_rk4_is_fourth_order():
    s0 = (0.0, 0.0, 0.0, 1.0, 0.0)
    ref = pl.integrate(s0, 8.0, 0.5, P, 1e-4, 20000)           # 2 s, fine reference
    errs = []
    for h in (0.02, 0.01):
        out = pl.integrate(s0, 8.0, 0.5, P, h, int(round(2.0 / h)))
        errs.append(max(abs(a - b) for a, b in zip(out, ref)))
    assert 10.0 < errs[0] / errs[1] < 22.0                         # ~16 for a 4th-order method


def test_no_side_slip_at_the_rear_axle():
    s = (0.0, 0.0, 0.8, 4.0, 0.3)
    x, y, th, v, _ = s
    dx, dy, dth, _, _ = pl.derivative(s, 0.0, 0.3, P)
    # rear axle velocity = CG velocity + dth x (-d heading)
    rvx, rvy = dx + D * dth * math.sin(th), dy - D * dth * math.cos(th)
    assert -rvx * math.sin(th) + rvy * math.cos(th) == pytest.approx(0.0, abs=1e-12)
    assert rvx * math.cos(th) + rvy * math.sin(th) == pytest.approx(v, abs=1e-12)


def test_steering_stays_inside_its_limit_and_torque_is_clipped():
    s = (0.0, 0.0, 0.0, 2.0, 0.0)
    for _ in range(200):
        s = pl.integrate(s, 5.0, 12.0 * (-1) ** (_ // 50), P, 0.001, 20)
        assert abs(s[4]) <= P.steer_limit_rad + 1e-12
    assert pl.clip_inputs(1e6, -12.0, P) == (P.drive_torque_limit_n_m, -P.steer_limit_rad)


def test_non_finite_input_is_refused():
    for bad in (math.nan, math.inf):
        with pytest.raises(ValueError, match="non-finite"):
            pl.integrate((0, 0, 0, 1, 0), bad, 0.0, P, 0.001, 1)


def test_friction_stops_a_coasting_robot_and_never_pushes_it_backwards():
    s = (0.0, 0.0, 0.0, 1.0, 0.2)
    for _ in range(500):
        s = pl.integrate(s, 0.0, 0.2, P, 0.001, 20)
        assert s[3] >= -1e-9
    assert s[3] == pytest.approx(0.0, abs=1e-3)


def test_right_turns_brake_like_left_turns():
    left = pl.derivative((0, 0, 0, 3.0, 0.3), 0.0, 0.3, P)
    right = pl.derivative((0, 0, 0, 3.0, -0.3), 0.0, -0.3, P)
    assert left[3] == pytest.approx(right[3])
    assert left[2] == pytest.approx(-right[2])


def test_the_thesis_drive_model_gains_d_w_squared_in_turns():
    """(75) as printed: v' = ... + d v^2 tan^2(phi) / L^2. The longitudinal share of the
    front constraint force is missing, so a turning robot without drive or friction speeds
    up by d w^2 (0.003 m/s^2 in the thesis scenario). Kept: it is the model the thesis
    controllers are designed on; documented in the plant and the README."""
    frictionless = pl.PlantParams(friction_rear_n=0.0, friction_front_n=0.0, friction_lateral_n=0.0)
    s = (0.0, 0.0, 0.0, V_FD, PHI_FD)
    w = V_FD * math.tan(PHI_FD) / L
    assert pl.derivative(s, 0.0, PHI_FD, frictionless)[3] == pytest.approx(D * w * w, rel=1e-12)
    assert D * w * w == pytest.approx(0.0027, abs=1e-4)
