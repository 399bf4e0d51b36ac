"""A tiny formation controller: the example of docs/controllers.md, "Adding a controller" (the test
tests/test_adding_a_controller.py installs it as ``firmware_py.controllers.example_p``).

It drives its CG toward the moving desired CG of the thesis formation: a desired velocity of
the followed robot's own plus ``k_pos_per_s`` times the offset, a heading held by a P law on
yaw rate, speed and steering tracked by the shared ``speed_steer`` tracker."""

from __future__ import annotations

import math
from dataclasses import dataclass, field

import numpy as np

from firmware_py.controllers import speed_steer
from firmware_py.controllers.api import FollowerParams, StepResult, check_signs, tick_timing
from firmware_py.controllers.geometry import desired_pose
from firmware_py.controllers.vehicle import clip, steering_for_yaw_rate
from firmware_py.kernel.angles import wrap_angle
from firmware_py.kernel.messages import DriveCommand, FormationSetpoint, LeaderState, VehicleState

NAME = "example_p"           # the scenario's and the config's `controller`
PARAM_PREFIX = "EXP_"        # its MAVLink parameters: EXP_<GAIN>
WIRE_INDEX = 6               # FOLL_CTRL's number for it: the next free one
N_NOISE_INPUTS = 0           # no neural network


@dataclass(frozen=True)
class Gains:
    k_pos_per_s: float = 0.3
    k_head_per_s: float = 2.0
    tracker: speed_steer.SpeedSteerGains = field(default_factory=speed_steer.SpeedSteerGains)

    def validate(self) -> None:
        check_signs(self, ("k_pos_per_s", "k_head_per_s"))


@dataclass(frozen=True)
class Memory:
    tracker: speed_steer.SpeedSteerMemory = speed_steer.SpeedSteerMemory()
    t_us: int | None = None


def check(params: FollowerParams[Gains]) -> None:
    params.gains.validate()


def init(params: FollowerParams[Gains], seed: int | tuple[int, ...]) -> Memory:
    check(params)
    return Memory()


def step(follower: VehicleState, leader: LeaderState, setpoint: FormationSetpoint,
         params: FollowerParams[Gains], memory: Memory, noise: np.ndarray | None = None) -> StepResult:
    g, model = params.gains, params.model
    dt = tick_timing(follower.t_us, memory.t_us, params.nominal_dt_s).dt_s
    tx, ty, _ = desired_pose(leader.x_m, leader.y_m, leader.heading_rad, setpoint.separation_m,
                             setpoint.bearing_rad, model.d_m)
    c, s = math.cos(leader.heading_rad), math.sin(leader.heading_rad)
    vx = leader.speed_mps * c - model.d_m * leader.yaw_rate_radps * s + g.k_pos_per_s * (tx - follower.x_m)
    vy = leader.speed_mps * s + model.d_m * leader.yaw_rate_radps * c + g.k_pos_per_s * (ty - follower.y_m)
    heading_error = wrap_angle(math.atan2(vy, vx) - follower.heading_rad)
    w_d = clip(g.k_head_per_s * heading_error, 1.0)
    phi_d = steering_for_yaw_rate(w_d, follower.speed_mps, model, 0.1)
    tau, u, tracker = speed_steer.track(math.hypot(vx, vy), 0.0, phi_d, follower.speed_mps, follower.steer_rad,
                                        model, g.tracker, memory.tracker, dt)
    return StepResult(DriveCommand(follower.t_us, tau, u), Memory(tracker, follower.t_us),
                      {"heading_error_rad": heading_error})
