"""The last line before the actuators: no NaN and no unbounded value ever reaches them.

A non-finite command is replaced by the safe stop (no drive torque, wheels straight: the
robot coasts to a stop on its friction) and counted; a finite one is clipped to the limits,
and the steering command is slew-limited: it moves at most ``steer_rate_limit_radps * dt``
from the previous one (the servo's rate; a large step of the command would only be
smoothed by the lag anyway, and a slew limit keeps the linkage and the power supply calm).
"""

from __future__ import annotations

import math

SAFE_STOP = (0.0, 0.0)   # drive torque N m, steering command rad


def guard_command(tau_n_m: float, steer_cmd_rad: float, torque_limit_n_m: float, steer_limit_rad: float,
                  previous_steer_rad: float | None = None, dt_s: float = 0.0,
                  steer_rate_limit_radps: float = math.inf) -> tuple[float, float, bool]:
    """(drive torque, steering command, was_finite) inside the limits.

    The safe stop is slew-limited too (the wheels return to straight at the servo's rate).
    """
    finite = math.isfinite(tau_n_m) and math.isfinite(steer_cmd_rad)
    if not finite:
        tau_n_m, steer_cmd_rad = SAFE_STOP
    u = min(max(steer_cmd_rad, -steer_limit_rad), steer_limit_rad)
    if previous_steer_rad is not None:
        step = steer_rate_limit_radps * dt_s
        u = min(max(u, previous_steer_rad - step), previous_steer_rad + step)
    return min(max(tau_n_m, -torque_limit_n_m), torque_limit_n_m), u, finite
