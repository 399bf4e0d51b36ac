"""Thesis section 5: backstepping velocity laws + NN-compensated torque law.

Kinematic level (formation = "thesis"):

    v_FD = k_vF e1 + v_L cos e3 - w_L L_LF sin(gamma)                          (66)
    w_FD = -w_L + (k_v + v_L) sin(e3)/d + w_L L_LF cos(gamma)/d + K_wF e2/d  [+ R]  (68)
    R    = (2 K3 w_L + K3 w_L L_LF/d + K3 K_wF |e2|/d + K k_v |e2|) / (K d |e2| + K3)

``angular_law = "printed"`` keeps the bracket R. It does not vanish at zero error (about
1 rad/s on the thesis circle), so the formation is not an equilibrium and the follower
settles with e_F2 of about -7.6 mm (erratum 4). ``"corrected"`` (the default) drops it: the
remaining terms already make V' of (67) negative in e1 and e2, K3 being tiny.

With ``formation = "front_point"`` the kinematic level instead steers the follower's front
point A onto its desired place P (see ``geometry``): A' must equal P' + k_fp (P - A); in the
follower's frame A' = (v, L w), so v_FD and w_FD follow directly. P' is the rigid-body
velocity of P carried by the followed robot.

Dynamic level, both formations: Z_FD = (v_FD, phi_FD) with phi_FD = atan(w_FD L / v_FD)
(74) and e_FD = Z_FD - Z_F; the torque law (91)

    T = E^-1 [K1 e_FD + f_hat],  E = diag(1/(r m), 1/tau_s),
    K1 = diag(k1 + d v tan^2(phi) / L^2, k4 - 1/tau_s)                           (88)

with f_hat = W^T phi(x_new) from the functional-link network, x_new = [e1, e2, e3,
phi_FD, v_FD, L_LF, gamma_F], trained online by (98) (see ``nn``). f (81) holds the friction
and the derivatives of Z_FD that the controller cannot compute; the network learns it.

Integral action (the thesis has none): w_FD's lateral term is K_wF (e2 + k_I * integral of e2 dt) / d,
the integral clipped to ``i_limit_m_s``, held while the robot stands, and in the thesis
formation only. On the design model e2 goes to zero and the integral with it; on a plant with
tire slip the body slides outward in every turn and the kinematic law alone leaves e2 standing
(the single-track plant: 19.8 mm on the thesis circle without it, 0.45 mm with k_I = 0.5/s).

An integral of the speed error in the torque law (``ki_v_per_s``; 0, none, by default):
T += r m clip(k_Iv * integral of e_v dt, +-``iv_max_mps2``), the integral held while the torque
is at its limit in the direction it would grow. The network's e-modification leaks its
weights towards zero, so against a friction far above the nominal one it settles short of
the force needed and k11 e_v carries the rest with a standing speed error; the integral
removes it. The robust gains (``hil/tuning/backstepping_nn-robust.toml``) use it.

Scheduled on speed (the thesis has one speed, 5 m/s): above ``sched_mps`` (6 m/s) K_wF grows
as v_L / sched_mps. The lateral loop's yaw-rate demand K_wF e2 / d turns the heading, and the
heading moves the follower sideways at v_L; a fixed K_wF tuned at 5 m/s leaves the follower
lagging its place across a car's lane changes at 17 m/s (comma2k19: 57 mm against 40 mm
scheduled, against the broadcast estimate).

Choices the thesis leaves open: K_wF = 0.25, k1 = 10, k4 = 20 (k4 > 1/tau_s), the network's
input scaling and random functional link (thesis-notes). phi_FD is clipped to the steering
limit and v_FD kept at least ``min_speed_mps`` from zero inside (74), so a standing leader
does not ask for infinite steering.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Literal

import numpy as np

from firmware_py.controllers import nn
from firmware_py.controllers.api import FollowerParams, StepResult, check_signs, tick_timing
from firmware_py.controllers.geometry import FormationErrors, formation_errors, front_point_velocity
from firmware_py.controllers.vehicle import steering_for_yaw_rate
from firmware_py.kernel.tables import ranged
from firmware_py.kernel.messages import DriveCommand, FormationSetpoint, LeaderState, VehicleState

NAME = "backstepping_nn"
PARAM_PREFIX = "BSNN_"   # its parameters over MAVLink: BSNN_<GAIN>
WIRE_INDEX = 0          # FOLL_CTRL and MAV_CMD_USER_2 param1 name it by this number
N_INPUTS = 7
N_OUTPUTS = 2
N_NOISE_INPUTS = N_INPUTS   # the thesis adds noise to the network inputs


@dataclass(frozen=True)
class Gains:
    k_vf: float = 0.5            # k_vF of (66), 1/s; the thesis's 0.128 (an 8 s along-track loop)
                                 # leaves the outside follower 3-4.5 cm behind in the honest world
    k3: float = 0.01             # K3 of (61)
    k_v: float = 0.0001          # k_v of (68), m/s
    k: float = 180.0             # K = K1 = K2 of (64)
    k_wf: float = 0.25           # K_wF of (68), m/s; never given in the thesis (why 0.25: docs/controllers.md)
    k1: float = 10.0             # speed error gain in K1 (88), 1/s
    k4: float = 20.0             # steering error gain in K1 (88), 1/s; must exceed 1/tau_s
    k_fp: float = 0.5            # front_point formation: position gain, 1/s
    angular_law: Literal["corrected", "printed"] = "corrected"
    nn_neurons: int = 20
    nn_gain: float = 30.0        # F = nn_gain * I of (98)
    nn_k: float = 0.5            # e-modification k of (98)
    nn_input_scale: tuple[float, ...] = (1.0, 1.0, 0.1, 0.05, 5.0, 4.0, 1.5)
    nn_discretisation: Literal["normalised", "euler"] = "normalised"
    min_speed_mps: float = 0.1   # |v_FD| floor inside (74)
    sched_mps: float = 6.0       # above this leader speed K_wF grows as v_L / sched (see above)
    ki_per_s: float = 0.5        # integral of e2 in (68), 1/s (see above; 0: none)
    i_limit_m_s: float = 0.5     # the integral's clip, m s
    ki_v_per_s: float = ranged(0.0, 0.0, 10.0)   # integral of e_v in the torque channel, 1/s (0: none; see above)
    iv_max_mps2: float = 15.0    # that integral's clip, m/s^2

    def validate(self) -> None:
        if self.angular_law not in ("corrected", "printed"):
            raise ValueError(f"angular_law must be 'corrected' or 'printed', got {self.angular_law!r}")
        if len(self.nn_input_scale) != N_INPUTS:
            raise ValueError(f"nn_input_scale needs {N_INPUTS} values, got {len(self.nn_input_scale)}")
        check_signs(self, ("k_vf", "k", "k_wf", "k1", "k4", "k_fp", "nn_gain", "min_speed_mps", "sched_mps"),
                    ("k3", "k_v", "nn_k", "ki_per_s", "i_limit_m_s", "ki_v_per_s", "iv_max_mps2"))


@dataclass(frozen=True)
class Memory:
    basis: nn.FunctionalLinkBasis
    w: np.ndarray                 # (nn_neurons, 2), read-only
    t_us: int | None = None
    integral_m_s: float = 0.0     # the integral of e2 (thesis formation)
    integral_v_mps2: float = 0.0  # ki_v times the integral of e_v, m/s^2


def check(params: FollowerParams[Gains]) -> None:
    """Refuse gains this robot cannot use (ValueError naming the gain)."""
    g = params.gains
    g.validate()
    if not g.k4 > 1.0 / params.model.steer_tau_s:
        raise ValueError(f"k4 = {g.k4} must exceed 1/tau_s = {1.0 / params.model.steer_tau_s:.3f} (thesis eq 88)")


def init(params: FollowerParams[Gains], seed: int | tuple[int, ...]) -> Memory:
    check(params)
    g = params.gains
    basis = nn.FunctionalLinkBasis.random(g.nn_neurons, g.nn_input_scale, seed)
    w = np.zeros((g.nn_neurons, N_OUTPUTS))
    w.setflags(write=False)
    return Memory(basis, w)


def velocity_law(follower: VehicleState, leader: LeaderState, setpoint: FormationSetpoint,
                 params: FollowerParams[Gains], integral_m_s: float = 0.0) -> tuple[float, float, FormationErrors]:
    """(v_FD, w_FD, formation errors) from the kinematic level."""
    g = params.gains
    d = params.model.d_m
    err = formation_errors(leader.x_m, leader.y_m, leader.heading_rad, follower.x_m, follower.y_m,
                           follower.heading_rad, setpoint.separation_m, setpoint.bearing_rad, d,
                           params.formation)
    v_l, w_l = leader.speed_mps, leader.yaw_rate_radps
    if params.formation == "thesis":
        sin_g, cos_g = math.sin(err.gamma_rad), math.cos(err.gamma_rad)
        v_fd = g.k_vf * err.e1_m + v_l * math.cos(err.e3_rad) - w_l * err.separation_m * sin_g
        k_wf = g.k_wf * max(1.0, abs(v_l) / g.sched_mps)          # scheduled on speed
        w_fd = (-w_l + (g.k_v + v_l) * math.sin(err.e3_rad) / d + w_l * err.separation_m * cos_g / d
                + k_wf * (err.e2_m + g.ki_per_s * integral_m_s) / d)
        if g.angular_law == "printed":
            abs_e2 = abs(err.e2_m)
            w_fd += ((2.0 * g.k3 * w_l + g.k3 * w_l * err.separation_m / d + g.k3 * k_wf * abs_e2 / d
                      + g.k * g.k_v * abs_e2) / (g.k * d * abs_e2 + g.k3))
    else:
        vx, vy = front_point_velocity(leader.x_m, leader.y_m, leader.heading_rad, v_l, w_l,
                                      setpoint.separation_m, setpoint.bearing_rad, d)
        th = follower.heading_rad
        c, s = math.cos(th), math.sin(th)
        # err.e1_m, err.e2_m are the front-point error in the follower's frame
        v_fd = c * vx + s * vy + g.k_fp * err.e1_m
        w_fd = (-s * vx + c * vy + g.k_fp * err.e2_m) / params.model.length_m
    return v_fd, w_fd, err


def step(follower: VehicleState, leader: LeaderState, setpoint: FormationSetpoint,
         params: FollowerParams[Gains], memory: Memory, noise: np.ndarray | None = None) -> StepResult:
    g = params.gains
    model = params.model
    dt = tick_timing(follower.t_us, memory.t_us, params.nominal_dt_s).dt_s   # bounded after a gap
    v_fd, w_fd, err = velocity_law(follower, leader, setpoint, params, memory.integral_m_s)
    phi_fd = steering_for_yaw_rate(w_fd, v_fd, model, g.min_speed_mps)
    v_f, phi_f = follower.speed_mps, follower.steer_rad
    e_fd = np.array((v_fd - v_f, phi_fd - phi_f))

    x_new = np.array((err.e1_m, err.e2_m, err.e3_rad, phi_fd, v_fd, err.separation_m, err.gamma_rad))
    if noise is not None and params.input_noise_fraction > 0.0:
        x_new = x_new + params.input_noise_fraction * np.abs(x_new) * noise
    phi = memory.basis.features(x_new)
    f_hat = nn.output(memory.w, phi)

    length = model.length_m
    tan_phi = math.tan(phi_f)
    k11 = g.k1 + model.d_m * v_f * tan_phi * tan_phi / (length * length)
    k22 = g.k4 - 1.0 / model.steer_tau_s
    tau = model.wheel_radius_m * model.mass_kg * (k11 * e_fd[0] + f_hat[0] + memory.integral_v_mps2)
    u = model.steer_tau_s * (k22 * e_fd[1] + f_hat[1])

    w_new = nn.update(memory.w, phi, e_fd, g.nn_gain, g.nn_k, dt, g.nn_discretisation)
    w_new.setflags(write=False)
    internals = {
        "e1_m": err.e1_m, "e2_m": err.e2_m, "e3_rad": err.e3_rad,
        "v_fd_mps": v_fd, "w_fd_radps": w_fd, "phi_fd_rad": phi_fd,
        "e_v_mps": float(e_fd[0]), "e_phi_rad": float(e_fd[1]),
        "f_hat_1": float(f_hat[0]), "f_hat_2": float(f_hat[1]),
        "w_norm": float(np.linalg.norm(w_new)),
    }
    integral = memory.integral_m_s
    if params.formation == "thesis" and abs(follower.speed_mps) >= g.min_speed_mps:
        integral = min(max(integral + err.e2_m * dt, -g.i_limit_m_s), g.i_limit_m_s)
    # conditional integration: the speed integral stops growing while the torque is at its limit
    integral_v = memory.integral_v_mps2
    limit = model.drive_torque_limit_n_m
    if g.ki_v_per_s > 0.0 and math.isfinite(e_fd[0]) and not (abs(tau) >= limit and tau * e_fd[0] > 0.0):
        integral_v = min(max(integral_v + g.ki_v_per_s * float(e_fd[0]) * dt, -g.iv_max_mps2), g.iv_max_mps2)
    internals["integral_m_s"] = integral
    internals["integral_v_mps2"] = integral_v
    return StepResult(DriveCommand(follower.t_us, tau, u),
                      Memory(memory.basis, w_new, follower.t_us, integral, integral_v), internals)
