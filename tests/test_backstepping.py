"""Section 5 controller: the laws at the formation equilibrium, purity, closed-loop runs."""

import dataclasses
import math
import tomllib
from pathlib import Path

import numpy as np
import pytest

from firmware_py.controllers import backstepping_nn as bnn
from firmware_py.controllers.api import FollowerParams
from firmware_py.controllers.geometry import desired_pose
from firmware_py.controllers.vehicle import VehicleModel
from firmware_py.kernel.messages import FormationSetpoint, LeaderState, VehicleState
from firmware_py.hil import scenario
from firmware_py.hil.run import sim

SCENARIOS = Path(__file__).resolve().parents[1] / "hil" / "scenarios"
MODEL = VehicleModel()
L, D = MODEL.length_m, MODEL.d_m
SETPOINT = FormationSetpoint.from_degrees(math.hypot(4.0, L), math.degrees(math.atan2(4.0, L)))
W_L = 5.0 / 60.0


def on_circle(t_us=0):
    """Leader on its 60 m circle, follower exactly at its desired pose with the feed-forward."""
    phi_l = math.atan(L / 60.0)
    leader = LeaderState(t_us, 0.0, 0.0, 0.3, 5.0, phi_l, W_L)
    xd, yd, thd = desired_pose(0.0, 0.0, 0.3, SETPOINT.separation_m, SETPOINT.bearing_rad, D)
    v_fd, phi_fd = 5.0 - W_L * 4.0, math.atan(L / 56.0)
    follower = VehicleState(t_us, xd, yd, thd, v_fd, phi_fd, v_fd * math.tan(phi_fd) / L)
    return leader, follower


def params(**gains):
    return FollowerParams(MODEL, bnn.Gains(**gains))


def test_corrected_law_gives_the_exact_feed_forward_at_the_equilibrium():
    leader, follower = on_circle()
    v_fd, w_fd, err = bnn.velocity_law(follower, leader, SETPOINT, params())
    assert abs(err.e1_m) < 1e-12 and abs(err.e2_m) < 1e-12 and abs(err.e3_rad) < 1e-12
    assert v_fd == pytest.approx(4.6667, abs=1e-4)
    assert w_fd == pytest.approx(W_L, abs=1e-12)
    assert math.atan(w_fd * L / v_fd) == pytest.approx(0.01412, abs=1e-5)


def test_printed_law_adds_about_one_rad_per_second_at_zero_error():
    leader, follower = on_circle()
    _, w_corrected, _ = bnn.velocity_law(follower, leader, SETPOINT, params())
    _, w_printed, _ = bnn.velocity_law(follower, leader, SETPOINT, params(angular_law="printed"))
    assert w_printed - w_corrected == pytest.approx(W_L * (2 + SETPOINT.separation_m / D), rel=1e-9)
    assert 1.0 < w_printed - w_corrected < 1.1


def test_front_point_law_gives_the_same_feed_forward_when_abreast():
    leader, follower = on_circle()
    p = dataclasses.replace(params(), formation="front_point")
    v_fd, w_fd, _ = bnn.velocity_law(follower, leader, SETPOINT, p)
    assert v_fd == pytest.approx(4.6667, abs=1e-4)
    assert w_fd == pytest.approx(W_L, abs=1e-12)


def test_torque_law_with_the_exact_f_is_the_steady_torque():
    """With e_FD = 0 the torque is r m f_hat_1: it must learn f_1 = friction / m - d v^2 tan^2 / L^2."""
    leader, follower = on_circle()
    p = params()
    mem = bnn.init(p, 0)
    out = bnn.step(follower, leader, SETPOINT, p, mem)
    assert out.internals["e_v_mps"] == pytest.approx(0.0, abs=1e-9)
    assert out.internals["e_phi_rad"] == pytest.approx(0.0, abs=1e-9)
    assert out.command.tau_drive_n_m == pytest.approx(0.0, abs=1e-9)   # W(0) = 0
    # u = phi_FD + tau_s f_hat_2 - (tau_s k4 - 1) e_phi  -> f_hat_2 = 0 gives u = 0 at W = 0
    assert out.command.steer_cmd_rad == pytest.approx(0.0, abs=1e-9)


def test_speed_integral_grows_with_a_standing_speed_error_and_holds_at_the_torque_limit():
    """ki_v > 0: a follower 0.5 m/s slower than its v_FD gets k_Iv e_v dt more of it each tick
    (in m/s^2) in its torque; while the torque is at its limit the integral does not grow."""
    leader, follower = on_circle()
    slow = dataclasses.replace(follower, speed_mps=follower.speed_mps - 0.5)
    p = params(ki_v_per_s=2.0, nn_gain=1e-9)
    mem = bnn.init(p, 0)
    taus = []
    for k in range(5):
        out = bnn.step(dataclasses.replace(slow, t_us=20_000 * k), leader, SETPOINT, p, mem)
        mem = out.memory
        taus.append(out.command.tau_drive_n_m)
    e_v = out.internals["e_v_mps"]
    assert e_v == pytest.approx(0.5, abs=0.02)
    assert mem.integral_v_mps2 == pytest.approx(5 * 2.0 * e_v * 0.02, rel=0.05)
    assert np.all(np.diff(taus) > 0.0)                     # each tick adds r m k_Iv e_v dt
    none = bnn.step(slow, leader, SETPOINT, params(nn_gain=1e-9), bnn.init(params(), 0))
    assert none.memory.integral_v_mps2 == 0.0
    tight = FollowerParams(dataclasses.replace(MODEL, drive_torque_limit_n_m=1.0), p.gains)
    held = bnn.step(slow, leader, SETPOINT, tight, bnn.Memory(mem.basis, mem.w, None, 0.0, 3.0))
    assert held.command.tau_drive_n_m > 1.0 and held.memory.integral_v_mps2 == 3.0   # at the limit: held


def test_step_is_pure_and_deterministic():
    leader, follower = on_circle()
    follower = dataclasses.replace(follower, x_m=follower.x_m + 0.3, speed_mps=4.0)
    p = dataclasses.replace(params(), input_noise_fraction=0.01)
    mem = bnn.init(p, (1, 2))
    noise = np.random.default_rng(0).standard_normal(bnn.N_NOISE_INPUTS)
    a = bnn.step(follower, leader, SETPOINT, p, mem, noise)
    b = bnn.step(follower, leader, SETPOINT, p, mem, noise)
    assert a.command == b.command
    np.testing.assert_array_equal(a.memory.w, b.memory.w)
    assert not np.any(mem.w)                         # the input memory is untouched
    with pytest.raises(ValueError):
        a.memory.w[0, 0] = 1.0                       # and the new one is read-only


def test_non_finite_state_gives_a_non_finite_command_for_the_guard():
    leader, follower = on_circle()
    p = params()
    out = bnn.step(dataclasses.replace(follower, x_m=math.nan), leader, SETPOINT, p, bnn.init(p, 0))
    assert not out.command.is_finite()


def test_gains_are_validated():
    with pytest.raises(ValueError, match="k4"):
        bnn.init(params(k4=3.0), 0)                  # k4 must exceed 1/tau_s = 4
    with pytest.raises(ValueError, match="angular_law"):
        bnn.Gains(angular_law="other").validate()


def run(name, **overrides):
    raw = tomllib.loads((SCENARIOS / name).read_text())
    raw.update(overrides)
    return sim.run(scenario.from_dict(raw, name)).result


def test_thesis_scenario_converges_at_50hz_with_limits():
    """Done-when of the control-core issue: separation RMS <= 1 cm, bearing RMS <= 0.1 deg."""
    res = run("thesis-sec5.toml")
    f = res["followers"][0]
    assert f["separation_error_rms_last_quarter_m"] <= 0.01
    assert f["bearing_error_rms_last_quarter_deg"] <= 0.1
    assert f["converged"] and f["nonfinite_commands"] == 0
    assert f["steer_command_max_abs_rad"] <= 0.6


def test_printed_law_reproduces_the_e_f2_offset():
    """Erratum 4 with the notes' K_wF = 1: e_F2 settles at -7.6 mm; the bracket's offset grows
    as K_wF falls: our K_wF = 0.25 leaves about twice it."""
    raw = tomllib.loads((SCENARIOS / "thesis-sec5-printed.toml").read_text())
    f = raw["followers"][0]
    results = {}
    for k_wf in (1.0, 0.25):
        f["gains"] = {**f.get("gains", {}), "k_wf": k_wf}
        results[k_wf] = sim.run(scenario.from_dict(raw, "printed")).result["followers"][0]["body_error_mean"][1]
    assert results[1.0] == pytest.approx(-0.0076, abs=0.0005)
    assert results[0.25] == pytest.approx(-0.0153, abs=0.001)


def test_normalised_weight_law_works_at_20hz_where_euler_fails():
    base = tomllib.loads((SCENARIOS / "thesis-sec5.toml").read_text())
    results = {}
    for disc in ("normalised", "euler"):
        raw = dict(base, control_rate_hz=20.0)
        raw["followers"] = [dict(base["followers"][0], gains={"nn_discretisation": disc})]
        results[disc] = sim.run(scenario.from_dict(raw)).result["followers"][0]
    assert results["normalised"]["separation_error_rms_last_quarter_m"] < 0.01
    assert results["euler"]["separation_error_rms_last_quarter_m"] > 0.05


@pytest.mark.parametrize("name", ["figure8.toml", "lane-change.toml", "three-followers.toml"])
def test_other_manoeuvres_converge(name):
    res = run(name)
    for f in res["followers"]:
        assert f["separation_error_rms_last_quarter_m"] <= 0.01, f
        assert f["bearing_error_rms_last_quarter_deg"] <= 0.1, f
        assert f["converged"] and f["nonfinite_commands"] == 0
    assert res["min_separation_between_robots_m"] > MODEL.length_m


def test_front_point_and_virtual_leader_remove_the_error_floor_of_a_follower_behind():
    """figure8-behind with its left follower on the thesis's definition shows the floor; the
    virtual car and the front point do not have it."""
    raw = tomllib.loads((SCENARIOS / "figure8-behind.toml").read_text())
    res = {}
    for formation in ("thesis", "virtual_leader"):
        raw["followers"][0]["formation"] = formation
        res[formation] = {f["name"]: f for f in sim.run(scenario.from_dict(raw)).result["followers"]}
    thesis, virtual = res["thesis"]["virtual_left"], res["virtual_leader"]["virtual_left"]
    front = res["virtual_leader"]["front_point_right"]
    assert thesis["separation_error_rms_last_quarter_m"] > 0.005             # the thesis definition's floor
    for f in (virtual, front):
        assert f["separation_error_rms_last_quarter_m"] < 0.3 * thesis["separation_error_rms_last_quarter_m"], f
        assert f["bearing_error_rms_last_quarter_deg"] < 0.1, f
