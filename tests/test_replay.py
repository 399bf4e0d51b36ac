"""Replay: open loop (bit-identical commands, divergence reports, torn logs), closed loop
through a simulated plant, and the importers of real recordings."""

from __future__ import annotations

import dataclasses
import json
import os
from pathlib import Path

import pytest

from firmware_py.onboard.recorder.reader import read_log
from firmware_py.onboard.recorder.writer import Recorder
from firmware_py.hil.data import importers
from firmware_py.hil.replay import open_loop as replay, through_plant as replay_plant
from firmware_py.hil import scenario
from firmware_py.hil.run import sim

ROOT = Path(__file__).resolve().parents[1]
FULLSTACK = ROOT / "hil" / "scenarios" / "thesis-fullstack.toml"


@pytest.fixture(scope="module")
def fleet_log(tmp_path_factory) -> Path:
    """A 20 s full-stack run of the thesis fleet in its honest world, recorded."""
    out = tmp_path_factory.mktemp("fleet") / "log"
    sc = dataclasses.replace(scenario.load(FULLSTACK), duration_s=20.0)
    sim.run(sc, record_dir=out)
    return out


@pytest.fixture(scope="module")
def one_clock_log(tmp_path_factory) -> Path:
    """The same fleet with one clock for every robot, GPS fixes at the same epochs and exact
    actuators: the world the closed-loop replay rebuilds today."""
    from firmware_py.hil.world.actuators import ActuatorSpread
    out = tmp_path_factory.mktemp("one-clock") / "log"
    sc = scenario.load(FULLSTACK)
    sc = dataclasses.replace(sc, duration_s=20.0, world=scenario.WorldSpec(), actuators=ActuatorSpread(),
                             sensors=dataclasses.replace(sc.sensors, gps_epochs="shared"))
    sim.run(sc, record_dir=out)
    return out


@pytest.mark.parametrize("robot", ["leader", "f1", "f2"])
def test_open_loop_replay_is_bit_identical(fleet_log, robot):
    log = replay.load(fleet_log, robot)
    n = len(log.commands)
    assert abs(n - 1000) <= 1                   # 20 s at 50 Hz on the robot's own (drifting) clock
    out = replay.run(log)
    result = replay.report(out)
    assert result["commands_total"] == result["commands_identical"] == n
    assert result["first_divergence_t_s"] is None and "first_divergence" not in result
    assert result["log"]["torn_tail"] is False


def test_a_changed_gain_is_reported_at_its_first_tick(fleet_log):
    log = replay.load(fleet_log, "f2")
    base = replay.run(log)
    changed = replay.run(log, {"BSNN_K1": 12.0})
    result = replay.compare(log.commands, changed.commands, log.loop_t0_us)
    first = result["first_divergence"]
    assert result["commands_identical"] < len(log.commands) and result["commands_identical"] >= first["tick"]
    # the first differing tick is where the torque law first acts with a nonzero error
    i = first["tick"]
    assert base.commands[i] == log.commands[i] != changed.commands[i]
    assert all(a == b for a, b in zip(log.commands[:i], changed.commands[:i]))
    assert first["t_s"] == pytest.approx((log.commands[i].t_us - log.loop_t0_us) * 1e-6)
    assert result["max_abs_difference"]["tau_drive_n_m"] > 0.0


def test_replay_parameters_are_checked():
    with pytest.raises(replay.ReplayError, match="NAME=VALUE"):
        replay.parse_overrides(["BSNN_K1"])


def test_a_torn_log_replays_up_to_the_tear(fleet_log, tmp_path):
    torn = tmp_path / "torn"
    torn.mkdir()
    segment = next(fleet_log.glob("f1.*.fwrec"))
    data = segment.read_bytes()
    (torn / segment.name).write_bytes(data[: len(data) // 2 + 7])       # mid-record
    log = replay.load(torn)
    assert log.stats.torn_tail and 0 < len(log.commands) < 1000
    result = replay.report(replay.run(log))
    assert result["log"]["torn_tail"] is True
    assert result["commands_identical"] == result["commands_total"] == len(log.commands)


def test_replay_is_deterministic(fleet_log):
    log = replay.load(fleet_log, "f1")
    assert replay.run(log).commands == replay.run(log).commands


def test_a_log_without_configuration_is_refused(tmp_path):
    rx = Recorder(tmp_path, "old", unix_us=0)
    rx.event(0, "event", text="hello")
    rx.close()
    with pytest.raises(replay.ReplayError, match="no configuration"):
        replay.load(tmp_path)
    with pytest.raises(replay.ReplayError, match="no log of robot"):
        replay.load(tmp_path, "nobody")


def test_the_replay_command_writes_the_result_keys(fleet_log, tmp_path, capsys):
    from firmware_py.tools.cli import main
    out = tmp_path / "r.json"
    assert main(["replay", str(fleet_log), "--robot", "leader", "--result", str(out), "--no-progress"]) == 0
    result = json.loads(out.read_text())
    for key in ("commands_total", "commands_identical", "first_divergence_t_s", "realtime_factor"):
        assert key in result
    n = result["commands_total"]
    assert abs(n - 1000) <= 1 and f"{n} of {n} commands bit-identical" in capsys.readouterr().out


# -- closed loop through a simulated plant ----------------------------------------------------

@pytest.mark.parametrize("controller", [None, "lyapunov_nn"])
def test_closed_loop_replay_converges(one_clock_log, controller):
    result = replay_plant.run(replay.load(one_clock_log, "f1"), controller)
    assert result["aborted"] is None and result["nonfinite_commands"] == 0
    assert result["controller"] == (controller or "sdre")
    assert result["separation_error_rms_m"] < 0.05
    assert result["estimate_error_rms_m"] < 0.05          # the re-encoded sensors agree with the plant


@pytest.mark.xfail(strict=True, reason="the closed-loop replay of a log from the honest world (radio jitter, "
                                       "each receiver's own GPS error) does not yet reproduce the bearing "
                                       "(1.8 deg replayed)")
def test_closed_loop_replay_reproduces_the_bearing(one_clock_log):
    assert replay_plant.run(replay.load(one_clock_log, "f1"))["bearing_error_rms_deg"] < 1.0


@pytest.mark.xfail(strict=True, reason="the closed-loop replay does not yet rebuild the sensor inputs of a robot "
                                       "whose clock is offset and drifts from the world's")
def test_closed_loop_replay_rebuilds_a_log_recorded_on_a_robots_own_clock(fleet_log):
    result = replay_plant.run(replay.load(fleet_log, "f1"))
    assert result["estimate_error_rms_m"] < 0.05


def test_closed_loop_replay_needs_a_follower(fleet_log):
    with pytest.raises(replay.ReplayError, match="follower"):
        replay_plant.run(replay.load(fleet_log, "leader"))


# -- real recordings ------------------------------------------------------------------------------

from firmware_py.hil.data.datasets import DATA

needs_data = pytest.mark.skipif(not (DATA / "comma2k19-example").is_dir(),
                                reason=f"the real recordings are not at {DATA} (../shared/data beside the checkout)")


@needs_data
def test_the_comma2k19_segment_replays_through_drivers_and_filter(tmp_path):
    from firmware_py.hil.data import datasets, estimate
    path = importers.import_dataset("comma2k19", tmp_path)
    records = list(read_log(path))
    names = {r.name for r in records}
    assert {"mnav", "encoder", "firmware_py.hil.data.importers.Truth"} <= names
    result = replay.report(replay.run(replay.load(tmp_path)))
    rec = datasets.load_comma2k19()
    direct = estimate.score(rec, *estimate.run(rec))
    est = result["estimation"]
    # through the MNAV's and the encoder's bytes, the runtime's schedule: the same accuracy
    assert est["position_error_rms_m"] < 1.2 * direct["position_error_rms_m"]
    assert est["heading_error_rms_deg"] < 1.2 * direct["heading_error_rms_deg"]
    assert result["runtime"]["nav"]["reacquisitions"] == 0


@needs_data
def test_the_f1tenth_recording_replays_from_its_start_pose(tmp_path):
    importers.import_dataset("f1tenth", tmp_path, "DS1")
    result = replay.report(replay.run(replay.load(tmp_path)))
    assert result["estimation"]["position_error_rms_m"] < 2.5            # estimate: 1.8 m, odometry 8.1 m


def test_import_refuses_an_unknown_kind(tmp_path):
    with pytest.raises(ValueError, match="unknown dataset"):
        importers.import_dataset("kitti", tmp_path)
    assert not os.listdir(tmp_path)


@needs_data
def test_followers_keep_formation_around_the_comma2k19_car(tmp_path):
    from firmware_py.hil.replay import lead as replay_formation
    importers.import_dataset("comma2k19", tmp_path)
    result = replay_formation.run(replay.load(tmp_path), "sdre")
    assert result["aborted"] is None and result["leader_speed_mps"]["mean"] > 10.0
    for f in result["followers"]:
        assert f["nonfinite_commands"] == 0 and f["decision"]["action"] == "run"
        assert f["separation_error_vs_leader_estimate_rms_m"] < 0.06     # what the follower is told
        assert f["separation_error_rms_m"] < 1.0                          # the truth (the leader's GPS error)
