"""The leader's controller: its robot (same plant, same limits) tracks the virtual reference
robot of ``trajectories`` (thesis section 5.3 assumes such a law exists).

Kinematic level, on the rear axle (Kanayama et al. 1990):

    v_d = v_r cos(e_th) + clip(k_x e_x, catchup)
    w_d = v_r kappa_r(t + tau_s) + v_r (k_y e_y + k_th sin(e_th))

with (e_x, e_y) the reference's rear axle in the leader's frame and e_th the heading error.
Linearised about the path the lateral error behaves like a second-order system with
omega = v_r sqrt(k_y) and damping k_th / (2 sqrt(k_y)); the defaults give 1 rad/s and 0.7 at
5 m/s. The curvature feed-forward is read one steering time constant ahead (preview), so
the steering lag does not turn every change of curvature into a tracking error. The
catch-up term is clipped at ``catchup_mps``: a leader that fell behind (a slow start against a
friction its speed integral has not yet learnt) closes the gap at that much over the
reference's speed instead of racing at k_x e_x. Dynamic level: ``speed_steer`` (speed PI
with the reference's acceleration as feed-forward; the integral takes up the unknown
friction).
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field

from firmware_py.controllers import speed_steer
from firmware_py.controllers.api import StepResult, tick_timing
from firmware_py.controllers.geometry import rear_point
from firmware_py.kernel.angles import wrap_angle
from firmware_py.controllers.trajectories import ReferenceState
from firmware_py.controllers.vehicle import VehicleModel, clip, steering_for_yaw_rate
from firmware_py.kernel.messages import DriveCommand, VehicleState


NAME = "leader"
PARAM_PREFIX = "LDR_"    # the leader law's parameters over MAVLink: LDR_<GAIN>


@dataclass(frozen=True)
class LeaderGains:
    k_x_per_s: float = 1.0
    k_y_per_m2: float = 0.04
    k_th_per_m: float = 0.28
    min_speed_mps: float = 0.1
    catchup_mps: float = 1.0        # at most this much faster or slower than the reference to close e_x
    tracker: speed_steer.SpeedSteerGains = field(default_factory=speed_steer.SpeedSteerGains)


@dataclass(frozen=True)
class LeaderMemory:
    tracker: speed_steer.SpeedSteerMemory = speed_steer.SpeedSteerMemory()
    t_us: int | None = None


def step(state: VehicleState, ref: ReferenceState, model: VehicleModel, gains: LeaderGains,
         memory: LeaderMemory, nominal_dt_s: float = 0.02) -> StepResult:
    dt = tick_timing(state.t_us, memory.t_us, nominal_dt_s).dt_s    # the speed integral's step, bounded
    rx, ry = rear_point(state.x_m, state.y_m, state.heading_rad, model.d_m)
    c, s = math.cos(state.heading_rad), math.sin(state.heading_rad)
    dx, dy = ref.x_m - rx, ref.y_m - ry
    e_x, e_y = c * dx + s * dy, -s * dx + c * dy
    e_th = wrap_angle(ref.heading_rad - state.heading_rad)
    v_r = ref.speed_mps
    v_d = v_r * math.cos(e_th) + clip(gains.k_x_per_s * e_x, gains.catchup_mps)
    w_d = v_r * ref.curvature_ahead_1pm + v_r * (gains.k_y_per_m2 * e_y + gains.k_th_per_m * math.sin(e_th))
    tracker = memory.tracker
    if v_r == 0.0 and abs(v_d) < gains.min_speed_mps:
        # the reference has stopped: brake to a stop, wheels straight, and drop the friction
        # integral (held at standstill it would creep the robot forwards)
        v_d, w_d, tracker = 0.0, 0.0, speed_steer.SpeedSteerMemory()
    phi_d = steering_for_yaw_rate(w_d, v_d, model, gains.min_speed_mps)
    tau, u, tracker = speed_steer.track(v_d, ref.accel_mps2, phi_d, state.speed_mps, state.steer_rad,
                                        model, gains.tracker, tracker, dt)
    internals = {"e_x_m": e_x, "e_y_m": e_y, "e_th_rad": e_th, "v_d_mps": v_d, "phi_d_rad": phi_d}
    return StepResult(DriveCommand(state.t_us, tau, u), LeaderMemory(tracker, state.t_us), internals)
