"""Low-level tracking of a desired speed and steering angle, for the leader and the baseline.

* Drive: tau = r m (a_ff + k_p (v_d - v)) + I, with I' = r m k_i (v_d - v). The integral
  takes up the friction the controller does not know; it is clamped to the torque limit
  (anti-windup) and frozen while the command saturates in the same direction.
* Steering: the lag (23) inverted with a proportional correction,
  u = phi_d + tau_s k_phi (phi_d - phi), so that phi -> phi_d at the rate k_phi.

The thesis followers do not use this: their torque law (91) is the thesis's own.
"""

from __future__ import annotations

from dataclasses import dataclass

from firmware_py.controllers.vehicle import VehicleModel, clip


@dataclass(frozen=True, slots=True)
class SpeedSteerGains:
    speed_p_per_s: float = 2.0
    speed_i_per_s2: float = 1.0
    steer_k_per_s: float = 10.0


@dataclass(frozen=True, slots=True)
class SpeedSteerMemory:
    integral_n_m: float = 0.0


def track(v_d_mps: float, accel_ff_mps2: float, phi_d_rad: float, v_mps: float, phi_rad: float,
          model: VehicleModel, gains: SpeedSteerGains, memory: SpeedSteerMemory, dt_s: float,
          ) -> tuple[float, float, SpeedSteerMemory]:
    """(drive torque N m, steering command rad, new memory)."""
    rm = model.wheel_radius_m * model.mass_kg
    e_v = v_d_mps - v_mps
    tau_unsat = rm * (accel_ff_mps2 + gains.speed_p_per_s * e_v) + memory.integral_n_m
    limit = model.drive_torque_limit_n_m
    integral = memory.integral_n_m
    saturated_same_way = (tau_unsat > limit and e_v > 0.0) or (tau_unsat < -limit and e_v < 0.0)
    if not saturated_same_way:
        integral = clip(integral + rm * gains.speed_i_per_s2 * e_v * dt_s, limit)
    u = phi_d_rad + model.steer_tau_s * gains.steer_k_per_s * (phi_d_rad - phi_rad)
    return tau_unsat, u, SpeedSteerMemory(integral)
