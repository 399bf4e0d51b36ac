"""Sections 7 and 8: the SDC factorisation, the Riccati solver and its fallback, closed loops."""

import dataclasses
import math
import tomllib
from pathlib import Path

import numpy as np
import pytest
from scipy.linalg import solve_continuous_are

from firmware_py.controllers import riccati, sdc, sdre, sdre_nn
from firmware_py.controllers.api import FollowerParams
from firmware_py.controllers.geometry import desired_pose
from firmware_py.controllers.vehicle import VehicleModel
from firmware_py.hil import scenario
from firmware_py.hil.run import sim
from firmware_py.kernel.messages import FormationSetpoint, LeaderState, VehicleState


def solve_care(a: np.ndarray, b: np.ndarray, q: np.ndarray, r: np.ndarray, tol: float = 1e-9,
               warm: np.ndarray | None = None) -> "riccati.CareSolution":
    """One CARE, the problem built afresh."""
    return riccati.solve(riccati.CareProblem.of(b, q, r), a, warm, tol)


SCENARIOS = Path(__file__).resolve().parents[1] / "hil" / "scenarios"
Q6 = np.diag([1400.0, 900.0, 900.0, 900.0, 1.0, 1.0])
R = np.diag([1.0, 1.0e4])


def random_case(rng, z0=1.0):
    e = np.array([*rng.uniform(-2, 2, 2), rng.uniform(-1, 1), rng.uniform(-2, 2), rng.uniform(-0.5, 0.5), z0])
    op = sdc.Operating(rng.uniform(0, 6), rng.uniform(-0.3, 0.3), rng.uniform(1, 8), rng.uniform(-3, 3),
                       rng.uniform(0.5, 6), rng.uniform(-0.5, 0.5), rng.uniform(-1, 1), rng.uniform(-1, 1))
    return e, op


@pytest.mark.parametrize("alpha, alpha1", [(1.0, 1.0), (0.0, 0.0), (0.3, 0.6), (1.0, 0.0), (0.0, 1.0)])
@pytest.mark.parametrize("friction", [True, False])
def test_sdc_form_reproduces_the_combined_error_system_113(alpha, alpha1, friction):
    rng = np.random.default_rng(0)
    p = sdc.SdcParams(alpha=alpha, alpha1=alpha1, z0=1.7)
    worst = 0.0
    for _ in range(1000):
        e, op = random_case(rng, z0=1.7)
        u = rng.uniform(-10, 10, 2)
        lhs = sdc.a_matrix(e, op, p, friction) @ e + sdc.b_matrix(p) @ u
        worst = max(worst, float(np.abs(lhs - sdc.error_rates(e, u, op, p, friction)).max()))
    assert worst < 1e-10


def test_a46_as_printed_does_not_reproduce_113():
    rng = np.random.default_rng(1)
    p = sdc.SdcParams(a46_as_printed=True)
    e, op = random_case(rng)
    u = np.zeros(2)
    lhs = sdc.a_matrix(e, op, p) @ e + sdc.b_matrix(p) @ u
    assert np.abs(lhs - sdc.error_rates(e, u, op, p)).max() > 1e-3


def test_removable_singularities_are_smooth_at_zero_errors():
    op = sdc.Operating(5.0, 5 / 60, 4.08, 1.376, 4.667, 0.0141, 0.0, 0.0)
    p = sdc.SdcParams()
    at_zero = sdc.a_matrix(np.array([0.0, 0.0, 0.0, 0.0, 0.0, 1.0]), op, p)
    near = sdc.a_matrix(np.array([0.0, 0.0, 1e-9, 0.0, 1e-9, 1.0]), op, p)
    assert np.all(np.isfinite(at_zero))
    np.testing.assert_allclose(near, at_zero, atol=1e-6)
    assert sdc.sinc(0.0) == 1.0 and sdc.sinc(1e-5) == pytest.approx(math.sin(1e-5) / 1e-5, rel=1e-15)
    assert sdc.cosm1_over(0.0) == 0.0
    assert sdc.cosm1_over(0.3) == pytest.approx((math.cos(0.3) - 1) / 0.3, rel=1e-14)


def test_solver_matches_scipy_cold_and_warm_along_a_sequence():
    rng = np.random.default_rng(2)
    p = sdc.SdcParams()
    b = sdc.b_matrix(p)
    problem = riccati.BiasedProblem.of(b, Q6, R)
    warm, methods = None, set()
    e, op = random_case(rng)
    for _ in range(200):
        e = e + np.r_[rng.normal(0, 0.01, 5), 0.0]          # a slowly varying closed-loop-like path
        a = sdc.a_matrix(e, op, p)
        k, sol = riccati.gain_with_bias(problem, a, warm=warm)
        k_ref = np.linalg.solve(R, b.T @ solve_continuous_are(a, b, Q6, R))
        assert np.abs(k - k_ref).max() <= 1e-8 * np.abs(k_ref).max()
        assert sol.residual <= 1e-9
        warm = sol.s
        methods.add(sol.method)
    assert methods == {"hamiltonian", "newton"}


def test_residual_is_small_and_solution_stabilising():
    rng = np.random.default_rng(3)
    for _ in range(50):
        a = rng.normal(0, 2, (5, 5))
        b = rng.normal(0, 1, (5, 2))
        q = np.diag(rng.uniform(0.1, 10, 5))
        r = np.diag(rng.uniform(0.1, 10, 2))
        sol = solve_care(a, b, q, r)
        res = a.T @ sol.s + sol.s @ a + q - sol.s @ b @ np.linalg.solve(r, b.T) @ sol.s
        assert np.abs(res).max() <= 1e-8 * np.abs(q).max()
        assert np.linalg.eigvals(a - b @ sol.k).real.max() < 0


def test_a_bad_warm_start_falls_back_to_the_hamiltonian_method():
    rng = np.random.default_rng(4)
    a = rng.normal(0, 1, (5, 5)) + 3 * np.eye(5)                # open-loop unstable
    b, q, r = rng.normal(0, 1, (5, 2)), np.eye(5), np.eye(2)
    sol = solve_care(a, b, q, r, warm=np.zeros((5, 5)))   # K = 0 does not stabilise A
    assert sol.method == "hamiltonian"
    np.testing.assert_allclose(sol.s, solve_continuous_are(a, b, q, r), rtol=1e-8, atol=1e-8)


def test_no_stabilising_solution_is_a_typed_error():
    a = np.diag([1.0, -1.0])                                     # the unstable mode is not actuated
    b = np.array([[0.0], [1.0]])
    with pytest.raises(riccati.RiccatiError, match="stabilis"):
        solve_care(a, b, np.eye(2), np.eye(1))
    with pytest.raises(riccati.RiccatiError, match="not finite"):
        solve_care(np.full((2, 2), np.nan), b, np.eye(2), np.eye(1))
    assert issubclass(riccati.RiccatiError, ArithmeticError)


def test_problem_validation():
    with pytest.raises(ValueError, match="positive definite"):
        riccati.CareProblem.of(np.ones((2, 1)), np.eye(2), np.zeros((1, 1)))
    with pytest.raises(ValueError, match="bias"):
        riccati.BiasedProblem.of(np.ones((3, 1)), np.eye(3), np.eye(1))


def test_fallback_keeps_the_last_good_gain_then_stops():
    problem = sdre.care_problem(-1.0, -4.0, tuple(np.diag(Q6)), tuple(np.diag(R)))
    bad = np.full((6, 6), np.nan)
    good_k = np.ones((2, 6))
    held = sdre.riccati_gain(problem, bad, 1_300_000, 1e-9, 0.5, None, good_k, 1_000_000, 0)
    assert held.k is good_k and held.failures == 1
    stopped = sdre.riccati_gain(problem, bad, 1_600_000, 1e-9, 0.5, None, good_k, 1_000_000, 1)
    assert stopped.k is None and stopped.failures == 2


def test_sdre_step_survives_a_non_finite_leader_state():
    from firmware_py.kernel.messages import FormationSetpoint, LeaderState, VehicleState
    params = FollowerParams(VehicleModel(), sdre.Gains())
    mem = sdre.init(params, 0)
    leader = LeaderState(0, 0.0, 0.0, 0.0, 5.0, 0.0132, 0.083)
    own = VehicleState(0, -0.79, 4.0, 0.0, 4.667, 0.0141, 0.083)
    sp = FormationSetpoint.from_degrees(4.0774, 78.8199)
    ok = sdre.step(own, leader, sp, params, mem)
    assert ok.command.is_finite()
    bad = sdre.step(own, dataclasses.replace(leader, t_us=20_000, x_m=math.nan), sp, params, ok.memory)
    assert bad.internals["riccati_failures"] == 1      # the gain fell back; the NaN state makes a
    assert not bad.command.is_finite()                 # NaN command, which the guard replaces


def run(name, **overrides):
    raw = tomllib.loads((SCENARIOS / name).read_text())
    for key, value in overrides.items():
        raw[key] = value
    return sim.run(scenario.from_dict(raw, name)).result


@pytest.mark.parametrize("name", ["thesis-sec7.toml", "thesis-sec8.toml", "thesis-sec8-double-friction.toml"])
def test_sdre_controllers_converge_at_50hz_with_limits(name):
    f = run(name)["followers"][0]
    assert f["separation_error_rms_last_quarter_m"] <= 0.01 and f["bearing_error_rms_last_quarter_deg"] <= 0.1
    assert f["converged"] and f["nonfinite_commands"] == 0
    assert f["steer_command_max_abs_rad"] <= 0.6


def test_extra_control_ablation_is_at_least_5x_worse_under_doubled_friction():
    with_ex = run("thesis-sec8-double-friction.toml")["followers"][0]
    without = run("thesis-sec8-double-friction-no-extra.toml")["followers"][0]
    assert without["separation_error_rms_last_quarter_m"] >= 5 * with_ex["separation_error_rms_last_quarter_m"]
    assert not without["converged"]


def test_the_thesis_learning_law_leaves_the_friction_offset():
    f = run("thesis-sec8-thesis-law.toml")["followers"][0]
    assert f["body_error_mean"][0] == pytest.approx(0.15, abs=0.02)
    assert not f["converged"]


def test_thesis_r_does_not_converge_at_50hz_with_the_steering_limit():
    raw = tomllib.loads((SCENARIOS / "thesis-sec7.toml").read_text())
    raw["duration_s"] = 60.0
    raw["followers"][0]["gains"] = {"r_diag": [1.0, 1.0]}
    f = sim.run(scenario.from_dict(raw)).result["followers"][0]
    assert f["separation_error_rms_last_quarter_m"] > 0.1


@pytest.mark.parametrize("controller", ["sdre", "sdre_nn"])
@pytest.mark.parametrize("name", ["figure8.toml", "lane-change.toml", "three-followers.toml"])
def test_sdre_controllers_converge_on_the_manoeuvres(controller, name):
    sc = scenario.load(SCENARIOS / name).with_controller(controller)
    res = sim.run(sc).result
    for f in res["followers"]:
        assert f["separation_error_rms_last_quarter_m"] <= 0.01, f
        assert f["bearing_error_rms_last_quarter_deg"] <= 0.1, f
        assert f["converged"] and f["nonfinite_commands"] == 0


def test_sdre_nn_networks_learn_the_friction_and_stay_bounded():
    raw = tomllib.loads((SCENARIOS / "thesis-sec8.toml").read_text())
    out = sim.run(scenario.from_dict(raw))
    tr = out.followers[0]
    f1 = tr.array("F_hat_1")
    p = out.scenario.plant
    friction = (p.friction_rear_n + p.friction_front_n * math.cos(0.0141)
                + p.friction_lateral_n * math.sin(0.0141)) / p.mass_kg
    assert f1[-1] == pytest.approx(friction, rel=0.01)
    assert np.all(np.isfinite(tr.array("w1_norm"))) and tr.array("w1_norm").max() < 10.0
    assert tr.array("w2_norm").max() < 10.0


def test_sdre_nn_gains_are_validated():
    with pytest.raises(ValueError, match="q_diag"):
        sdre_nn.Gains(q_diag=(1.0, 2.0)).validate()
    with pytest.raises(ValueError, match="thesis formation"):
        sdre_nn.check(FollowerParams(VehicleModel(), sdre_nn.Gains(), "front_point"))


def test_riccati_benchmark_reports_the_contract_keys_and_matches_scipy(tmp_path):
    from firmware_py.hil.studies import bench
    text = (SCENARIOS / "thesis-sec7.toml").read_text().replace("duration_s = 120.0", "duration_s = 4.0")
    short = tmp_path / "short.toml"
    short.write_text(text)
    out = bench.riccati(short)
    assert {"scipy_us_median", "ours_us_median", "max_rel_gain_error", "ticks"} <= set(out)
    assert out["ticks"] == 200
    assert out["max_rel_gain_error"] <= 1e-8
    assert sum(out["methods"].values()) == 200


@pytest.mark.parametrize("name", ["thesis-sec9.toml"])
def test_corrected_lyapunov_nn_converges_at_50hz_with_limits(name):
    f = run(name)["followers"][0]
    assert f["separation_error_rms_last_quarter_m"] <= 0.01 and f["bearing_error_rms_last_quarter_deg"] <= 0.1
    assert f["converged"] and f["nonfinite_commands"] == 0


def test_lyapunov_nn_as_printed_does_not_keep_the_formation():
    f = run("thesis-sec9-printed.toml")["followers"][0]
    assert f["separation_error_rms_last_quarter_m"] > 0.5 and not f["converged"]
    assert f["nonfinite_commands"] == 0              # the unbounded robust term is clipped, never NaN


@pytest.mark.parametrize("name", ["figure8.toml", "lane-change.toml", "three-followers.toml"])
def test_lyapunov_nn_converges_on_the_manoeuvres(name):
    res = sim.run(scenario.load(SCENARIOS / name).with_controller("lyapunov_nn")).result
    for f in res["followers"]:
        assert f["separation_error_rms_last_quarter_m"] <= 0.01 and f["bearing_error_rms_last_quarter_deg"] <= 0.1, f


def test_lyapunov_nn_gains_are_validated():
    from firmware_py.controllers import lyapunov_nn
    with pytest.raises(ValueError, match="variant"):
        lyapunov_nn.Gains(variant="other").validate()
    with pytest.raises(ValueError, match="k4"):
        lyapunov_nn.Gains(k4=0.0).validate()


# -- integral action ---------------------------------------------------------------------------

SETPOINT = (4.0774, 78.8199)


def circle_with_trim(ki_per_s, trim_rad=0.01, duration_s=30.0):
    """sdre driving the thesis model -- kinematics (16)/(30), drive (75) with the SDRE's own
    nominal friction, steering lag (23) -- on the leader's 60 m circle, from the desired pose,
    with a steering trim: the wheels get u + trim. The mean (e_F1, e_F2, e_F3) of the last
    second and the integrals at the end."""
    model = VehicleModel()
    gains = dataclasses.replace(sdre.Gains(), ki_per_s=ki_per_s)
    params = FollowerParams(model, gains)
    length, d, rm = model.length_m, model.d_m, model.wheel_radius_m * model.mass_kg
    sp = FormationSetpoint.from_degrees(*SETPOINT)
    v_l, phi_l = 5.0, math.atan(length / 60.0)
    w_l = v_l * math.tan(phi_l) / length

    def leader(t_us):
        t = t_us * 1e-6
        th = w_l * t
        return LeaderState(t_us, v_l / w_l * math.sin(th) + d * (math.cos(th) - 1.0),
                           v_l / w_l * (1.0 - math.cos(th)) + d * math.sin(th), th, v_l, phi_l, w_l)

    def rhs(x, tau, u):
        _, _, th, v, phi = x
        w = v * math.tan(phi) / length
        rear_n, front_n = model.axle_resistance_n(v)
        friction = rear_n + front_n * math.cos(phi) + model.lateral_resistance_n * abs(math.sin(phi))
        return np.array((v * math.cos(th) - d * w * math.sin(th), v * math.sin(th) + d * w * math.cos(th), w,
                         tau / rm - friction / model.mass_kg + d * w * w, (u - phi) / model.steer_tau_s))

    xd, yd, thd = desired_pose(0.0, 0.0, 0.0, sp.separation_m, sp.bearing_rad, d)
    v_fd = v_l - w_l * sp.separation_m * math.sin(sp.bearing_rad)
    x = np.array((xd, yd, thd, v_fd, math.atan(w_l * length / v_fd)))
    memory, errors = sdre.init(params, 0), []
    h = 0.005
    for k in range(int(duration_s / 0.02)):
        t_us = 20_000 * k
        own = VehicleState(t_us, *x.tolist(), x[3] * math.tan(x[4]) / length)
        out = sdre.step(own, leader(t_us), sp, params, memory)
        memory = out.memory
        errors.append((out.internals["e1_m"], out.internals["e2_m"], out.internals["e3_rad"]))
        tau = min(max(out.command.tau_drive_n_m, -model.drive_torque_limit_n_m), model.drive_torque_limit_n_m)
        u = min(max(out.command.steer_cmd_rad, -model.steer_limit_rad), model.steer_limit_rad) + trim_rad
        for _ in range(4):                       # RK4, 5 ms, the command held over the tick
            k1 = rhs(x, tau, u)
            k2 = rhs(x + 0.5 * h * k1, tau, u)
            k3 = rhs(x + 0.5 * h * k2, tau, u)
            k4 = rhs(x + h * k3, tau, u)
            x = x + h / 6.0 * (k1 + 2.0 * k2 + 2.0 * k3 + k4)
    return np.mean(errors[-50:], axis=0), memory.integral


def test_the_integral_takes_up_a_steering_trim():
    without, i_without = circle_with_trim((0.0, 0.0))
    with_term, (_, i_u) = circle_with_trim(sdre.Gains().ki_per_s)
    assert abs(without[1]) > 0.02                          # the trim's standing lateral error
    assert i_without == (0.0, 0.0)
    assert np.all(np.abs(with_term[:2]) < 1e-3) and abs(with_term[2]) < 1e-3
    assert i_u == pytest.approx(-0.01, abs=1e-3)           # the integral is the trim's opposite


def far_from_the_formation(t_us, back_m, side_m):
    model = VehicleModel()
    sp = FormationSetpoint.from_degrees(*SETPOINT)
    phi_l = math.atan(model.length_m / 60.0)
    leader = LeaderState(t_us, 0.0, 0.0, 0.3, 5.0, phi_l, 5.0 * math.tan(phi_l) / model.length_m)
    xd, yd, thd = desired_pose(0.0, 0.0, 0.3, sp.separation_m, sp.bearing_rad, model.d_m)
    c, s = math.cos(thd), math.sin(thd)
    own = VehicleState(t_us, xd - back_m * c + side_m * s, yd - back_m * s - side_m * c, thd, 4.667, 0.0141, 0.083)
    return own, leader, sp


def hold_error(model, back_m, side_m, ticks=200):
    params = FollowerParams(model, sdre.Gains())
    memory = sdre.init(params, 0)
    for k in range(ticks):
        out = sdre.step(*far_from_the_formation(20_000 * k, back_m, side_m), params, memory)
        memory = out.memory
    return out, memory


def test_the_integral_does_not_wind_up_while_saturated_and_is_bounded():
    model = VehicleModel()
    out, memory = hold_error(model, 20.0, 3.0)             # 20 m behind, 3 m aside: both commands saturated
    assert out.command.tau_drive_n_m > model.drive_torque_limit_n_m
    assert out.command.steer_cmd_rad > model.steer_limit_rad
    assert memory.integral == (0.0, 0.0)
    # the same error with limits it does not reach: the integrals run to their bounds and stop there
    unlimited = dataclasses.replace(model, drive_torque_limit_n_m=1e6, steer_limit_rad=100.0)
    g = sdre.Gains()
    assert hold_error(unlimited, 20.0, 3.0)[1].integral == (g.i_limit_n_m, g.i_limit_rad)
    assert hold_error(model, -0.3, -0.2, ticks=400)[1].integral == (-g.i_limit_n_m, -g.i_limit_rad)
    assert sdre.init(FollowerParams(model, g), 0).integral == (0.0, 0.0)    # (re)initialised: reset


def test_the_steering_integral_holds_while_standing():
    params = FollowerParams(VehicleModel(), sdre.Gains())

    def steering_integral(speed_mps):
        memory = sdre.init(params, 0)
        for k in range(50):
            own, leader, sp = far_from_the_formation(20_000 * k, 0.3, 0.2)
            memory = sdre.step(dataclasses.replace(own, speed_mps=speed_mps), leader, sp, params, memory).memory
        return memory.integral[1]

    assert steering_integral(0.0) == 0.0 and steering_integral(4.667) != 0.0


@pytest.mark.parametrize("change, match", [({"ki_per_s": (0.5,)}, "ki_per_s"), ({"ki_per_s": (0.5, -1.0)}, "ki_per_s"),
                                           ({"i_limit_n_m": -1.0}, "i_limit_n_m"),
                                           ({"i_limit_rad": math.inf}, "i_limit")])
def test_integral_gains_are_validated(change, match):
    with pytest.raises(ValueError, match=match):
        sdre.Gains(**change).validate()


def test_the_solver_gives_the_same_solution_through_numpys_public_linalg(monkeypatch):
    """The solver calls numpy's LAPACK gufuncs directly (``riccati._gufunc``); a numpy without
    them gets ``numpy.linalg``'s public functions, and the same answers and failures."""
    assert riccati._gufunc is not None                 # the fast path is the one this numpy takes
    rng = np.random.default_rng(11)
    cases = []
    for _ in range(20):
        a = rng.normal(0, 1, (5, 5))
        b, q, r = rng.normal(0, 1, (5, 2)), np.eye(5), np.eye(2)
        cases.append((a, b, q, r, solve_care(a, b, q, r), solve_care(a, b, q, r, warm=np.zeros((5, 5)))))
    monkeypatch.setattr(riccati, "_gufunc", None)
    for a, b, q, r, cold, warm in cases:
        np.testing.assert_allclose(solve_care(a, b, q, r).s, cold.s, rtol=1e-10, atol=1e-10)
        np.testing.assert_allclose(solve_care(a, b, q, r, warm=np.zeros((5, 5))).s, warm.s, rtol=1e-10, atol=1e-10)
    with pytest.raises(riccati.RiccatiError, match="stabilis"):
        solve_care(np.diag([1.0, -1.0]), np.array([[0.0], [1.0]]), np.eye(2), np.eye(1))
