"""Leader trajectories, the leader's tracking law, the baseline and the runner's bookkeeping."""

import dataclasses
import math

import numpy as np
import pytest

from firmware_py.controllers import FORMATION_CONTROLLERS, trajectories as tj
from firmware_py.controllers.api import StepResult
from firmware_py.kernel.messages import DriveCommand
from firmware_py.onboard.safety import guard_command
from firmware_py.hil import scenario
from firmware_py.hil.run import results, sim


def sample(traj, t_end, dt=0.05):
    return [traj.reference(t) for t in np.arange(0.0, t_end, dt)]


def test_circle_left_and_right():
    for turn, sign in (("left", 1), ("right", -1)):
        traj = tj.build("circle", 0.0, 0.0, 0.0, 5.0, radius_m=60.0, turn=turn)
        for r in sample(traj, 200.0, 1.0):
            assert math.hypot(r.x_m, r.y_m - sign * 60.0) == pytest.approx(60.0, abs=1e-9)
            assert r.curvature_1pm == pytest.approx(sign / 60.0)
        end = traj.reference(2 * math.pi * 60.0 / 5.0)
        assert (end.x_m, end.y_m) == pytest.approx((0.0, 0.0), abs=1e-9)


def test_figure8_alternates_lobes_and_closes():
    traj = tj.build("figure8", 1.0, 2.0, 0.5, 5.0, radius_m=30.0)
    lobe_t = 2 * math.pi * 30.0 / 5.0
    assert traj.reference(0.5 * lobe_t).curvature_1pm == pytest.approx(1 / 30.0)
    assert traj.reference(1.5 * lobe_t).curvature_1pm == pytest.approx(-1 / 30.0)
    end = traj.reference(2 * lobe_t)
    assert (end.x_m, end.y_m, end.heading_rad) == pytest.approx((1.0, 2.0, 0.5), abs=1e-9)


def test_paths_are_continuous_and_driven_at_constant_speed():
    """|dp/ds| = 1 and the heading is the direction of motion, on every kind of path."""
    cases = [tj.build("line", 0, 0, 1.0, 4.0),
             tj.build("figure8", 0, 0, 0.0, 5.0, radius_m=20.0),
             tj.build("lane_change", 0, 0, 0.3, 5.0, amplitude_m=2.0, period_s=10.0),
             tj.build("waypoints", 0, 0, 0.0, 3.0, radius_m=5.0, waypoints=[[30, 0], [30, 30], [0, 40]])]
    for traj in cases:
        refs = sample(traj, 40.0, 0.01)
        for a, b in zip(refs[:-1], refs[1:]):
            step = math.hypot(b.x_m - a.x_m, b.y_m - a.y_m)
            if a.speed_mps > 0 and b.speed_mps > 0:
                assert step == pytest.approx(0.01 * 0.5 * (a.speed_mps + b.speed_mps), rel=2e-3)
                direction = math.atan2(b.y_m - a.y_m, b.x_m - a.x_m)
                assert abs(math.remainder(direction - a.heading_rad, 2 * math.pi)) < 0.01


def test_lane_change_is_sinusoidal_lateral_motion():
    traj = tj.build("lane_change", 0, 0, 0.0, 5.0, amplitude_m=2.0, period_s=20.0)
    ys = [r.y_m for r in sample(traj, 60.0, 0.05)]
    assert max(ys) == pytest.approx(2.0, abs=1e-3) and min(ys) == pytest.approx(-2.0, abs=1e-3)
    # curvature matches the second derivative of the sinusoid at its crest
    k = 2 * math.pi / 100.0
    crest = min(sample(traj, 30.0, 0.01), key=lambda r: abs(r.y_m - 2.0))
    assert crest.curvature_1pm == pytest.approx(-2.0 * k * k, rel=1e-3)


def test_waypoints_pass_the_corners_and_stop_at_the_end():
    pts = [[40.0, 0.0], [40.0, 40.0]]
    traj = tj.build("waypoints", 0, 0, 0.0, 4.0, radius_m=8.0, waypoints=pts, stop_decel_mps2=0.5)
    refs = sample(traj, 60.0, 0.02)
    corner_dist = min(math.hypot(r.x_m - 40.0, r.y_m) for r in refs)
    assert corner_dist == pytest.approx(8.0 * (math.sqrt(2) - 1), abs=1e-2)   # fillet apex
    last = traj.reference(1000.0)
    assert (last.x_m, last.y_m, last.speed_mps) == pytest.approx((40.0, 40.0, 0.0), abs=1e-9)
    assert min(r.accel_mps2 for r in refs) == pytest.approx(-0.5)


def test_waypoint_corner_too_tight_is_an_error():
    with pytest.raises(ValueError, match="waypoint 1"):
        tj.build("waypoints", 0, 0, 0.0, 4.0, radius_m=50.0, waypoints=[[10, 0], [10, 10]])


@pytest.mark.parametrize("kind", ["circle", "figure8", "lane_change", "waypoints", "line"])
def test_leader_tracks_its_reference_robot(kind):
    raw = {"duration_s": 60.0, "leader": {"trajectory": kind, "radius_m": 60.0,
                                          "waypoints": [[100.0, 0.0], [100.0, 100.0]]},
           "followers": [{"name": "f1", "controller": "offset_p"}]}
    sc = scenario.from_dict(raw)
    traj = sim.build_trajectory(sc)
    run = sim.run(sc)
    d = 0.5 * sc.plant.length_m
    errs = []
    for t, (x, y, th) in zip(run.t_s, run.positions["leader"]):
        ref = traj.reference(t)
        errs.append(math.hypot(x - d * math.cos(th) - ref.x_m, y - d * math.sin(th) - ref.y_m))
    # curvature steps (figure-eight lobes, waypoint corners) behind a 0.25 s steering lag cost cm
    assert max(errs[len(errs) // 4:]) < (0.1 if kind in ("figure8", "waypoints") else 0.02)


def test_offset_p_keeps_formation_on_a_straight_line_but_not_on_a_circle():
    """The baseline's known weakness: it feeds the leader's velocity, not the offset point's."""
    line = sim.run(scenario.from_dict({"leader": {"trajectory": "line"}, "duration_s": 120.0,
                                       "followers": [{"name": "f1", "controller": "offset_p"}]}))
    circle = sim.run(scenario.from_dict({"duration_s": 120.0,
                                         "followers": [{"name": "f1", "controller": "offset_p"}]}))
    assert line.result["followers"][0]["separation_error_rms_last_quarter_m"] < 0.01
    assert circle.result["followers"][0]["separation_error_rms_last_quarter_m"] > 0.5


def test_runs_are_deterministic_for_a_seed_and_differ_across_seeds():
    raw = {"duration_s": 20.0, "followers": [{"name": "f1", "initial_error": {"along_m": -1.0}}]}
    a = sim.run(scenario.from_dict(raw))
    b = sim.run(scenario.from_dict(raw))
    c = sim.run(scenario.from_dict(dict(raw, seed=7)))
    np.testing.assert_array_equal(a.followers[0].array("tau_n_m"), b.followers[0].array("tau_n_m"))
    assert not np.array_equal(a.followers[0].array("tau_n_m"), c.followers[0].array("tau_n_m"))


def test_settling_time_definition():
    t = np.arange(10.0)
    sep = np.array([1, 1, 0.01, 0.2, 0.01, 0.0, 0.0, 0.0, 0.0, 0.0])
    bearing = np.zeros(10)
    assert results.settling_time(t, sep, bearing) == 4.0
    assert results.settling_time(t, np.ones(10), bearing) is None
    assert results.settling_time(t, np.zeros(10), bearing) == 0.0
    bearing[6] = 2.0
    assert results.settling_time(t, sep, bearing) == 7.0


def test_guard_replaces_non_finite_commands_and_clips_the_rest():
    assert guard_command(math.nan, 0.1, 100.0, 0.6) == (0.0, 0.0, False)
    assert guard_command(1.0, math.inf, 100.0, 0.6) == (0.0, 0.0, False)
    assert guard_command(1e9, -12.0, 100.0, 0.6) == (100.0, -0.6, True)
    assert guard_command(3.0, 0.2, 100.0, 0.6) == (3.0, 0.2, True)
    # slew limit: 2 rad/s over 20 ms moves at most 0.04 rad, the safe stop included
    assert guard_command(3.0, 0.5, 100.0, 0.6, 0.1, 0.02, 2.0) == pytest.approx((3.0, 0.14, True))
    assert guard_command(math.nan, 0.5, 100.0, 0.6, 0.3, 0.02, 2.0) == pytest.approx((0.0, 0.26, False))


def test_runner_survives_a_controller_that_emits_nan(monkeypatch):
    """Fault injection: a controller going non-finite mid-run is counted and safely stopped;
    the loop goes on and what the controller learnt before is kept."""
    real = FORMATION_CONTROLLERS["backstepping_nn"]
    seen_memories = []

    class Faulty:
        NAME, Gains, check, init, N_NOISE_INPUTS = real.NAME, real.Gains, real.check, real.init, real.N_NOISE_INPUTS

        @staticmethod
        def step(follower, leader, setpoint, params, memory, noise=None):
            seen_memories.append(memory)
            out = real.step(follower, leader, setpoint, params, memory, noise)
            if 5_000_000 <= follower.t_us < 6_000_000:
                bad = DriveCommand(follower.t_us, math.nan, out.command.steer_cmd_rad)
                return StepResult(bad, dataclasses.replace(out.memory, w=out.memory.w * math.nan), out.internals)
            return out

    monkeypatch.setitem(FORMATION_CONTROLLERS, "backstepping_nn", Faulty)
    res = sim.run(scenario.from_dict({"duration_s": 30.0, "followers": [{"name": "f1"}]}))
    f = res.result["followers"][0]
    assert f["nonfinite_commands"] == 50
    assert all(np.all(np.isfinite(m.w)) for m in seen_memories)
    assert np.all(np.isfinite(res.followers[0].array("tau_n_m")))
    assert f["drive_torque_max_abs_n_m"] <= 100.0


def test_a_plant_that_runs_away_stops_the_run_cleanly(monkeypatch):
    """Full torque and full lock: (75) runs away (see the plant's notes); the runner stops,
    says why, and reports nothing as converged."""
    real = FORMATION_CONTROLLERS["offset_p"]

    class FullThrottle:
        NAME, Gains, check, init, N_NOISE_INPUTS = real.NAME, real.Gains, real.check, real.init, 0

        @staticmethod
        def step(follower, leader, setpoint, params, memory, noise=None):
            return StepResult(DriveCommand(follower.t_us, 500.0, 2.0), memory, {})   # saturating, not absurd

    monkeypatch.setitem(FORMATION_CONTROLLERS, "offset_p", FullThrottle)
    run = sim.run(scenario.from_dict({"duration_s": 30.0, "followers": [{"name": "f1", "controller": "offset_p"}]}))
    assert run.aborted is not None and run.aborted["robot"] == "f1"
    assert "ran away" in run.result["aborted"]["reason"]
    assert run.t_s[-1] < 30.0
    assert run.result["followers"][0]["converged"] is False
    assert run.result["followers"][0]["steer_command_max_abs_rad"] <= 0.6


def test_the_steering_command_is_slew_limited():
    """A robot whose servo is slow, and whose configuration says so (a robot is never told
    its plant's figures: it knows its own actuators from its configuration)."""
    run = sim.run(scenario.from_dict({"duration_s": 10.0, "plant": {"steer_rate_limit_radps": 1.0},
                                      "robot": {"vehicle": {"steer_rate_limit_radps": 1.0}},
                                      "followers": [{"name": "f1", "initial_error": {"heading_rad": 0.3}}]}))
    u = run.followers[0].array("steer_cmd_rad")
    assert np.abs(np.diff(u)).max() <= 1.0 / 50.0 + 1e-12


def test_converged_needs_a_dwell_and_the_along_track_error_is_along_the_leaders_heading():
    from firmware_py.hil.run import results
    from firmware_py.kernel.messages import FormationSetpoint
    t = np.arange(0.0, 30.0, 0.02)
    assert results.converged(t, 5.0) and not results.converged(t, 25.0) and not results.converged(t, None)
    trace = results.FollowerTrace("f1", "sdre", "thesis", "leader", FormationSetpoint.from_degrees(4.0, 90.0))
    for k, heading in enumerate((0.0, math.pi / 2)):
        # 3 cm ahead of the formation point along the heading, 1 cm aside
        c, s = math.cos(heading), math.sin(heading)
        trace.append(k, x_m=10.0 + 0.03 * c - 0.01 * s, y_m=5.0 + 0.03 * s + 0.01 * c, x_d_m=10.0, y_d_m=5.0,
                     heading_d_rad=heading)
    assert results.along_track_error(trace) == pytest.approx([0.03, 0.03])
