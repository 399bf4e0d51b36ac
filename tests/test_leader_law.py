"""The leader's tracking law against a plant it does not know: three times the friction its
robot is configured with, the drive torque capped by the command guard."""

import dataclasses
import math

from firmware_py.controllers import leader as leader_law
from firmware_py.controllers import trajectories
from firmware_py.hil.world import plant
from firmware_py.kernel import thesis_robot
from firmware_py.kernel.messages import VehicleState
from firmware_py.onboard.modes import FailsafeConfig
from firmware_py.onboard.robot import RobotSpec

DT_S = 0.02


def fly(model, cut_n_m: float, gains: leader_law.LeaderGains, friction_scale: float, duration_s: float = 60.0):
    """The leader law on ``model``, starting at rest, driving the thesis plant with
    ``friction_scale`` times its friction, its torque cut at ``cut_n_m`` (the guard);
    (peak speed, final along-track error to the reference) of the run."""
    body = plant.PlantParams()
    world = dataclasses.replace(body, friction_rear_n=body.friction_rear_n * friction_scale,
                                friction_front_n=body.friction_front_n * friction_scale,
                                friction_lateral_n=body.friction_lateral_n * friction_scale)
    traj = trajectories.build("circle", 0.0, 0.0, 0.0, 5.0, radius_m=60.0)
    state = plant.start_state(0.0, 0.0, 0.0, 0.0, 0.0, world)
    memory, peak, e_x = leader_law.LeaderMemory(), 0.0, math.nan
    for k in range(int(duration_s / DT_S)):
        x, y, th, v, phi = state
        own = VehicleState(k * 20_000, x, y, th, v, phi, plant.yaw_rate(state, world))
        out = leader_law.step(own, traj.reference(k * DT_S, model.steer_tau_s), model, gains, memory)
        memory, e_x = out.memory, out.internals["e_x_m"]
        tau = min(max(out.command.tau_drive_n_m, -cut_n_m), cut_n_m)
        state = plant.integrate(state, tau, out.command.steer_cmd_rad, world, 0.001, 20)
        peak = max(peak, state[3])
    return peak, e_x


def capped_spec() -> RobotSpec:
    return RobotSpec("l", 1, "leader", plant.PlantParams().nominal_model(), failsafe=FailsafeConfig(max_accel_mps2=15.0))


def test_the_laws_torque_limit_is_the_guards_acceleration_cap():
    spec = capped_spec()
    m = spec.model
    rolling_n = thesis_robot.FRICTION_REAR_N + thesis_robot.FRICTION_FRONT_N
    assert spec.law_model.drive_torque_limit_n_m == m.wheel_radius_m * (m.mass_kg * 15.0 + rolling_n)
    assert RobotSpec("l", 1, "leader", m).law_model is m            # no cap: the vehicle's own limit


def test_a_leader_slowed_by_unknown_friction_catches_up_at_a_bounded_speed():
    """Starting at rest behind a reference already at 5 m/s, against three times its nominal
    friction, its torque at the guard's cap: the leader closes the gap at most
    ``catchup_mps`` faster than the reference and is on it within a minute; with the
    catch-up unbounded (Kanayama's k_x e_x as printed) it races to 7 m/s."""
    spec = capped_spec()
    cut = spec.law_model.drive_torque_limit_n_m
    peak, e_x = fly(spec.law_model, cut, spec.leader_gains, 3.0)
    assert peak <= 5.0 + spec.leader_gains.catchup_mps + 0.1
    assert abs(e_x) < 0.01
    unbounded = dataclasses.replace(spec.leader_gains, catchup_mps=math.inf)
    peak_unbounded, _ = fly(spec.law_model, cut, unbounded, 3.0)
    assert peak_unbounded > peak + 1.0
