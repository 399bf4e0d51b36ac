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
from firmware_py.controllers import FORMATION_CONTROLLERS

ROOT = Path(__file__).resolve().parents[1]
FULLSTACK = ROOT / "hil" / "scenarios" / "thesis-fullstack.toml"


@pytest.fixture(scope="module")
def fleet_log(tmp_path_factory) -> Path:
    """A 20 s full-stack run of the thesis fleet in its honest world, recorded (its result
    beside the log, ``result.json``, as a report folder has it)."""
    out = tmp_path_factory.mktemp("fleet") / "log"
    sc = dataclasses.replace(scenario.load(FULLSTACK), duration_s=20.0)
    run = sim.run(sc, record_dir=out)
    (out.parent / "result.json").write_text(json.dumps(run.result, default=str))
    return out


def live(log_dir: Path, robot: str) -> dict:
    result = json.loads((log_dir.parent / "result.json").read_text())
    return next(f for f in result["followers"] if f["name"] == robot), result["robots"][robot]["runtime"]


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
    segment = next(fleet_log.glob("f1.*.mcap"))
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

@pytest.mark.parametrize("robot", ["f1", "f2"])
def test_closed_loop_replay_reproduces_the_live_run(fleet_log, robot):
    """The honest world's log (own clocks, radio jitter, own GPS epochs, actuators off their
    calibration): the replayed plant holds the formation the live robot held, and stays
    within centimetres of the truth it came from."""
    result = replay_plant.run(replay.load(fleet_log, robot))
    figures, _ = live(fleet_log, robot)
    assert result["sensor_errors_against"] == "truth"
    assert result["formation_scored_against"] == "the followed robot's truth"
    assert replay_plant.reproduces(result), result
    assert result["pose_error_vs_truth_rms_m"] <= replay_plant.REPRODUCE_POSITION_M
    assert result["converged"] == figures["converged"]
    assert result["estimate_error_rms_m"] < 0.05          # the re-encoded sensors agree with the plant


def test_the_replayed_robot_finds_the_followed_robots_clock_as_it_did_live(fleet_log):
    """The runtime runs from the log's start at the recorded task times: its TIMESYNC requests
    carry the stamps the recorded answers echo. (Started at the first estimate, on deadlines
    of its own, none matched: the followed robot's states were timed by the one-way fallback,
    19 ms off, and the replayed follower sat 9 cm behind, 1 deg of bearing.)"""
    result = replay_plant.run(replay.load(fleet_log, "f1"))
    _, runtime = live(fleet_log, "f1")
    assert result["runtime"]["followed_clock_offset_us"] == pytest.approx(runtime["followed_clock_offset_us"], abs=200)


def test_the_replayed_encoder_reports_are_stamped_as_recorded(fleet_log):
    """Each encoder report again with its own edge stamp and the simulated wheel's count at
    that instant: the filter takes the wheel speeds as it did live. (Counts taken at the read
    and stamped at the last edge made the M/T speeds wrong by v times the read's lateness over
    the window: a real-time log's replay refused 4,940 wheel speeds, the live robot 3.)"""
    result = replay_plant.run(replay.load(fleet_log, "f1"))
    _, runtime = live(fleet_log, "f1")
    rejected = result["runtime"]["nav"]["rejected"].get("wheel_speed", 0)
    assert rejected <= max(20, 3 * runtime["nav"]["rejected"].get("wheel_speed", 0))


def test_a_swapped_controller_replays_as_it_runs_live_and_does_not_reproduce_the_log(fleet_log, tmp_path):
    """f1's log (sdre) replayed with lyapunov_nn against a live run of the fleet with f1 on
    lyapunov_nn: a user can try a new law on a field day's logs. The replayed plant drives
    another path than the recorded one: it is a what-if, and does not reproduce the log."""
    result = replay_plant.run(replay.load(fleet_log, "f1"), "lyapunov_nn")
    sc = scenario.load(FULLSTACK)
    followers = [dataclasses.replace(f, controller="lyapunov_nn", gains=FORMATION_CONTROLLERS["lyapunov_nn"].Gains())
                 if f.name == "f1" else f for f in sc.followers]
    run = sim.run(dataclasses.replace(sc, duration_s=20.0, followers=followers))
    figures = run.result["followers"][0]
    assert result["controller"] == figures["controller"] == "lyapunov_nn"
    assert result["converged"] and figures["converged"]
    assert result["separation_error_rms_settled_m"] == pytest.approx(figures["separation_error_rms_settled_m"], rel=0.5,
                                                                     abs=0.005)
    assert replay_plant.reproduces(result) is False, result
    assert result["pose_error_vs_truth_rms_m"] > 2 * replay_plant.REPRODUCE_POSITION_M


def test_a_replay_with_another_gain_does_not_reproduce_the_log(fleet_log):
    """The same law with another gain drives the plant off the recorded path."""
    result = replay_plant.run(replay.load(fleet_log, "f1"), overrides={"SDRE_ALPHA": 2.0})
    assert replay_plant.reproduces(result) is False, result


def test_a_log_of_several_runs_replays_one_run(fleet_log, tmp_path):
    """A robot's log holds every boot: the replay takes one (the last by default), not a mix."""
    both = tmp_path / "log"
    both.mkdir()
    for segment in fleet_log.glob("f1.*.mcap"):
        (both / segment.name).write_bytes(segment.read_bytes())
    sc = dataclasses.replace(scenario.load(FULLSTACK), duration_s=5.0)
    sim.run(sc, record_dir=both)                          # a second run appended to f1's log
    first, last = replay.load(both, "f1", run=0), replay.load(both, "f1")
    assert first.runs == last.runs == 2
    assert abs(len(first.commands) - 1000) <= 1 and abs(len(last.commands) - 250) <= 1
    for log in (first, last):
        out = replay.report(replay.run(log))
        assert out["commands_identical"] == out["commands_total"] == len(log.commands)
    with pytest.raises(replay.ReplayError, match="2 run"):
        replay.load(both, "f1", run=2)


def test_closed_loop_replay_needs_a_follower(fleet_log):
    with pytest.raises(replay.ReplayError, match="follower"):
        replay_plant.run(replay.load(fleet_log, "leader"))


# -- real recordings ------------------------------------------------------------------------------

from firmware_py.hil.data.datasets import DATA

needs_data = pytest.mark.skipif(not (DATA / "comma2k19-example").is_dir(),
                                reason=f"the real recordings are not at {DATA}")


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


def test_a_second_import_into_the_same_folder_is_refused_unless_replaced(tmp_path, capsys):
    from firmware_py.tools.cli import main
    first = importers.import_dataset("f1tenth", tmp_path, "DS1")
    size = first.stat().st_size
    with pytest.raises(ValueError, match="holds a log of 'f1tenth-DS1' already"):
        importers.import_dataset("f1tenth", tmp_path, "DS1")
    assert [p.name for p in tmp_path.iterdir()] == [first.name] and first.stat().st_size == size
    assert main(["import", "f1tenth", str(tmp_path), "--replace"]) == 0
    assert [p.name for p in tmp_path.iterdir()] == [first.name] and first.stat().st_size == size
    capsys.readouterr()
    # its replay has no commands to compare, and says so; its plot is the recording's true pose
    assert main(["replay", str(tmp_path), "--result", str(tmp_path.parent / "r.json"), "--no-progress"]) == 0
    out = capsys.readouterr().out
    assert "no drive commands to compare (an imported recording)" in out and "0 of 0" not in out
    assert main(["log", "plot", str(tmp_path), "--out", str(tmp_path.parent / "plots")]) == 0
    assert {p.name for p in (tmp_path.parent / "plots").iterdir()} == {"f1tenth-DS1_track.png", "f1tenth-DS1_speed.png"}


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
        assert f["separation_error_vs_leader_estimate_rms_last_quarter_m"] < 0.06     # what the follower is told
        assert f["separation_error_rms_last_quarter_m"] < 1.0                          # the truth (the leader's GPS error)


# -- a real-time log through the plant ---------------------------------------------------------

@pytest.fixture(scope="module")
def realtime_log(tmp_path_factory) -> Path:
    """20 s of the demo fleet in real time, a process per robot, recorded."""
    out = tmp_path_factory.mktemp("rt")
    sc = dataclasses.replace(scenario.load(FULLSTACK), duration_s=20.0)
    run = sim.run(sc, realtime=True, run_dir=out / "run", record_dir=out / "log")
    assert run.aborted is None
    (out / "result.json").write_text(json.dumps(run.result, default=str))
    return out / "log"


@pytest.fixture(scope="module")
def more_realtime_logs(tmp_path_factory) -> dict[str, Path]:
    """Two more real-time runs of the demo fleet, 8 s each: one as the others, one with a CPU hog
    on every core beside it (the robots then overrun their deadlines)."""
    import os
    import subprocess
    import sys
    out = tmp_path_factory.mktemp("rt-more")
    sc = dataclasses.replace(scenario.load(FULLSTACK), duration_s=8.0)
    logs = {}
    for name in ("second", "hog"):
        hogs = [subprocess.Popen([sys.executable, "-c", "while True: pass"]) for _ in range(os.cpu_count() or 2)] \
            if name == "hog" else []
        try:
            run = sim.run(sc, realtime=True, run_dir=out / name / "run", record_dir=out / name / "log")
        finally:
            for h in hogs:
                h.kill()
                h.wait()
        assert run.aborted is None
        logs[name] = out / name / "log"
        (out / name / "result.json").write_text(json.dumps(run.result, default=str))
    return logs


@pytest.mark.xfail(strict=False, reason="seen to diverge at one robot's 22nd control tick (about 0.5 s after start, the "
                                        "fourth digit of one command) in some runs beside another test process, and "
                                        "bit-identical in the rest and alone: an input the live run had that the log "
                                        "does not hold, not yet found")
@pytest.mark.parametrize("which", ["first", "second", "hog"])
def test_every_robots_real_time_log_replays_bit_identical(realtime_log, more_realtime_logs, which):
    """Open loop, every command of every robot, as a one-process log does; also the run with a
    CPU hog beside it, whose robots overran."""
    log_dir = realtime_log if which == "first" else more_realtime_logs[which]
    for robot in ("leader", "f1", "f2"):
        log = replay.load(log_dir, robot)
        result = replay.report(replay.run(log))
        assert result["commands_total"] > 300 and result["commands_identical"] == result["commands_total"], \
            (which, robot, result.get("first_divergence"))
    if which == "hog":
        robots = json.loads((log_dir.parent / "result.json").read_text())["robots"]
        assert any(r["runtime"]["loop"]["sensors"]["overruns"] for r in robots.values())      # it did overrun


@pytest.mark.xfail(strict=False, reason="a real-time log's commands reach the live plant when they are written, "
                                        "after the task's time; the replay applies them at the task's time, so under "
                                        "load the replayed plant leaves the 20 mm bound (measured 27 mm); the log does "
                                        "not yet hold the write instant")
def test_a_real_time_log_replays_through_the_plant_on_its_recorded_path(realtime_log):
    """The same controller: the replayed plant keeps within the trajectory bound of the truth."""
    result = replay_plant.run(replay.load(realtime_log, "f1"))
    assert replay_plant.reproduces(result), {k: result[k] for k in ("pose_error_vs_truth_rms_m",
                                                                    "heading_error_vs_truth_rms_deg", "aborted")}


def test_a_real_time_log_replayed_with_another_law_leaves_the_recorded_path(realtime_log):
    result = replay_plant.run(replay.load(realtime_log, "f1"), "backstepping_nn")
    assert result["aborted"] is None and replay_plant.reproduces(result) is False, result["pose_error_vs_truth_rms_m"]


def test_robots_report_their_imu_samples_age_at_control_in_both_stacks(fleet_log, realtime_log):
    """Each robot's control ticks have their own phase behind the MNAV's frames, in one process
    (each robot booted at its own instant) and in real time (each robot process at its own
    start): the newest IMU sample's age spreads over the 20 ms frame period."""
    for log_dir in (fleet_log, realtime_log):
        robots = json.loads((log_dir.parent / "result.json").read_text())["robots"]
        ages = {name: r["runtime"]["imu_age_at_control_us"] for name, r in robots.items()}
        assert all(0 <= a["p50"] <= 25_000 and a["p50"] <= a["p99"] for a in ages.values()), ages
    one = json.loads((fleet_log.parent / "result.json").read_text())["robots"]
    assert len({round(r["runtime"]["imu_age_at_control_us"]["p50"], -3) for r in one.values()}) > 1   # own phases


def _damaged_copy(fleet_log: Path, to: Path, robot: str = "f1", truncate: bool = False) -> Path:
    """The fleet's log copied, one chunk in the middle of ``robot``'s segment damaged (a flipped
    byte), or the segment cut in half (``truncate``)."""
    import shutil
    from firmware_py.onboard.recorder.reader import read_log
    shutil.copytree(fleet_log, to)
    segment = next(to.glob(f"{robot}.00000.mcap"))
    data = bytearray(segment.read_bytes())
    if truncate:
        segment.write_bytes(bytes(data[: len(data) // 2]))
        return to
    chunks = sorted({r.offset for r in read_log(segment)})
    data[chunks[len(chunks) // 2] + 200] ^= 0xFF
    segment.write_bytes(bytes(data))
    return to


def test_every_replay_path_says_a_log_is_damaged(fleet_log, tmp_path, capsys):
    from firmware_py.tools.cli import main
    bad = _damaged_copy(fleet_log, tmp_path / "bad")
    out = tmp_path / "r.json"
    # open loop: replays what is readable, and says what it left out
    assert main(["replay", str(bad), "--robot", "f1", "--result", str(out), "--no-progress"]) == 0
    assert "f1: the log is damaged: 1 damaged record(s) skipped" in capsys.readouterr().err
    assert json.loads(out.read_text())["log"]["corrupt_records"] == 1
    # through the plant: refused, its own status, no figures
    out.unlink()
    assert main(["replay", str(bad), "--robot", "f1", "--through-plant", "--result", str(out), "--no-progress"]) == 4
    captured = capsys.readouterr()
    assert "1 damaged record(s) skipped" in captured.err and "--accept-damage" in captured.err
    assert "RMS" not in captured.out and not out.exists()
    # ... unless accepted: the figures then come with the damage beside them
    assert main(["replay", str(bad), "--robot", "f1", "--through-plant", "--accept-damage", "--result", str(out),
                 "--no-progress"]) == 0
    assert "damaged" in capsys.readouterr().err and json.loads(out.read_text())["log_damage"]["log"]["corrupt_records"] == 1
    # a torn tail only shortens the replay: it runs, and says so
    torn = _damaged_copy(fleet_log, tmp_path / "torn", truncate=True)
    assert main(["replay", str(torn), "--robot", "f1", "--through-plant", "--result", str(out), "--no-progress"]) == 0
    assert "torn tail" in capsys.readouterr().err and json.loads(out.read_text())["log_damage"]["log"]["torn_tail"]


def test_a_plant_whose_arithmetic_fails_ends_the_replay_as_a_runaway(fleet_log, tmp_path, capsys, monkeypatch):
    """A math error inside the simulated plant (a domain error, an overflow) is the plant
    running away: the documented exit status 3 with the reason, not an error naming nothing."""
    from firmware_py.hil.world import plant as plant_model
    from firmware_py.tools.cli import main
    real = plant_model.integrate
    calls = {"n": 0}

    def failing(*args, **kwargs):
        calls["n"] += 1
        if calls["n"] > 200:
            raise ValueError("math domain error")
        return real(*args, **kwargs)
    monkeypatch.setattr(plant_model, "integrate", failing)
    out = tmp_path / "r.json"
    assert main(["replay", str(fleet_log), "--robot", "f1", "--through-plant", "--result", str(out),
                 "--no-progress"]) == 3
    assert "the simulated plant ran away (math domain error)" in capsys.readouterr().err
    assert json.loads(out.read_text())["aborted"]["reason"].startswith("the simulated plant ran away")
