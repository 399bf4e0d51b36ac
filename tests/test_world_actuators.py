"""The HIL world's ESC and servo: exact without errors; trim, gain, dead band and the servo
frame act as documented; each robot draws its own errors from the scenario's spread."""

from __future__ import annotations

import math

import numpy as np
import pytest

from firmware_py.drivers.pwm.actuator import ActuatorMap, ChannelCalibration
from firmware_py.hil.world.actuators import ActuatorErrors, Actuators, ActuatorSpread
from firmware_py.kernel.messages import DriveCommand

DRIVE = ChannelCalibration(0, 1500.0, 1000.0, 2000.0, 1, 25.0)
STEER = ChannelCalibration(1, 1500.0, 1100.0, 1900.0, 1, 0.0)


def robot_map() -> ActuatorMap:
    return ActuatorMap(DRIVE, STEER, 100.0, 0.6)


def pulses_for(tau: float, steer: float, t_us: int = 0):
    m = robot_map()
    return m.to_pulses(DriveCommand(t_us, tau, steer))


def test_without_errors_the_devices_are_the_exact_inverse_of_the_robots_map():
    dev = Actuators(robot_map())
    for tau, steer in ((0.0, 0.0), (37.5, -0.21), (-100.0, 0.6), (3.0, 0.013)):
        p = pulses_for(tau, steer)
        assert dev.inputs(p) == robot_map().to_command(p)


def test_trim_gain_and_dead_band_act():
    dev = Actuators(robot_map(), ActuatorErrors(steer_trim_rad=0.01, steer_gain=0.9, drive_gain=0.8, drive_deadband=0.05))
    straight = dev.inputs(pulses_for(0.0, 0.0))
    assert straight.steer_cmd_rad == pytest.approx(0.01, abs=1e-9)            # trim: straight is not straight
    assert straight.tau_drive_n_m == 0.0
    turn = dev.inputs(pulses_for(0.0, 0.3))
    assert turn.steer_cmd_rad == pytest.approx(0.9 * 0.3 + 0.01, abs=1e-6)
    assert dev.inputs(pulses_for(4.0, 0.0)).tau_drive_n_m == 0.0               # inside the 5 N m dead band
    assert dev.inputs(pulses_for(52.5, 0.0)).tau_drive_n_m == pytest.approx(0.8 * 50.0, rel=1e-6)
    assert dev.inputs(pulses_for(-100.0, 0.0)).tau_drive_n_m == pytest.approx(-80.0, rel=1e-6)


def test_the_servo_reads_its_pulse_once_per_frame():
    dev = Actuators(robot_map(), ActuatorErrors(servo_frame_s=0.02))
    got = []
    for k, steer in enumerate((0.1, 0.2, 0.3, 0.4, 0.5, 0.6)):             # a new command every 10 ms
        got.append(dev.inputs(pulses_for(0.0, steer, t_us=k * 10_000)).steer_cmd_rad)
    # frames start at 0, 20 and 40 ms: the pulse read then holds for the frame
    assert got == pytest.approx([0.1, 0.1, 0.3, 0.3, 0.5, 0.5], abs=1e-6)


def test_a_pulse_change_inside_the_servos_dead_band_does_not_move_it():
    """4 us of dead band on a 400 us / 0.6 rad servo: 0.006 rad. Steps smaller than that stay
    where the servo last moved; a larger one moves it to the new pulse."""
    dev = Actuators(robot_map(), ActuatorErrors(servo_deadband_us=4.0))
    band = 4.0 * 0.6 / 400.0
    got = [dev.inputs(pulses_for(0.0, steer)).steer_cmd_rad for steer in (0.1, 0.1 + 0.6 * band, 0.1 - 0.6 * band,
                                                                            0.1 + 1.5 * band, 0.1 + 1.2 * band)]
    assert got == pytest.approx([0.1, 0.1, 0.1, 0.1 + 1.5 * band, 0.1 + 1.5 * band], abs=2e-5)
    assert Actuators(robot_map()).inputs(pulses_for(0.0, 0.1 + 0.6 * band)).steer_cmd_rad == \
        pytest.approx(0.1 + 0.6 * band, abs=2e-5)


def test_each_robot_draws_its_own_errors_and_no_spread_draws_nothing():
    spread = ActuatorSpread(steer_trim_rad=0.01, steer_gain_error=0.05, drive_gain_error=0.1, drive_deadband=0.03)
    a, b = (spread.draw(np.random.default_rng(seed)) for seed in (1, 2))
    assert a != b
    for e in (a, b):
        assert abs(e.steer_trim_rad) <= 0.01 and abs(e.steer_gain - 1.0) <= 0.05 and abs(e.drive_gain - 1.0) <= 0.1
        assert e.drive_deadband == 0.03
    rng = np.random.default_rng(3)
    state = rng.bit_generator.state
    assert ActuatorSpread().draw(rng) == ActuatorErrors() and rng.bit_generator.state == state


@pytest.mark.parametrize("bad", [dict(steer_gain=0.0), dict(drive_deadband=1.0), dict(servo_frame_s=-0.02),
                                 dict(steer_trim_rad=math.nan)])
def test_impossible_devices_are_refused(bad):
    with pytest.raises(ValueError):
        ActuatorErrors(**bad)


def test_actuator_errors_act_in_the_full_stack_and_each_robot_has_its_own():
    """40 s of the thesis fleet (one process, rtk, its honest world): with an ESC dead band of
    5 % and the servo's 20 ms frame every follower commands more drive torque to get the same
    push (the dead band acts on its pulses); with exact devices it does not."""
    import dataclasses
    from pathlib import Path
    from firmware_py.hil import scenario
    from firmware_py.hil.run import sim
    sc = dataclasses.replace(scenario.load(Path(__file__).resolve().parents[1] / "hil" / "scenarios" / "thesis-fullstack.toml"),
                             duration_s=40.0)
    def commanded_torque(actuators):
        """Each follower's commanded drive torque (what its map turns into pulses), per tick."""
        taus = {f.name: [] for f in sc.followers}

        def inject(t_us, stack):
            for name, values in taus.items():
                values.append(stack.robots[name].command.tau_drive_n_m)
        run = sim.run(dataclasses.replace(sc, actuators=actuators), inject=inject)
        return run, {name: np.asarray(v) for name, v in taus.items()}

    _, exact = commanded_torque(ActuatorSpread())
    worn_run, worn_tau = commanded_torque(ActuatorSpread(drive_deadband=0.05, servo_frame_s=0.02))
    worn = worn_run.result
    # the followers push through the ESC's 5 N m dead band that their own maps do not know:
    # over the last quarter their mean drive torque command rises by most of it
    for name, tau in exact.items():
        tail = slice(3 * len(tau) // 4, None)
        assert np.mean(worn_tau[name][tail]) - np.mean(tau[tail]) > 2.5
    assert all(f["nonfinite_commands"] == 0 for f in worn["followers"])


def test_each_robot_in_the_fleet_draws_its_own_errors():
    import dataclasses
    from pathlib import Path
    from firmware_py.hil import scenario
    from firmware_py.hil.run.fullstack import FullStack
    from firmware_py.hil.run.sim import system_ids
    sc = scenario.load(Path(__file__).resolve().parents[1] / "hil" / "scenarios" / "thesis-fullstack.toml")
    sc = dataclasses.replace(sc, actuators=ActuatorSpread(steer_trim_rad=0.01, drive_gain_error=0.1))
    stack = FullStack(sc, system_ids(sc))
    try:
        errors = [dev.actuators.errors for dev in stack.fleet.devices.values()]
    finally:
        stack.close()
    assert len(set(errors)) == len(errors) and all(abs(e.steer_trim_rad) <= 0.01 for e in errors)


@pytest.mark.parametrize("table, message", [({"sensors": {"mode": "truth", "gps_profile": None, "gps_epochs": None},
                                              "world": {"clock_offset_s": None, "clock_drift_ppm": None},
                                              "actuators": {"steer_trim_rad": 0.01}}, "ESC and servo"),
                                            ({"actuators": {"drive_deadband": 1.5}}, "drive_deadband"),
                                            ({"actuators": {"servo_deadband_us": -2.0}}, "servo_deadband_us"),
                                            ({"actuators": {"steer_trim": 0.01}}, "steer_trim")])
def test_the_actuators_table_is_checked(table, message, tmp_path):
    import tomllib
    from pathlib import Path
    from firmware_py.hil import scenario
    raw = tomllib.loads((Path(__file__).resolve().parents[1] / "hil" / "scenarios" / "thesis-fullstack.toml").read_text())
    for key, value in table.items():
        raw[key] = {k: v for k, v in {**raw.get(key, {}), **value}.items() if v is not None}
    with pytest.raises(scenario.ScenarioError, match=message):
        scenario.from_dict(raw, "x.toml")
