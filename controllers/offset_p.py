"""Baseline: the ArduPilot Rover follow-mode law, so every thesis controller is compared
against what users have today.

    desired velocity = target velocity + FOLL_POS_P x (offset point - own position)
    desired heading  = direction of the desired velocity; desired speed = its length
    below ``min_speed_mps`` the rover stops (ArduPilot stops when the desired speed is zero)

The offset point is the desired follower CG of the thesis formation (eqs 46-47), or the
desired front point for ``formation = "front_point"`` (then the follower's own front point
is driven there). The target velocity is the followed robot's CG velocity, as its
GLOBAL_POSITION_INT reports it -- not the velocity of the offset point, which is why this
law carries a steady error of (velocity difference) / FOLL_POS_P on any turn.

Heading is held by a P law on yaw rate (ATC_STR_ANG_P-like, limited), turned into a
steering angle with (74) at the current speed; speed and steering are tracked by
``speed_steer`` (a speed PI with the integral taking up friction, and the lag inverse).
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field

import numpy as np

from firmware_py.controllers import speed_steer
from firmware_py.controllers.api import FollowerParams, StepResult, check_signs, tick_timing
from firmware_py.controllers.geometry import desired_front_point, desired_pose, front_point
from firmware_py.kernel.angles import wrap_angle
from firmware_py.controllers.vehicle import clip, steering_for_yaw_rate
from firmware_py.kernel.messages import DriveCommand, FormationSetpoint, LeaderState, VehicleState

NAME = "offset_p"
PARAM_PREFIX = "OFFP_"   # its parameters over MAVLink: OFFP_<GAIN>
WIRE_INDEX = 4          # FOLL_CTRL and MAV_CMD_USER_2 param1 name it by this number
N_NOISE_INPUTS = 0      # no neural network: the thesis input-noise test does not apply


@dataclass(frozen=True)
class Gains:
    pos_p_per_s: float = 0.1            # ArduPilot FOLL_POS_P default
    heading_p_per_s: float = 2.0        # yaw rate per heading error
    yaw_rate_limit_radps: float = 1.0
    min_speed_mps: float = 0.1          # stop below this desired speed
    max_speed_mps: float = 10.0
    tracker: speed_steer.SpeedSteerGains = field(default_factory=speed_steer.SpeedSteerGains)

    def validate(self) -> None:
        check_signs(self, ("pos_p_per_s", "heading_p_per_s", "yaw_rate_limit_radps", "min_speed_mps",
                           "max_speed_mps"))


@dataclass(frozen=True)
class Memory:
    tracker: speed_steer.SpeedSteerMemory = speed_steer.SpeedSteerMemory()
    t_us: int | None = None


def check(params: FollowerParams[Gains]) -> None:
    """Refuse gains this robot cannot use (ValueError naming the gain)."""
    params.gains.validate()


def init(params: FollowerParams[Gains], seed: int | tuple[int, ...]) -> Memory:
    check(params)
    return Memory()


def step(follower: VehicleState, leader: LeaderState, setpoint: FormationSetpoint,
         params: FollowerParams[Gains], memory: Memory, noise: np.ndarray | None = None) -> StepResult:
    g = params.gains
    model = params.model
    d = model.d_m
    dt = tick_timing(follower.t_us, memory.t_us, params.nominal_dt_s).dt_s   # bounded after a gap
    if params.formation == "front_point":
        tx, ty = desired_front_point(leader.x_m, leader.y_m, leader.heading_rad,
                                     setpoint.separation_m, setpoint.bearing_rad, d)
        ox, oy = front_point(follower.x_m, follower.y_m, follower.heading_rad, d)
    else:
        tx, ty, _ = desired_pose(leader.x_m, leader.y_m, leader.heading_rad,
                                 setpoint.separation_m, setpoint.bearing_rad, d)
        ox, oy = follower.x_m, follower.y_m
    th_l = leader.heading_rad
    c_l, s_l = math.cos(th_l), math.sin(th_l)
    # the leader's CG velocity (30): v_L along its heading plus d w_L sideways
    vx = leader.speed_mps * c_l - d * leader.yaw_rate_radps * s_l + g.pos_p_per_s * (tx - ox)
    vy = leader.speed_mps * s_l + d * leader.yaw_rate_radps * c_l + g.pos_p_per_s * (ty - oy)
    speed_d = min(math.hypot(vx, vy), g.max_speed_mps)
    tracker = memory.tracker
    if speed_d < g.min_speed_mps:
        # stop: brake, wheels straight, no friction integral held at standstill
        v_d, phi_d, heading_err, tracker = 0.0, 0.0, 0.0, speed_steer.SpeedSteerMemory()
    else:
        heading_err = wrap_angle(math.atan2(vy, vx) - follower.heading_rad)
        w_d = clip(g.heading_p_per_s * heading_err, g.yaw_rate_limit_radps)
        v_d = speed_d
        phi_d = steering_for_yaw_rate(w_d, follower.speed_mps, model, g.min_speed_mps)
    tau, u, tracker = speed_steer.track(v_d, 0.0, phi_d, follower.speed_mps, follower.steer_rad,
                                        model, g.tracker, tracker, dt)
    internals = {"v_d_mps": v_d, "phi_d_rad": phi_d, "heading_error_rad": heading_err,
                 "offset_error_m": math.hypot(tx - ox, ty - oy)}
    return StepResult(DriveCommand(follower.t_us, tau, u), Memory(tracker, follower.t_us), internals)
