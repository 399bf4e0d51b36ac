"""Scenario files: every shipped one loads; every mistake is an error naming file and key."""

import json
from pathlib import Path

import re

import numpy as np
import pytest

from firmware_py.tools.cli import main
from firmware_py.hil import scenario

SCENARIOS = sorted((Path(__file__).resolve().parents[1] / "hil" / "scenarios").glob("*.toml"))


def minimal(**top):
    raw = {"followers": [{"name": "f1"}]}
    raw.update(top)
    return raw


@pytest.mark.parametrize("path", SCENARIOS, ids=lambda p: p.name)
def test_shipped_scenarios_load(path):
    sc = scenario.load(path)
    assert sc.followers and sc.duration_s > 0


def test_defaults_are_the_thesis_values_but_k_vf():
    sc = scenario.from_dict(minimal())
    assert sc.plant.mass_kg == 7.0 and sc.plant.steer_tau_s == 0.25
    assert (sc.plant.friction_rear_n, sc.plant.friction_front_n, sc.plant.friction_lateral_n) == (10, 20, 30)
    assert sc.followers[0].separation_m == pytest.approx(4.0774, abs=1e-4)
    assert sc.followers[0].bearing_deg == pytest.approx(78.8199, abs=1e-4)
    assert sc.followers[0].gains.k == 180.0 and sc.followers[0].gains.k_vf == 0.5     # the thesis: 0.128
    assert sc.control_rate_hz == 50.0


@pytest.mark.parametrize("raw, words", [
    (minimal(duraton_s=3.0), ["unknown key", "'duraton_s'"]),
    (minimal(plant={"mass": 7.0}), ["[plant]", "'mass'"]),
    (minimal(plant={"mass_kg": "seven"}), ["[plant] mass_kg", "number"]),
    (minimal(plant={"mass_kg": -1.0}), ["[plant] mass_kg", "must be > 0"]),
    (minimal(plant={"actuation_delay_s": 0.03}), ["[plant]", "'actuation_delay_s'"]),
    (minimal(fleet={"actuation_delay_s": [-0.02, 0.01]}), ["[fleet] actuation_delay_s", "out of range (must be >= 0"]),
    (minimal(fleet={"actuation_delay_s": [0.05, 0.01]}), ["[fleet] actuation_delay_s", "low <= high"]),
    (minimal(fleet={"mass_scale": [0.0, 1.2]}), ["[fleet] mass_scale", "out of range (must be > 0"]),
    (minimal(fleet={"mass_scale": 1.2}), ["[fleet] mass_scale"]),
    (minimal(fleet={"gps_latency_s": [0.05, 0.2]}), ["[fleet] gps_latency_s", "emulated"]),
    (minimal(leader={"trajectory": "spiral"}), ["[leader] trajectory", "'spiral'"]),
    (minimal(leader={"start": {"x": 1.0}}), ["start", "'x'"]),
    (minimal(leader={"radius_m": 0.5}), ["radius_m", "tighter"]),
    (minimal(leader={"trajectory": "waypoints"}), ["waypoints"]),
    ({"followers": [{"name": "f1", "controler": "sdre"}]}, ["'controler'"]),
    ({"followers": [{"name": "f1", "controller": "sdre", "formation": "front_point"}]}, ["sdre", "thesis formation"]),
    ({"followers": [{"name": "f1", "controller": "sdre", "gains": {"r_diag": [1.0]}}]}, ["r_diag"]),
    ({"followers": [{"name": "f1", "controller": "pid"}]}, ["controller", "'pid'"]),
    ({"followers": [{"name": "f1", "gains": {"k_vF": 1.0}}]}, ["[followers.gains]", "'k_vF'"]),
    ({"followers": [{"name": "f1", "gains": {"k4": 1.0}}]}, ["k4"]),
    ({"followers": [{"name": "f1", "follows": "f2"}, {"name": "f2"}]}, ["follows", "'f2'"]),
    ({"followers": [{"name": "f1"}, {"name": "f1"}]}, ["twice"]),
    ({"followers": [{"name": "f1", "extra_control": False}]}, ["extra_control", "sdre_nn"]),
    ({"followers": [{"name": "f1", "controller": "sdre_nn", "gains": {"extra_control": False}}]},
     ["extra_control", "on the follower"]),
    ({"followers": [{"name": "f1", "controller": "sdre_nn", "gains": {"learning_law": "lms"}}]}, ["learning_law"]),
    ({"followers": [{"name": "f1", "initial_error": {"along": 1}}]}, ["initial_error", "'along'"]),
    ({}, ["at least one"]),
    (minimal(control_rate_hz=33.0), ["whole number"]),
    (minimal(plant_step_s=0.01), ["plant_step_s"]),
    (minimal(seed=1.5), ["seed", "integer"]),
    (minimal(radio={"latency": 0.1}), ["[radio]", "'latency'"]),
    (minimal(radio={"loss_fraction": 1.0}), ["loss_fraction"]),
    (minimal(robot={"vehicle": {"mass_kg": -7.0}}), ["[robot] [vehicle] mass_kg"]),
    (minimal(robot={"devices": {"mnav": "serial:///dev/x"}}), ["[robot] devices", "not a robot table"]),
    (minimal(robot={"link": {"signing_key_file": "/k"}}), ["[robot] link signing_key_file"]),
    (minimal(robot={"estimator": {"gps_pos_sigma": 1.0}}), ["[robot] [estimator]", "gps_pos_sigma"]),
    (minimal(sensors={"gps_profile": "rtk"}), ["[sensors] gps_profile", "emulated"]),
    (minimal(gcs={}), ["[gcs] url", "required"]),
    (minimal(gcs={"uri": "udpout:127.0.0.1:14550"}), ["[gcs]", "'uri'"]),
    (minimal(sensors={"mode": "emulated", "gps_profile": "good"}), ["gps_profile", "'good'"]),
    ({"followers": [{"name": "f1", "gains_file": "nope.toml"}]}, ["gains_file", "no such file"]),
    ({"followers": [{"name": "f1", "bearing_deg": 400.0}]}, ["'f1' bearing_deg", "must be >= -180 and <= 180"]),
    ({"followers": [{"name": "f1", "separation_m": 0.2}]}, ["'f1' separation_m", "must be >= 0.5 and <= 100"]),
])
def test_mistakes_are_errors_that_name_the_key_and_file(raw, words):
    with pytest.raises(scenario.ScenarioError) as exc:
        scenario.from_dict(raw, "my.toml")
    message = str(exc.value)
    assert message.startswith("my.toml")
    for word in words:
        assert word in message


@pytest.mark.parametrize("faults, words", [
    ([{"kind": "gps_loss", "start_s": 1.0, "duration_s": 1.0}], "needs [sensors] mode"),
    ([{"kind": "gps_los", "start_s": 1.0}], "kind"),
    ([{"kind": "gps_loss", "start_s": 1.0, "target": "f9"}], "target"),
    ([{"kind": "gps_loss"}], "start_s"),
])
def test_faults_are_checked(faults, words):
    with pytest.raises(scenario.ScenarioError, match=re.escape(words)):
        scenario.from_dict(minimal(faults=faults), "my.toml")


def test_invalid_toml_and_missing_file(tmp_path):
    bad = tmp_path / "bad.toml"
    bad.write_text("name = \n")
    with pytest.raises(scenario.ScenarioError, match="bad.toml: not valid TOML"):
        scenario.load(bad)
    with pytest.raises(scenario.ScenarioError, match="no such scenario"):
        scenario.load(tmp_path / "none.toml")


def test_cli_reports_errors_with_exit_code_2(tmp_path, capsys):
    bad = tmp_path / "typo.toml"
    bad.write_text('[[followers]]\nname = "f1"\nseparation = 4.0\n')
    assert main(["sim", str(bad), "--result", str(tmp_path / "r.json")]) == 2
    err = capsys.readouterr().err
    assert "typo.toml" in err and "'separation'" in err
    assert not (tmp_path / "r.json").exists()
    assert main(["sim", str(SCENARIOS[0]), "--result", str(tmp_path / "r.json"), "--record", str(tmp_path)]) == 2
    assert "--record needs" in capsys.readouterr().err          # a truth-mode run has no recorder


def test_cli_sim_writes_the_result_contract_and_plots(tmp_path):
    sc = tmp_path / "short.toml"
    sc.write_text('name = "short"\nduration_s = 10.0\n[[followers]]\nname = "f1"\n'
                  'initial_error = { along_m = -0.5 }\n[[followers]]\nname = "f2"\ncontroller = "offset_p"\n'
                  'bearing_deg = -78.8199\n')
    out = tmp_path / "r.json"
    assert main(["sim", str(sc), "--result", str(out), "--plots", str(tmp_path / "plots"), "--no-progress"]) == 0
    res = json.loads(out.read_text())
    for key in ("scenario", "duration_s", "wall_s", "realtime_factor", "followers",
                "min_separation_between_robots_m", "faults", "loop"):
        assert key in res
    assert set(res["loop"]) == {"ticks", "overruns", "tick_us_p50", "tick_us_p99"}
    assert res["loop"]["ticks"] == 500
    f = res["followers"][0]
    for key in ("name", "controller", "separation_error_rms_settled_m", "bearing_error_rms_settled_deg",
                "separation_error_rms_last_quarter_m", "separation_error_max_last_quarter_m",
                "bearing_error_rms_last_quarter_deg", "bearing_error_max_last_quarter_deg", "body_error_rms", "settling_time_s",
                "converged", "drive_torque_max_abs_n_m", "steer_command_max_abs_rad", "nonfinite_commands"):
        assert key in f
    assert [x["controller"] for x in res["followers"]] == ["backstepping_nn", "offset_p"]
    pngs = {p.name for p in (tmp_path / "plots").iterdir()}
    assert "trajectories.png" in pngs
    assert "f1_nn.png" in pngs and "f2_separation_bearing.png" in pngs
    assert "f2_nn.png" not in pngs                 # offset_p has no network
    assert "f1_control_parts.png" not in pngs      # nor backstepping_nn an extra control


def test_actuation_delay_holds_each_command_back():
    """[fleet] actuation_delay_s = 0.1 s: the follower, 2 m behind, asks for drive torque from
    its first tick, but its wheels act on it only 0.1 s later (from the sixth period at 50 Hz)."""
    from firmware_py.hil.run import sim
    raw = minimal(duration_s=0.4, followers=[{"name": "f1", "initial_error": {"along_m": -2.0}}])
    now = sim.run(scenario.from_dict(raw, "now.toml")).followers[0]
    late = sim.run(scenario.from_dict({**raw, "fleet": {"actuation_delay_s": [0.1, 0.1]}}, "late.toml")).followers[0]
    assert (now.array("tau_n_m")[:5] > 0).all()
    assert late.array("tau_n_m")[0] == pytest.approx(now.array("tau_n_m")[0])
    v_now, v_late = now.array("speed_mps"), late.array("speed_mps")
    coast = np.diff(v_late[:6])                  # no torque yet: friction alone, the same every period
    assert coast == pytest.approx(np.full(5, coast[0]), rel=1e-3) and coast[0] < 0
    assert (np.diff(v_now[:6]) > coast[0]).all()  # its first commands pushed it at once
    assert np.diff(v_late[5:7])[0] > coast[0]     # and landed 0.1 s late


def test_a_delay_between_periods_acts_from_its_instant():
    """30 ms at 50 Hz: the first command acts 10 ms into the second period, not a whole period
    early or late: the second period's speed change lies between the undelayed one's and none."""
    from firmware_py.hil.run import sim
    raw = minimal(duration_s=0.2, followers=[{"name": "f1", "initial_error": {"along_m": -2.0}}])
    v = {d: sim.run(scenario.from_dict({**raw, "fleet": {"actuation_delay_s": [d, d]}}, "d.toml")).followers[0]
         .array("speed_mps") for d in (0.02, 0.03, 0.04)}
    gained = {d: v[d][2] - v[d][1] for d in v}
    assert gained[0.04] < gained[0.03] < gained[0.02]


def test_a_fleet_spread_gives_each_robot_its_own_body_and_no_spread_the_nominal_one():
    raw = minimal(fleet={"mass_scale": [0.8, 1.3], "steer_tau_s": [0.1, 0.4], "actuation_delay_s": [0.0, 0.05]},
                  followers=[{"name": "f1"}, {"name": "f2"}])
    bodies = scenario.from_dict(raw, "x.toml").bodies()
    assert list(bodies) == ["leader", "f1", "f2"]
    masses = {b.plant.mass_kg for b in bodies.values()}
    assert len(masses) == 3 and all(0.8 * 7.0 <= m <= 1.3 * 7.0 for m in masses)
    assert all(0.0 <= b.actuation_delay_s <= 0.05 and 0.1 <= b.plant.steer_tau_s <= 0.4 for b in bodies.values())
    again = scenario.from_dict({**raw, "followers": [{"name": "f1"}]}, "x.toml").bodies()
    assert again["f1"] == bodies["f1"]           # a robot keeps its body whoever else is in the run
    plain = scenario.from_dict(minimal(), "x.toml")
    assert all(b.plant == plain.plant and b.actuation_delay_s == 0.0 for b in plain.bodies().values())


def test_a_full_stack_scenario_runs_at_the_mnavs_frame_rate():
    raw = {"control_rate_hz": 100.0, "sensors": {"mode": "emulated"}, "followers": [{"name": "f1"}]}
    with pytest.raises(scenario.ScenarioError, match=r"x\.toml control_rate_hz: .*50 Hz"):
        scenario.from_dict(raw, "x.toml")
    raw["sensors"] = {"mode": "truth"}
    assert scenario.from_dict(raw, "x.toml").control_rate_hz == 100.0
