"""What a controller knows about the robot it drives: the nominal model, its resistance to
motion and the limits.

The resistance (``rolling_resistance_n``: F_uR + F_uF of (75) at straight wheels, split between
the axles as the thesis splits its 10 and 20 N; ``lateral_resistance_n``: F_w;
``viscous_resistance_n_per_mps``: a force growing with the speed) is what a robot's
configuration says of it: the thesis's figures by default, what commissioning measured on a
commissioned robot. The laws that model it (the SDRE family) take it from here; the neural
networks learn what they are not told, the baselines integrate.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

from firmware_py.kernel import thesis_robot
from firmware_py.kernel.angles import wrap_angle
from firmware_py.kernel.messages import VehicleState


@dataclass(frozen=True, slots=True)
class VehicleModel:
    mass_kg: float = thesis_robot.MASS_KG
    length_m: float = thesis_robot.LENGTH_M           # L; the CG sits at L/2 (a = b = d)
    wheel_radius_m: float = thesis_robot.WHEEL_RADIUS_M
    steer_tau_s: float = thesis_robot.STEER_TAU_S            # steering lag, eq (23)
    steer_limit_rad: float = thesis_robot.STEER_LIMIT_RAD
    drive_torque_limit_n_m: float = thesis_robot.DRIVE_TORQUE_LIMIT_N_M
    steer_rate_limit_radps: float = thesis_robot.STEER_RATE_LIMIT_RADPS   # the servo's slew (the guard's)
    rolling_resistance_n: float = thesis_robot.FRICTION_REAR_N + thesis_robot.FRICTION_FRONT_N
    lateral_resistance_n: float = thesis_robot.FRICTION_LATERAL_N
    viscous_resistance_n_per_mps: float = 0.0

    @property
    def d_m(self) -> float:
        return 0.5 * self.length_m

    def axle_resistance_n(self, speed_mps: float = 0.0) -> tuple[float, float]:
        """(F_uR, F_uF): the rolling resistance split between the axles as the thesis's (1 : 2),
        the viscous part at ``speed_mps`` on the rear (driven) axle."""
        share = thesis_robot.FRICTION_REAR_N / (thesis_robot.FRICTION_REAR_N + thesis_robot.FRICTION_FRONT_N)
        viscous = self.viscous_resistance_n_per_mps * abs(speed_mps)
        return share * self.rolling_resistance_n + viscous, (1.0 - share) * self.rolling_resistance_n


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


PREDICTION_STEP_S = 0.005


def predict_state(state: VehicleState, ahead_s: float,
                  steer_cmd_rad: float | tuple[tuple[float, float] | tuple[float, float, float], ...],
                  model: VehicleModel) -> VehicleState:
    """``state`` carried ``ahead_s`` forward on the car-like kinematics: the steering following
    its commands through the first-order lag (eq (23)), the yaw rate v tan(phi) / L from it;
    stamped ``ahead_s`` later. ``steer_cmd_rad``: one command for the whole interval (the speed
    held), or what the wheels will see in turn as ``(duration_s, rad)`` or
    ``(duration_s, rad, accel_mps2)`` (the speed changing at ``accel_mps2`` meanwhile; the last
    entry held to the end). A command computed now acts on the robot as it will be when the
    command reaches the wheels."""
    if not ahead_s > 0.0:
        return state
    schedule = ((ahead_s, steer_cmd_rad),) if isinstance(steer_cmd_rad, (int, float)) else tuple(steer_cmd_rad)
    n = max(1, math.ceil(ahead_s / PREDICTION_STEP_S))
    h = ahead_s / n
    keep = math.exp(-h / model.steer_tau_s)
    x, y, th, v, phi = state.x_m, state.y_m, state.heading_rad, state.speed_mps, state.steer_rad
    w = state.yaw_rate_radps
    segment, segment_end = 0, schedule[0][0]
    for k in range(n):
        while (k + 0.5) * h > segment_end and segment + 1 < len(schedule):
            segment += 1
            segment_end += schedule[segment][0]
        entry = schedule[segment]
        u = entry[1]
        dv = entry[2] * h if len(entry) > 2 else 0.0
        phi = u + (phi - u) * keep
        v_mid = v + 0.5 * dv
        v += dv
        w_next = v * math.tan(phi) / model.length_m
        mid = th + 0.25 * (w + w_next) * h
        x += v_mid * h * math.cos(mid)
        y += v_mid * h * math.sin(mid)
        th += 0.5 * (w + w_next) * h
        w = w_next
    return VehicleState(state.t_us + int(round(ahead_s * 1e6)), x, y, wrap_angle(th), v, phi, w)
