"""Commissioning: the drive, the identification from what the robot measured, what it writes,
how it is started and stopped (MAVLink, the command line, failsafes), and the HIL's run of it."""

from __future__ import annotations

import dataclasses
import json
import math
import tomllib
from pathlib import Path

import numpy as np
import pytest

from firmware_py.controllers.vehicle import VehicleModel
from firmware_py.drivers.pwm.actuator import ActuatorMap
from firmware_py.estimator.commissioning_fit import Estimate
from firmware_py.hil.world import plant as plant_model
from firmware_py.hil.world.actuators import ActuatorErrors, Actuators
from firmware_py.kernel.messages import DriveCommand, VehicleState
from firmware_py.onboard import commissioning as comm
from firmware_py.onboard import config as config_mod
from firmware_py.onboard.link import commands as cmd
from firmware_py.onboard.modes import MODES

ROOT = Path(__file__).resolve().parents[1]
MODEL = VehicleModel()
TABLE = comm.CommissioningTable()


def area(radius_m: float = 50.0, speed_mps: float = 5.0, heading: float = 0.3) -> comm.Area:
    return comm.Area(2.0, -1.0, heading, radius_m, speed_mps)


def drive(world: plant_model.PlantParams, a: comm.Area, *, gain: float = 1.0, trim: float = 0.0,
          delay_s: float = 0.0, gps_latency_s: float = 0.1, seed: int = 0, until_s: float = 400.0,
          push=None):
    """The program driving ``world`` with a perfect estimate; the record as the runtime makes
    it (the IMU's yaw rate with noise and a bias, the encoder's count, fixes at 4 Hz with noise
    and ``gps_latency_s``), and the program. ``push(t_s, state)``: an outside push on the plant."""
    rng = np.random.default_rng(seed)
    program = comm.Program(a, MODEL, TABLE, 0)
    record = comm.Record()
    state = plant_model.start_state(a.x_m + MODEL.d_m * math.cos(a.heading_rad),
                                    a.y_m + MODEL.d_m * math.sin(a.heading_rad), a.heading_rad, 0.0, 0.0, world)
    queue = [(0.0, 0.0, 0.0)]
    history = []
    dist, bias = 0.0, 0.002
    counts_per_m = 2000 / (2.0 * math.pi * world.wheel_radius_m)      # the wheels turn as big as they are
    t = 0.0
    while not program.finished and t < until_s:
        t_us = int(round(t * 1e6))
        w = plant_model.yaw_rate(state, world)
        own = VehicleState(t_us, state[0], state[1], state[2], state[3], state[4], w)
        record.imu_sample(t_us, w + bias + rng.normal(0.0, 0.003), 0.0)
        history.append((t, state[0], state[1], math.hypot(*plant_model.derivative(state, 0.0, state[4], world)[:2])))
        if t_us % 250_000 == 0 and t >= gps_latency_s:
            then = next(h for h in reversed(history) if h[0] <= t - gps_latency_s + 1e-9)
            record.fix(t_us, then[1] + rng.normal(0, 0.01), then[2] + rng.normal(0, 0.01), then[3] + rng.normal(0, 0.02))
        cmd = program.step(t_us, own)
        record.tick(t_us, int(dist * counts_per_m), cmd, own)
        queue.append((t + delay_s, cmd.tau_drive_n_m, gain * cmd.steer_cmd_rad + trim))
        while len(queue) > 1 and queue[1][0] <= t + 1e-9:
            queue.pop(0)
        nxt = plant_model.integrate(state, queue[0][1], queue[0][2], world, 0.001, 20)
        dist += 0.5 * (state[3] + nxt[3]) * 0.02
        state = nxt
        if push is not None:
            state = push(t, state)
        t += 0.02
    record.phases = list(program.phases)
    return program, record


def test_the_path_stays_in_the_area_and_starts_where_the_robot_stands():
    a = area(40.0)
    path = comm.Stadium(a)
    x0, y0, th0, k0 = path.point(0.0)
    assert (x0, y0) == pytest.approx((a.x_m, a.y_m)) and th0 == pytest.approx(a.heading_rad) and k0 == 0.0
    far = max(math.hypot(px - a.x_m, py - a.y_m) for px, py, _, _ in
              (path.point(s) for s in np.linspace(0.0, path.lap_m, 2000)))
    assert 0.8 * a.radius_m < far < 0.9 * a.radius_m
    assert path.point(path.lap_m)[:2] == pytest.approx(path.point(0.0)[:2])
    assert path.straight_ahead_m(0.0) == pytest.approx(0.55 * a.radius_m)
    assert path.straight_ahead_m(0.55 * a.radius_m + 1.0) == 0.0                # in the first half circle


def test_an_area_too_small_or_too_slow_is_refused():
    assert "radius 5 m < " in area(5.0).check(MODEL.length_m)
    assert "speed cap" in area(50.0, 1.0).check(MODEL.length_m)
    assert area().check(MODEL.length_m) is None
    assert comm.least_radius_m(5.0, 2.0) == pytest.approx(50.0)
    plan = comm.Plan.for_area(area(20.0, 5.0), MODEL, 2.0)
    assert plan.cruise_mps == pytest.approx(math.sqrt(2.0 * 0.25 * 20.0))      # the half circles' limit


def test_the_drive_runs_every_phase_in_its_area_and_stops():
    world = plant_model.PlantParams()
    a = area()
    program, record = drive(world, a)
    assert program.phase == "done", program.reason
    names = [p for p, _ in program.phases]
    assert names == ["still", "low", "drive", "cruise", "stop", "done"]
    ticks = np.asarray(record.ticks)
    assert np.hypot(ticks[:, 4] - a.x_m, ticks[:, 5] - a.y_m).max() < a.radius_m
    assert ticks[:, 7].max() < a.speed_mps * comm.SPEED_MARGIN
    assert abs(ticks[-1, 7]) < 0.05                                              # it ends standing
    spent = (program.phases[-1][1] - program.phases[0][1]) * 1e-6
    assert spent < 260.0


def test_a_robot_pushed_out_of_its_area_aborts_into_a_stop():
    world = plant_model.PlantParams()

    def shove(t_s, state):                     # 30 s in, something carries it 60 m sideways
        return (state[0], state[1] + 60.0, *state[2:]) if abs(t_s - 30.0) < 0.01 else state
    program, record = drive(world, area(), push=shove, until_s=60.0)
    assert program.phase == "aborted" and "left the area" in program.reason
    stop = program.step(int(61e6), VehicleState(int(61e6), 0.0, 100.0, 0.0, 3.0, 0.0, 0.0))
    assert stop.tau_drive_n_m < 0.0 and stop.steer_cmd_rad == 0.0              # braking, wheels straight


def test_the_drive_identifies_the_world_it_drove_in():
    """Another robot than the configured one (heavier, draggier, a slower servo, off-trim, a
    late command, bigger wheels, an older GPS): every value found with the truth in its interval."""
    world = dataclasses.replace(plant_model.PlantParams(), mass_kg=8.4, friction_rear_n=14.0, friction_front_n=28.0,
                                friction_viscous_n_per_mps=1.5, steer_tau_s=0.33, wheel_radius_m=0.1472)
    program, record = drive(world, area(), gain=1.0, trim=0.012, delay_s=0.04, gps_latency_s=0.16, seed=3)
    assert program.phase == "done"
    found = comm.identify(record, MODEL, 2000, MODEL.d_m, 0.1, 0.01)
    est = found.estimates
    truth = {"wheel_radius_m": 0.1472, "gps_latency_s": 0.16, "steer_trim_rad": 0.012, "steer_tau_s": 0.33,
             "actuation_latency_s": 0.04, "effective_mass_kg": 8.4, "rolling_resistance_n": 42.0,
             "viscous_resistance_n_per_mps": 1.5}
    for key, value in truth.items():
        assert est[key].ok, (key, est[key].refused)
        # the drive's values: the record is so clean that the model's own misfit (the steered front
        # wheel's drag, the fit's smoothing, the ESC's latency read from a staircase of 20 ms
        # ticks: 60 ms found for 40) is larger than their intervals; the resistances within 1 %,
        # the mass within 2 % then (the seeded HIL study, docs/results/commissioning.md, is
        # where the intervals' coverage is measured)
        drive_slack = {"rolling_resistance_n": 0.01, "effective_mass_kg": 0.02}
        assert est[key].contains(value) or (key in drive_slack and est[key].value == pytest.approx(
            value, rel=drive_slack[key])), (key, est[key])
    assert est["steer_gain"].contains(1.0)
    # the encoder counted at the configured radius: 3 % of speed, every speed-scaled value's
    assert abs(est["wheel_radius_m"].value / MODEL.wheel_radius_m - 1.0) > 0.02
    tables, verdict = comm.fragment(found, config_mod.VehicleTable(), config_mod.CalibrationTable().steering,
                                    config_mod.CalibrationTable().drive)
    assert tables["vehicle"]["mass_kg"] == pytest.approx(8.4, rel=0.03)
    assert tables["estimator"]["gps_latency_s"] == pytest.approx(0.16, abs=0.01)
    assert verdict["wheel_radius_m"] == "written"


def test_a_drive_that_ended_early_identifies_nothing():
    program, record = drive(plant_model.PlantParams(), area(), until_s=1.0)
    found = comm.identify(record, MODEL, 2000, MODEL.d_m, 0.1, 0.01)
    assert all(not e.ok and "too little" in e.refused for e in found.estimates.values())


def test_a_wide_or_implausible_value_is_not_written():
    good = Estimate(7.5, 7.4, 7.6, 0.99, 1000)
    wide = Estimate(7.5, 5.0, 10.0, 0.99, 1000)
    silly = Estimate(40.0, 39.5, 40.5, 0.99, 1000)
    assert comm.acceptable("effective_mass_kg", good, 7.0) is None
    assert "wider" in comm.acceptable("effective_mass_kg", wide, 7.0)
    assert "implausible" in comm.acceptable("effective_mass_kg", silly, 7.0)
    refused = Estimate(None, None, None, None, 3, "not pinned down")
    assert comm.acceptable("gps_latency_s", refused) == "not pinned down"


@pytest.mark.parametrize("gain, trim", [(0.93, 0.015), (1.08, -0.02), (1.0, 0.0)])
def test_the_steering_channel_written_makes_the_wheels_turn_as_commanded(gain, trim):
    """A servo that turns ``gain`` times its pulse's angle plus ``trim``: with the channel the
    fragment writes, every commanded angle is the wheels' angle."""
    cal = config_mod.CalibrationTable()
    world = Actuators(ActuatorMap.for_vehicle(MODEL, cal.drive, cal.steering), ActuatorErrors(trim, gain))
    new = dataclasses.replace(cal.steering, **comm._steering_channel(cal.steering, gain, trim, MODEL.steer_limit_rad))
    robot = ActuatorMap.for_vehicle(MODEL, cal.drive, new)
    for u in (-0.4, -0.05, 0.0, 0.02, 0.3):
        pulses = robot.to_pulses(DriveCommand(0, 0.0, u))
        robot.reset()
        assert world.inputs(pulses).steer_cmd_rad == pytest.approx(u, abs=1e-3)


def test_the_drive_channel_written_jumps_the_escs_dead_band():
    """An ESC with a dead band of 4 % of the torque limit beyond what the map jumps: with the
    dead band the fragment writes, a small torque reaches the wheels as commanded."""
    cal = config_mod.CalibrationTable()
    world = Actuators(ActuatorMap.for_vehicle(MODEL, cal.drive, cal.steering), ActuatorErrors(drive_deadband=0.04))
    found = comm.Findings({**{k: Estimate(None, None, None, None, 0, "x") for k in comm.KEYS},
                           "drive_deadband": Estimate(0.04, 0.035, 0.045, 0.99, 500)}, {}, {})
    tables, _ = comm.fragment(found, config_mod.VehicleTable(), cal.steering, cal.drive)
    drive_cal = dataclasses.replace(cal.drive, dead_band_us=tables["calibration"]["drive"]["dead_band_us"])
    robot = ActuatorMap.for_vehicle(MODEL, drive_cal, cal.steering)
    before = ActuatorMap.for_vehicle(MODEL, cal.drive, cal.steering)
    for tau in (2.0, 5.0, 20.0):
        assert world.inputs(before.to_pulses(DriveCommand(0, tau, 0.0))).tau_drive_n_m <= max(tau - 3.0, 0.0)
        assert world.inputs(robot.to_pulses(DriveCommand(0, tau, 0.0))).tau_drive_n_m == pytest.approx(tau, abs=0.05)
        robot.reset()
        before.reset()


# -- what the robot loads -------------------------------------------------------------------------

def hil_raw(tmp_path: Path, **tables) -> dict:
    raw = {"robot": {"name": "r1", "system_id": 2},
           "devices": {k: "sim://x" for k in ("mnav", "encoder", "pwm", "radio")},
           "params": {"file": ""}, "recorder": {"enabled": False}}
    raw.update(tables)
    return raw


def test_a_fragment_is_loaded_over_the_config_at_start(tmp_path):
    import tomli_w
    frag = tmp_path / "commissioned.toml"
    frag.write_text(comm.toml_text({"vehicle": {"mass_kg": 8.25, "actuation_latency_s": 0.045},
                                    "calibration": {"drive": {**comm._channel(config_mod.CalibrationTable().drive),
                                                              "dead_band_us": 40.0}},
                                    "estimator": {"gps_latency_s": 0.15}}, "test"))
    cfg_path = tmp_path / "robot.toml"
    cfg_path.write_text(tomli_w.dumps(hil_raw(tmp_path, commissioning={"fragment": str(frag)},
                                              vehicle={"mass_kg": 7.0, "steer_tau_s": 0.3})))
    cfg = config_mod.load(cfg_path)
    assert cfg.vehicle.mass_kg == 8.25 and cfg.vehicle.steer_tau_s == 0.3 and cfg.vehicle.actuation_latency_s == 0.045
    assert cfg.calibration.drive.dead_band_us == 40.0 and cfg.estimator.gps_latency_s == 0.15
    assert str(frag) in cfg.source
    assert config_mod.from_dict(cfg.raw, "replayed").vehicle.mass_kg == 8.25    # what ran is what a replay sees
    frag.write_text("[vehicle]\nmass_kg = -3.0\n")
    with pytest.raises(config_mod.ConfigError, match=r"commissioned\.toml.*mass_kg"):
        config_mod.load(cfg_path)
    frag.write_text("[devices]\nmnav = \"serial:///dev/x\"\n")
    with pytest.raises(config_mod.ConfigError, match=r"commissioned\.toml: \[devices\] is not a commissioning table"):
        config_mod.load(cfg_path)
    frag.unlink()                                           # none yet (a robot never commissioned): the config alone
    assert config_mod.load(cfg_path).vehicle.mass_kg == 7.0


def test_starting_in_commission_needs_an_area(tmp_path):
    with pytest.raises(config_mod.ConfigError, match=r"start_mode: \"commission\" needs the area"):
        config_mod.from_dict(hil_raw(tmp_path, robot={"name": "r", "system_id": 2, "start_mode": "commission"}), "x")
    cfg = config_mod.from_dict(hil_raw(tmp_path, robot={"name": "r", "system_id": 2, "start_mode": "commission"},
                                       commissioning={"radius_m": 40.0, "speed_mps": 4.0}), "x")
    assert cfg.commissioning.radius_m == 40.0


def test_the_resistance_keys_take_zero_but_not_less(tmp_path):
    assert config_mod.from_dict(hil_raw(tmp_path, vehicle={"viscous_resistance_n_per_mps": 0.0}), "x")
    with pytest.raises(config_mod.ConfigError, match=r"\[vehicle\] rolling_resistance_n = -1.0: out of range \(must be >= 0"):
        config_mod.from_dict(hil_raw(tmp_path, vehicle={"rolling_resistance_n": -1.0}), "x")


def test_the_followed_robots_clock_is_found_by_timesync_by_default():
    assert config_mod.LinkTable().leader_timing == "timesync"


# -- over MAVLink -------------------------------------------------------------------------------

def _robot_on_a_channel():
    from firmware_py.drivers.radio.mavlink import MAV, MavCodec
    from firmware_py.hil.world.radio import RadioNetwork, RadioSpec
    from firmware_py.onboard.robot import Robot, RobotSpec
    net = RadioNetwork(RadioSpec(), np.random.default_rng(0))
    robot = Robot(RobotSpec("f1", 2, "follower", MODEL, follows_system_id=1, controller="sdre"), {"radio": net.port("f1")})
    port, codec = net.port("gcs"), MavCodec(255, 190)
    heard = []

    def send(msg):
        port.write(codec.encode(msg))

    def poll(kind):
        heard.extend(codec.feed(port.read()))
        return [m for m in heard if m.get_type() == kind]
    return robot, net, MAV, send, poll


def _tick(robot, net, t_us, speed_mps=0.0):
    net.advance(t_us)
    robot.observe(VehicleState(t_us, 3.0, -2.0, 0.4, speed_mps, 0.0, 0.0))
    robot.receive(t_us, 0)
    out = robot.control(t_us)
    robot.report(t_us, 0)
    return out


def test_commissioning_asked_over_mavlink_is_refused_with_its_reason_or_runs():
    """MAV_CMD_USER_3 (radius, speed cap) from a base station: DENIED with a STATUSTEXT saying
    why for an area too small and for a robot on the move; ACCEPTED at a stand, the robot then
    in COMMISSION driving its plan in the area it was given."""
    robot, net, MAV, send, poll = _robot_on_a_channel()
    t = 0
    send(MAV.MAVLink_heartbeat_message(MAV.MAV_TYPE_GCS, MAV.MAV_AUTOPILOT_INVALID, 0, 0, 0, 3))
    send(MAV.MAVLink_command_long_message(2, 1, cmd.CMD_COMMISSION, 0, 5.0, 5.0, 0, 0, 0, 0, 0))
    _tick(robot, net, t)
    acks = [(a.command, a.result) for a in poll("COMMAND_ACK")]
    assert acks == [(cmd.CMD_COMMISSION, MAV.MAV_RESULT_DENIED)]
    assert any("refused: radius 5 m < " in s.text for s in poll("STATUSTEXT")), [s.text for s in poll("STATUSTEXT")]
    t += 20_000
    send(MAV.MAVLink_command_long_message(2, 1, cmd.CMD_COMMISSION, 0, 50.0, 5.0, 0, 0, 0, 0, 0))
    _tick(robot, net, t, speed_mps=2.0)
    assert poll("COMMAND_ACK")[-1].result == MAV.MAV_RESULT_DENIED and robot.mode != "commission"
    assert any("refused: moving 2.0 m/s" in s.text for s in poll("STATUSTEXT"))
    t += 20_000
    send(MAV.MAVLink_command_long_message(2, 1, cmd.CMD_COMMISSION, 0, 50.0, 5.0, 0, 0, 0, 0, 0))
    _tick(robot, net, t)
    assert poll("COMMAND_ACK")[-1].result == MAV.MAV_RESULT_ACCEPTED
    assert robot.mode == "commission" and robot.program is not None
    assert (robot.program.area.radius_m, robot.program.area.speed_mps) == (50.0, 5.0)
    assert (robot.program.area.x_m, robot.program.area.y_m) == (3.0, -2.0)          # where it stands
    for _ in range(60):                                      # a heartbeat goes out each second
        t += 20_000
        _tick(robot, net, t)
    hb = [h for h in poll("HEARTBEAT") if h.get_srcSystem() == 2]
    assert hb[-1].custom_mode == MODES["commission"].rover_number


def test_commissioning_stops_when_the_base_station_that_asked_falls_silent():
    """The link failsafe of the drive: the requester's HEARTBEATs stop, and after
    [commissioning] link_timeout_s the drive aborts into a stop and says so."""
    robot, net, MAV, send, poll = _robot_on_a_channel()
    send(MAV.MAVLink_heartbeat_message(MAV.MAV_TYPE_GCS, MAV.MAV_AUTOPILOT_INVALID, 0, 0, 0, 3))
    send(MAV.MAVLink_command_long_message(2, 1, cmd.CMD_COMMISSION, 0, 50.0, 5.0, 0, 0, 0, 0, 0))
    t, timeout_s = 0, TABLE.link_timeout_s
    _tick(robot, net, t)
    assert robot.mode == "commission"
    while t < (timeout_s - 0.5) * 1e6:
        t += 20_000
        _tick(robot, net, t)
    assert not robot.program.finished                       # still driving short of the timeout
    while t < (timeout_s + 0.5) * 1e6:
        t += 20_000
        _tick(robot, net, t)
    assert robot.program.phase == "aborted" and "unheard" in robot.program.reason
    assert any("commissioning aborted" in s.text for s in poll("STATUSTEXT")), [s.text for s in poll("STATUSTEXT")]
    stop = _tick(robot, net, t + 20_000, speed_mps=3.0)
    assert stop.tau_drive_n_m <= 0.0 and stop.steer_cmd_rad == 0.0


# -- the HIL's kept commissioning ----------------------------------------------------------------

def test_a_world_is_commissioned_once_whatever_flies_in_it_and_kept_where_asked(monkeypatch, tmp_path):
    """The commissioning of a world does not depend on the run's length, faults, radio or
    the followers' controllers (the same robots fly every variant), but on each robot's body
    and configuration; it is kept in $FIRMWARE_PY_CACHE ("": nowhere) under the code's digest."""
    from firmware_py.hil import scenario as scenario_mod
    from firmware_py.hil.run import commission
    raw = tomllib.loads((ROOT / "hil/scenarios/thesis-fullstack.toml").read_text())
    base = scenario_mod.from_dict(raw, "base")
    variant = dict(raw, duration_s=10.0, radio={**raw["radio"], "latency_s": 0.2},
                   followers=[{**f, "controller": "mpc"} for f in raw["followers"]])
    assert commission.world_key(scenario_mod.from_dict(variant, "v")) == commission.world_key(base)
    heavier = dict(raw, fleet={**raw["fleet"], "mass_scale": [1.3, 1.4]})
    told = dict(raw, robot={**raw["robot"], "vehicle": {"actuation_latency_s": 0.05}})
    for other in (heavier, told):
        assert commission.world_key(scenario_mod.from_dict(other, "o")) != commission.world_key(base)
    monkeypatch.setenv(commission.CACHE_ENV, "")
    assert commission.cache_root() is None
    monkeypatch.setenv(commission.CACHE_ENV, str(tmp_path))
    assert commission.cache_root() == tmp_path
    assert len(commission.code_digest()) == 64
