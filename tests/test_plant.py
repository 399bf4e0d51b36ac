"""The plant: steady circle with the exact feed-forward, RK4 order, limits, friction."""

import dataclasses
import math
import pathlib

import pytest

from firmware_py.hil import scenario
from firmware_py.hil.run import sim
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
    controllers are designed on; documented in the plant and docs/hil-world.md."""
    frictionless = pl.PlantParams(friction_rear_n=0.0, friction_front_n=0.0, friction_lateral_n=0.0)
    s = (0.0, 0.0, 0.0, V_FD, PHI_FD)
    w = V_FD * math.tan(PHI_FD) / L
    assert pl.derivative(s, 0.0, PHI_FD, frictionless)[3] == pytest.approx(D * w * w, rel=1e-12)
    assert D * w * w == pytest.approx(0.0027, abs=1e-4)


# -- the single-track plant with tire slip (CommonRoad st) -------------------------------------

ST = pl.PlantParams(model="single_track")


def test_the_single_track_plant_is_the_librarys_model_driven_through_the_lag_and_the_torque():
    """Our RK4 of the wrapped model against scipy's adaptive integration of the library's own
    vehicle_dynamics_st, its inputs (steering velocity, acceleration) made of ours the same way."""
    import numpy as np
    from scipy.integrate import solve_ivp
    from vehiclemodels.vehicle_dynamics_st import vehicle_dynamics_st
    lib = pl.library_parameters(ST)
    tau, u = 12.0, 0.3
    s0 = pl.start_state(0.0, 0.0, 0.2, 4.0, 0.05, ST)

    def f(_, z):           # the library's state order: x, y, delta, v, psi, psi', beta
        sv = min(1.0, max(-1.0, z[3] / ST.friction_speed_eps_mps))
        inputs = ((u - z[2]) / ST.steer_tau_s,
                  (tau / ST.wheel_radius_m - sv * (ST.friction_rear_n + ST.friction_front_n)) / ST.mass_kg)
        return vehicle_dynamics_st(list(z), inputs, lib)
    z0 = [s0[0], s0[1], s0[4], s0[3], s0[2], s0[5], s0[6]]
    ref = solve_ivp(f, (0.0, 2.0), z0, rtol=1e-10, atol=1e-10).y[:, -1]
    ours = pl.integrate(s0, tau, u, ST, 0.001, 2000)
    assert np.allclose(ours, [ref[0], ref[1], ref[4], ref[3], ref[2], ref[5], ref[6]], atol=1e-7)


def test_reversing_takes_the_librarys_own_kinematic_branch_and_stays_bounded():
    """Below 0.1 m/s ours is the library's kinematic branch, value for value; rolling back at
    0.5 m/s with the wheels turned, the library's dynamic equations alone spin the body up
    without bound, ours reverse along the kinematic yaw rate."""
    from vehiclemodels.vehicle_dynamics_st import vehicle_dynamics_st
    lib = pl.library_parameters(ST)
    x, u = [1.0, 2.0, 0.2, 0.05, 0.3, 0.02, 0.09], (0.4, -1.5)
    assert pl._kinematic_st(x, u, lib) == pytest.approx(vehicle_dynamics_st(x, u, lib), rel=1e-14, abs=1e-15)
    s = pl.start_state(0.0, 0.0, 0.0, -0.5, 0.3, ST)
    hold_back = -ST.wheel_radius_m * (ST.friction_rear_n + ST.friction_front_n)
    back = pl.integrate(s, hold_back, 0.3, ST, 0.001, 3000)
    assert back[3] == pytest.approx(-0.5, abs=0.01)
    assert pl.yaw_rate(back, ST) == pytest.approx(back[3] * math.tan(0.3) / ST.length_m, rel=0.02)
    with pytest.raises((OverflowError, ValueError)):     # the library's dynamic branch in reverse
        z = [0.0, 0.0, 0.3, -0.5, 0.0, s[5], s[6]]
        for _ in range(3000):
            d = vehicle_dynamics_st(z, (0.0, 0.0), lib)
            z = [a + 0.001 * b for a, b in zip(z, d)]
            if not all(math.isfinite(v) for v in z) or abs(z[5]) > 1e6:
                raise OverflowError(f"yaw rate {z[5]:.3g} rad/s")


def test_the_single_track_plant_slips_where_the_thesis_plant_does_not():
    """Slow, it rolls at the kinematic yaw rate and slip angle (its CG's velocity at
    atan(tan(phi) / 2) from the heading); fast on the same steering the rear tires need a slip
    angle of their own and the body slides: at 8 m/s (1.6 g on the linear tires) its slip
    angle is 0.3 rad away from the kinematic one."""
    def settle(v: float) -> tuple:
        s = pl.start_state(0.0, 0.0, 0.0, v, 0.2, ST)
        hold = ST.wheel_radius_m * (ST.friction_rear_n + ST.friction_front_n)      # holds the speed
        return pl.integrate(s, hold, 0.2, ST, 0.001, 3000)
    slow, fast = settle(1.0), settle(8.0)
    kinematic = lambda s: s[3] * math.tan(s[4]) / ST.length_m
    kinematic_slip = math.atan(0.5 * math.tan(0.2))
    assert pl.yaw_rate(slow, ST) == pytest.approx(kinematic(slow), rel=0.02)
    assert pl.slip_angle(slow) == pytest.approx(kinematic_slip, abs=0.01)
    assert kinematic_slip - pl.slip_angle(fast) > 0.25
    assert pl.slip_angle(pl.start_state(0.0, 0.0, 0.0, 8.0, 0.2, pl.PlantParams())) == 0.0


def test_a_plant_model_that_is_not_built_is_refused(tmp_path):
    from firmware_py.hil import scenario
    path = tmp_path / "drift.toml"
    text = (pathlib.Path(__file__).parents[1] / "hil/scenarios/thesis-sec7.toml").read_text()
    path.write_text(text.replace("[plant]\n", '[plant]\nmodel = "single_track_drift"\n', 1))
    with pytest.raises(scenario.ScenarioError, match=r"\[plant\] model: 'single_track_drift' is not supported"):
        scenario.load(path)
    path.write_text(path.read_text().replace("single_track_drift", "bicycle"))
    with pytest.raises(scenario.ScenarioError, match=r"\[plant\] model"):
        scenario.load(path)


def test_compare_runs_each_scenario_on_each_plant_asked_for(tmp_path, capsys):
    """``compare --plant``: the same scenario on the design model and on the single-track
    model with slip, one row each; the two differ (the plants do), both converge to mm."""
    import json

    from firmware_py.tools.cli import main
    text = (pathlib.Path(__file__).parents[1] / "hil/scenarios/lane-change.toml").read_text()
    path = tmp_path / "lane.toml"
    path.write_text(text.replace("duration_s = ", "duration_s = 10.0\n# was ", 1))
    out = tmp_path / "rows.json"
    assert main(["compare", str(path), "--plant", "thesis", "--plant", "single_track", "--controller", "sdre",
                 "--json", str(out)]) == 0
    rows = json.loads(out.read_text())["records"]
    assert [r["scenario"].rsplit(" ", 1)[1] for r in rows] == ["(thesis)", "(single_track)"]
    sep = [r["separation_error_rms_last_quarter_m"] for r in rows]
    assert sep[0] != sep[1] and max(sep) < 0.02
    assert "(single_track)" in capsys.readouterr().out
    assert main(["compare", str(path), "--plant", "bicycle"]) == 2


def test_compare_marks_only_the_followers_a_controller_has_no_law_for(tmp_path, capsys):
    """figure8-behind with sdre: its front_point follower is n/a (backstepping_nn's own
    definition), its virtual_leader follower runs and is scored."""
    import json

    from firmware_py.tools.cli import main
    text = (pathlib.Path(__file__).parents[1] / "hil/scenarios/figure8-behind.toml").read_text()
    path = tmp_path / "behind.toml"
    path.write_text(text.replace("duration_s = ", "duration_s = 10.0\n# was ", 1))
    out = tmp_path / "rows.json"
    assert main(["compare", str(path), "--controller", "sdre", "--json", str(out)]) == 0
    rows = [r for r in json.loads(out.read_text())["records"] if "refused" not in r]
    assert [r["name"] for r in rows] == ["virtual_left"] and rows[0]["controller"] == "sdre"
    table = capsys.readouterr()
    assert "| front_point_right | front_point | n/a |" in table.out and "front_point_right, sdre: n/a" in table.err


def test_a_plant_that_spins_out_stops_the_run_and_says_why():
    """On the single-track plant lyapunov_nn's start-up command spins three-followers' f3 out
    (its tires saturate at 11 m/s and 0.3 rad): the run stops at the spin, naming the robot,
    instead of integrating a plant whose yaw rate no robot can have."""
    sc = scenario.load(pathlib.Path(__file__).parents[1] / "hil/scenarios/three-followers.toml")
    sc = dataclasses.replace(sc.with_controller("lyapunov_nn"), duration_s=5.0,
                             plant=dataclasses.replace(sc.plant, model="single_track"))
    out = sim.run(sc)
    assert out.aborted is not None and out.aborted["robot"] == "f3"
    assert "yaw rate" in out.aborted["reason"] and out.aborted["t_s"] < 1.0
    from firmware_py.hil.run import results
    assert results.compare_cell(out.result["followers"][0], out.result.get("aborted")).startswith("lost (f3 ran away")
