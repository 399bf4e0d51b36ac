"""The constrained MPC follower (controllers/mpc.py): its constraints hold, a warm start gives
the cold solve's plan, the fallback acts and is counted, and it holds the thesis scenario."""

from __future__ import annotations

import dataclasses
import math

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from firmware_py.controllers import mpc
from firmware_py.controllers.api import FollowerParams
from firmware_py.controllers.vehicle import VehicleModel
from firmware_py.hil import scenario
from firmware_py.hil.run import sim
from firmware_py.kernel.messages import FormationSetpoint, LeaderState, VehicleState

SETPOINT = FormationSetpoint.from_degrees(4.0774, 78.8199)
LEADER = LeaderState(0, 0.0, 0.0, 0.0, 5.0, 0.0132, 0.083)
PARAMS = FollowerParams(VehicleModel(), mpc.Gains())


def _own(dx=0.0, dy=0.0, dth=0.0, v=4.667, phi=0.0141, t_us=0):
    return VehicleState(t_us, -0.79 + dx, 4.0 + dy, dth, v, phi, v * math.tan(phi) / VehicleModel().length_m)


@settings(max_examples=60, deadline=None)
@given(dx=st.floats(-3, 3), dy=st.floats(-3, 3), dth=st.floats(-0.5, 0.5), v=st.floats(0.0, 9.0),
       phi=st.floats(-0.6, 0.6), last=st.floats(-0.6, 0.6), i_tau=st.floats(-10, 10), i_u=st.floats(-0.05, 0.05))
def test_every_command_keeps_the_limits_whatever_the_state(dx, dy, dth, v, phi, last, i_tau, i_u):
    """Torque, steering and the steering's step from the last command within the limits, as
    hard constraints (the guard has nothing to clip), whatever the integral; or a counted
    fallback."""
    m = PARAMS.model
    memory = dataclasses.replace(mpc.init(PARAMS, 0), last_steer_rad=last, integral=(i_tau, i_u))
    out = mpc.step(_own(dx, dy, dth, v, phi), LEADER, SETPOINT, PARAMS, memory)
    tau, u = out.command.tau_drive_n_m, out.command.steer_cmd_rad
    assert math.isfinite(tau) and math.isfinite(u)
    step, tol = m.steer_rate_limit_radps * PARAMS.nominal_dt_s, 1e-12
    assert abs(u - last) <= step + tol                  # the fallbacks too
    if out.internals["qp_solved"]:
        assert abs(tau) <= m.drive_torque_limit_n_m + tol and abs(u) <= m.steer_limit_rad + tol
        assert abs(u - last) <= step + tol
        plan = out.memory.plan
        assert np.all(np.abs(plan[0::2]) <= m.drive_torque_limit_n_m + tol)
        assert np.all(np.abs(plan[1::2]) <= m.steer_limit_rad + tol)
        assert np.all(np.abs(np.diff(plan[1::2])) <= step + tol)
    else:
        assert out.internals["safe_stops"] == 1 and tau == 0.0


def test_a_warm_start_gives_the_cold_solves_plan():
    first = mpc.step(_own(0.5, -0.3, 0.05), LEADER, SETPOINT, PARAMS, mpc.init(PARAMS, 0))
    own, leader = _own(0.45, -0.28, 0.05, t_us=20_000), dataclasses.replace(LEADER, t_us=20_000)
    warm = mpc.step(own, leader, SETPOINT, PARAMS, first.memory)
    cold = mpc.step(own, leader, SETPOINT, PARAMS, dataclasses.replace(first.memory, plan=None))
    assert warm.internals["qp_solved"] and cold.internals["qp_solved"]
    assert warm.memory.plan == pytest.approx(cold.memory.plan, abs=0.05 * PARAMS.model.drive_torque_limit_n_m)
    assert warm.command.steer_cmd_rad == pytest.approx(cold.command.steer_cmd_rad, abs=2e-3)
    assert warm.internals["qp_iterations"] <= cold.internals["qp_iterations"]


def test_a_solve_that_fails_falls_back_to_the_shifted_plan_then_stops():
    first = mpc.step(_own(0.5), LEADER, SETPOINT, PARAMS, mpc.init(PARAMS, 0))
    assert first.internals["qp_solved"]
    starved = dataclasses.replace(PARAMS, gains=dataclasses.replace(PARAMS.gains, max_iter=1, eps=1e-12))
    t = 20_000
    out = mpc.step(_own(0.5, t_us=t), dataclasses.replace(LEADER, t_us=t), SETPOINT, starved, first.memory)
    assert not out.internals["qp_solved"] and out.internals["fallbacks"] == 1
    assert out.command.tau_drive_n_m == pytest.approx(float(first.memory.plan[2]))      # the next step of the plan
    assert out.command.steer_cmd_rad == pytest.approx(float(first.memory.plan[3]))
    mem = out.memory
    for k in range(2, 40):                      # 0.5 s of failures: then the safe stop
        t = k * 20_000
        out = mpc.step(_own(0.5, t_us=t), dataclasses.replace(LEADER, t_us=t), SETPOINT, starved, mem)
        mem = out.memory
    assert out.internals["safe_stops"] >= 1 and out.command.tau_drive_n_m == 0.0 and out.command.steer_cmd_rad == 0.0
    assert mem.fallbacks == 25                  # 0.5 s of the shifted plan at 50 Hz (ticks 1..25)


def test_the_safe_stop_turns_the_wheels_back_within_the_slew_limit():
    """With no plan to fall back on and the wheels turned hard, the safe stop steps the
    steering towards neutral by at most the slew limit per period, not at once."""
    starved = dataclasses.replace(PARAMS, gains=dataclasses.replace(PARAMS.gains, max_iter=1, eps=1e-12))
    memory = dataclasses.replace(mpc.init(PARAMS, 0), last_steer_rad=0.5)
    out = mpc.step(_own(0.5), LEADER, SETPOINT, starved, memory)
    step = PARAMS.model.steer_rate_limit_radps * PARAMS.nominal_dt_s
    assert out.internals["safe_stops"] == 1 and out.command.tau_drive_n_m == 0.0
    assert out.command.steer_cmd_rad == pytest.approx(0.5 - step)


def test_gains_that_cannot_work_are_refused():
    for bad in ({"horizon": 1}, {"horizon": 2.5}, {"max_iter": 0}, {"q_diag": (1.0,) * 5}, {"eps": 0.0}):
        with pytest.raises(ValueError):
            dataclasses.replace(mpc.Gains(), **bad).validate()


def test_it_holds_the_thesis_scenario_at_50_hz_within_the_limits():
    sc = scenario.load(scenario.resolve("thesis-sec7")).with_controller("mpc")
    res = sim.run(dataclasses.replace(sc, duration_s=30.0)).result
    f = res["followers"][0]
    assert f["separation_error_rms_last_quarter_m"] < 0.01 and f["bearing_error_rms_last_quarter_deg"] < 0.1
    assert f["nonfinite_commands"] == 0


def test_its_integral_takes_out_a_friction_it_does_not_know():
    """Doubled friction (the model has the nominal one): offset-free with the integral, a
    standing error without it."""
    sc = scenario.load(scenario.resolve("thesis-sec8-double-friction")).with_controller("mpc")
    sc = dataclasses.replace(sc, duration_s=40.0)
    held = sim.run(sc).result["followers"][0]
    f = sc.followers[0]
    off = dataclasses.replace(sc, followers=(dataclasses.replace(f, gains=dataclasses.replace(f.gains, ki_per_s=(0.0, 0.0))),))
    standing = sim.run(off).result["followers"][0]
    assert held["separation_error_rms_last_quarter_m"] < 1e-3 < 0.01 < standing["separation_error_rms_last_quarter_m"]


def test_its_parameters_round_trip_over_mavlink():
    """MPC_* over the air (PARAM_SET packed by one MAVLink endpoint, parsed by another): the
    robot answers with PARAM_VALUE, and the law's gains built from the registry carry it."""
    from pymavlink.dialects.v20 import ardupilotmega as mavlink2
    from firmware_py.onboard.link.params import ParamProtocol
    from firmware_py.onboard.params import ParamRegistry, gains_from_params, gains_params
    registry = ParamRegistry(gains_params(mpc.PARAM_PREFIX, mpc.Gains()))
    proto = ParamProtocol(registry, system_id=7)
    sender, receiver = mavlink2.MAVLink(None, srcSystem=255, srcComponent=190), mavlink2.MAVLink(None)
    msg = mavlink2.MAVLink_param_set_message(7, 1, b"MPC_Q_DIAG0", 2000.0, mavlink2.MAV_PARAM_TYPE_REAL32)
    (parsed,) = receiver.parse_buffer(msg.pack(sender))
    reply = receiver.parse_buffer(b"".join(m.pack(sender) for m in proto.handle(parsed)))
    assert [(m.get_type(), m.param_id, m.param_value) for m in reply[:1]] == [("PARAM_VALUE", "MPC_Q_DIAG0", 2000.0)]
    gains = gains_from_params(registry, mpc.PARAM_PREFIX, mpc.Gains())
    assert gains.q_diag[0] == 2000.0 and gains.q_diag[1:] == mpc.Gains().q_diag[1:]


def test_a_robot_without_osqp_refuses_the_controller(monkeypatch):
    import sys
    monkeypatch.setitem(sys.modules, "osqp", None)          # import osqp raises ImportError
    with pytest.raises(ValueError, match=r"pip install 'firmware_py\[mpc\]'"):
        mpc.init(PARAMS, 0)
