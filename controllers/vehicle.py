"""What a controller knows about the robot it drives: the nominal model and the limits.

The friction forces are deliberately absent: they are what the thesis controllers must
cope with without knowing them (the neural networks learn them, the baselines integrate).
"""

from __future__ import annotations

import math
from firmware_py.kernel import thesis_robot
from dataclasses import dataclass


@dataclass(frozen=True, slots=True)
class VehicleModel:
    mass_kg: float = thesis_robot.MASS_KG
    length_m: float = thesis_robot.LENGTH_M           # L; the CG sits at L/2 (a = b = d)
    wheel_radius_m: float = thesis_robot.WHEEL_RADIUS_M
    steer_tau_s: float = thesis_robot.STEER_TAU_S            # steering lag, eq (23)
    steer_limit_rad: float = thesis_robot.STEER_LIMIT_RAD
    drive_torque_limit_n_m: float = thesis_robot.DRIVE_TORQUE_LIMIT_N_M

    @property
    def d_m(self) -> float:
        return 0.5 * self.length_m


def clip(value: float, limit: float) -> float:
    """Clip to [-limit, limit]; NaN passes through (callers check finiteness separately)."""
    if value > limit:
        return limit
    if value < -limit:
        return -limit
    return value


def steering_for_yaw_rate(yaw_rate_radps: float, speed_mps: float, model: VehicleModel,
                          min_speed_mps: float) -> float:
    """Steering angle that gives a yaw rate at a speed, eq (74): phi = atan(w L / v).

    The speed is kept at least ``min_speed_mps`` away from zero (with its sign), so a
    standing robot asks for a bounded angle; the result is clipped to the steering limit.
    """
    v = speed_mps if abs(speed_mps) >= min_speed_mps else math.copysign(min_speed_mps, speed_mps)
    return clip(math.atan(yaw_rate_radps * model.length_m / v), model.steer_limit_rad)
