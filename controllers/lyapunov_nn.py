"""Thesis section 9: integrated tracking and control from a Lyapunov function, with two
online networks for F1 and F2.

    V = K/2 (e1^2 + e2^2) + K3 (1 - cos e3) + K4/2 e_v^2 + K5 (1 - cos e_phi)   (306)

with e_v = v_FD - v_F, e_phi = phi_FD - phi_F and the rigid-formation feed-forward v_FD,
phi_FD of the SDRE designs. Writing w_F = v_F tan(phi_F) / L and d = L/2,

    V' = D(e1, e2, e3) + K e1 e_v - w_F (K d e2 + K3 sin e3) + K4 e_v e_v' + K5 sin(e_phi) e_phi'

where D collects the kinematic terms that vanish at zero error but that no input reaches.

``variant = "thesis"`` is (326)/(327) as printed (with alpha = 1, the notes' choice): the
torque has the robust term r m / (K4 |e_v|) * (sum of bounds), which has the wrong sign for
e_v < 0 and grows without bound as e_v -> 0, ``(K e1 + K e2)/K4 T1`` where (317) has
``K e1/K4 + K e2/(2 K4) T1``, ``K2 |e1| v_L`` for ``K |e2| v_L`` and ``k5 sin e_phi`` where V'
needs ``tau_s k5 sin e_phi``; weight laws (336)/(337) with section 8's L1 = 0.044, L2 = 1,
k_NEW = 100 (section 9 gives none). As the thesis reports, it does not converge.

``variant = "corrected"`` (the default) keeps the structure and cancels exactly what the
inputs can reach:

    tau = r m [ F1_hat - d v_F^2 tan^2(phi_F) / L^2 + k1 e_v + (K/K4) e1
                + tan(phi_F) (K d e2 + K3 sin e3) / (K4 L) ]
    u   = tau_s F2_hat + phi_FD - e_phi + tau_s k5 sin e_phi
          + (tau_s / K5) v_FD (K d e2 + K3 sin e3) / (L cos(e_phi) (1 + tan(phi_FD) tan(e_phi)))

giving V' = D - k1 K4 e_v^2 - k5 K5 sin^2 e_phi + K4 e_v F1_tilde + K5 sin(e_phi) F2_tilde: no
robust term, nothing unbounded; D is left to the gains (the tuner finds them; the thesis
could not). The drive network is driven by the composite error s1 = K4 e_v + c K e1, not by
K4 e_v alone: at rest e_v -> 0 (e1' = e_v there), so a network learning from e_v stops while
the (K/K4) e1 term balances the unlearnt friction -- the trap of section 8's law -- whereas
s1 = 0 with e_v = 0 forces e1 = 0 and F1_tilde = 0. The steering network keeps (337).
Both use the normalised discretisation of ``nn``.

``rate_ff`` (default true): F2 = phi_FD' is the rate of the law's own steering feed-forward, which
it computes (a filtered backward difference, as the SDRE designs do); the steering takes it
directly and the network learns only what is left. A follower behind or ahead of a leader whose
curvature jumps must turn with it at once; on figure8-tight the network alone lagged the turn.

Scheduled on speed (the tuner's gains are for the 5 m/s circle): above ``sched_mps`` (6 m/s)
K and K3 fall as sched_mps / v_FD, in V and so in both laws. The steering's lateral term is
(tau_s / K5) v_FD (K d e2 + K3 sin e3) / L, so its gain from e2 and e3 to the steering
command then stays what it is at 6 m/s instead of growing with v_FD, while the heading's
response to the steering grows with v_FD by itself: unscheduled, the loop asks for 6-31 rad
of steering at 8-20 m/s and the follower is lost; scheduled, it holds the comma2k19-led
formation (docs/results.md).
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Literal

import numpy as np

from firmware_py.controllers import nn
from firmware_py.controllers import sdre as sdre_core
from firmware_py.controllers.api import FollowerParams, StepResult, check_signs, tick_timing
from firmware_py.controllers.geometry import formation_errors
from firmware_py.kernel.tables import ranged
from firmware_py.kernel.messages import DriveCommand, FormationSetpoint, LeaderState, VehicleState

NAME = "lyapunov_nn"
PARAM_PREFIX = "LYAP_"   # its parameters over MAVLink: LYAP_<GAIN>
WIRE_INDEX = 3          # FOLL_CTRL and MAV_CMD_USER_2 param1 name it by this number
N_INPUTS = 7
N_NOISE_INPUTS = N_INPUTS
E_V_FLOOR_MPS = 1e-9     # the printed robust term divides by |e_v|; never by zero here


@dataclass(frozen=True)
class Gains:
    """Defaults: the gains the tuner found for the corrected variant (hil/tuning/lyapunov_nn.toml,
    a test keeps them equal); the thesis's own (K = 1, K3 = 5.5, K4 = K5 = 45, k1 = 20, k5 = 1,
    L1 = 0.044, k_NEW1 = 100) are in hil/scenarios/thesis-sec9-printed.toml."""

    variant: Literal["corrected", "thesis"] = "corrected"
    k: float = 92.9366          # K = K1 = K2
    k3: float = 86.2585
    k4: float = 6.72794
    k5: float = 36.6795
    k1: float = 25.181          # k1..k5 of (317)-(319)
    k2: float = 5.0
    k3_small: float = 2.1       # the thesis's lower-case k3 (robust term only)
    k4_small: float = 40.0      # the thesis's lower-case k4 (robust term only)
    k5_small: float = 6.48105
    composite: float = 0.643672  # corrected: weight c of K e1 in the drive network's signal
    nn_gain1: float = 0.783788   # L1 of (336)
    nn_k_new1: float = ranged(0.231876, 0.0, 1000.0)   # the thesis's k_NEW1 = 100 inside
    nn_gain2: float = 1.0       # L2 of (337)
    nn_k_new2: float = 100.0
    nn_neurons: int = 20
    nn_input_scale: tuple[float, ...] = (1.0, 1.0, 0.1, 0.05, 5.0, 4.0, 1.5)
    rate_filter_s: float = 0.2
    min_speed_mps: float = 0.1
    sched_mps: float = 6.0      # above this desired speed K and K3 fall as sched / v_FD (see above)
    rate_ff: bool = True        # corrected: the law's own phi_FD' beside the steering network (see above)

    def validate(self) -> None:
        if self.variant not in ("corrected", "thesis"):
            raise ValueError(f"variant must be 'corrected' or 'thesis', got {self.variant!r}")
        if len(self.nn_input_scale) != N_INPUTS:
            raise ValueError(f"nn_input_scale needs {N_INPUTS} values, got {len(self.nn_input_scale)}")
        check_signs(self, ("k", "k3", "k4", "k5", "k1", "k5_small", "nn_gain1", "nn_gain2", "sched_mps"),
                    ("k2", "k3_small", "k4_small", "composite", "nn_k_new1", "nn_k_new2", "rate_filter_s"))


@dataclass(frozen=True)
class Memory:
    nets: nn.ChannelNetworks
    ff: sdre_core.Feedforward = sdre_core.Feedforward()


def check(params: FollowerParams[Gains]) -> None:
    params.gains.validate()
    sdre_core.require_thesis_formation(NAME, params)


def init(params: FollowerParams[Gains], seed: int | tuple[int, ...]) -> Memory:
    check(params)
    return Memory(nn.ChannelNetworks.create(params.gains.nn_neurons, params.gains.nn_input_scale, seed))


def step(follower: VehicleState, leader: LeaderState, setpoint: FormationSetpoint, params: FollowerParams[Gains],
         memory: Memory, noise: np.ndarray | None = None) -> StepResult:
    g = params.gains
    model = params.model
    length, d = model.length_m, model.d_m
    rm, tau_s = model.wheel_radius_m * model.mass_kg, model.steer_tau_s
    timing = tick_timing(follower.t_us, memory.ff.t_us, params.nominal_dt_s)
    ff = sdre_core.feedforward(leader, setpoint, model, memory.ff, follower.t_us, timing, g.rate_filter_s,
                               g.min_speed_mps)
    err = formation_errors(leader.x_m, leader.y_m, leader.heading_rad, follower.x_m, follower.y_m,
                           follower.heading_rad, setpoint.separation_m, setpoint.bearing_rad, d)
    e1, e2, e3 = err.e1_m, err.e2_m, err.e3_rad
    v_fd, phi_fd = ff.v_fd, ff.phi_fd
    e_v, e_phi = v_fd - follower.speed_mps, phi_fd - follower.steer_rad
    v_f, phi_f = follower.speed_mps, follower.steer_rad
    tan_f, tan_fd = math.tan(phi_f), math.tan(phi_fd)
    den = 1.0 + tan_fd * math.tan(e_phi)
    t1 = tan_fd / den
    sin3, sin_phi, cos_phi = math.sin(e3), math.sin(e_phi), math.cos(e_phi)
    drift = -d * (v_f * tan_f / length) ** 2          # -d v_F^2 tan^2(phi_F) / L^2, expanded in (317)

    x = np.array((e1, e2, e3, phi_fd, v_fd, err.separation_m, err.gamma_rad))
    if noise is not None and params.input_noise_fraction > 0.0:
        x = x + params.input_noise_fraction * np.abs(x) * noise
    phi = memory.nets.features(x)
    f1_hat, f2_hat = memory.nets.outputs(phi)
    sched = min(1.0, g.sched_mps / max(abs(v_fd), g.min_speed_mps))
    k, k3 = sched * g.k, sched * g.k3                   # K and K3 scheduled on speed
    lateral = k * d * e2 + k3 * sin3                    # K d e2 + K3 sin e3

    if g.variant == "corrected":
        tau = rm * (f1_hat + drift + g.k1 * e_v + (k / g.k4) * e1 + tan_f * lateral / (g.k4 * length))
        f2_known = ff.phi_fd_rate if g.rate_ff else 0.0
        u = (tau_s * (f2_hat + f2_known) + phi_fd - e_phi + tau_s * g.k5_small * sin_phi
             + (tau_s / g.k5) * v_fd * lateral / (length * cos_phi * den))
        s1 = g.k4 * e_v + g.composite * k * e1
    else:
        w_l, llf, psi = leader.yaw_rate_radps, err.separation_m, err.bearing_rad
        t2 = math.tan(e_phi) / den
        bounds = (g.k * g.k2 * e1 * e1 + g.k * g.k3_small * e2 * e2 + g.k * g.k4_small * sin3 * sin3
                  + g.k * abs(e1) * leader.speed_mps + g.k * abs(e1) * v_fd
                  + g.k * abs(e1) * w_l * llf * abs(math.sin(psi)) + g.k * abs(e1) * w_l * llf * abs(math.cos(psi))
                  + g.k * abs(e2) * v_fd * abs(tan_fd) / 2.0 + g.k * abs(e1) * leader.speed_mps   # K2 |e1| v_L
                  + g.k * abs(e2) * w_l * llf * abs(math.cos(psi)) + g.k * abs(e2) * w_l * llf * abs(math.sin(psi))
                  + g.k3 * w_l + g.k3 * v_fd * abs(tan_fd) / length + g.k * abs(e2) * w_l * d)
        tau = (rm * ((g.k * e1 + g.k * e2) / g.k4 * t1 + g.k3 * sin3 / (g.k4 * length) * t1
                     - g.k3 * sin3 / (g.k4 * length) * t2 + f1_hat - g.k * e2 / (2.0 * g.k4) * t2
                     + e_v * v_fd * tan_f ** 2 / length - e_v * e_v * d * tan_f ** 2 / length ** 2 + g.k1 * e_v
                     - d * v_fd * v_fd * tan_f ** 2 / length ** 2)
               + rm / (g.k4 * max(abs(e_v), E_V_FLOOR_MPS)) * bounds)
        u = (tau_s * f2_hat + (tau_s / g.k5) * g.k * e2 * v_fd / (2.0 * cos_phi * den)
             + (tau_s / g.k5) * g.k3 * v_fd * sin3 / (length * cos_phi * den) + phi_fd - e_phi + g.k5_small * sin_phi)
        s1 = g.k4 * e_v
    s2 = g.k5 * sin_phi
    nets = memory.nets.learned(phi, (s1, s2), (g.nn_gain1, g.nn_gain2), (g.nn_k_new1, g.nn_k_new2), timing.dt_s)
    w1_norm, w2_norm = nets.norms()
    internals = {"e1_m": e1, "e2_m": e2, "e3_rad": e3, "v_fd_mps": v_fd, "phi_fd_rad": phi_fd,
                 "w_fd_radps": leader.yaw_rate_radps, "e_v_mps": e_v, "e_phi_rad": e_phi,
                 "F_hat_1": f1_hat, "F_hat_2": f2_hat, "learning_signal_1": s1, "learning_signal_2": s2,
                 "w1_norm": w1_norm, "w2_norm": w2_norm}
    memory = Memory(nets, ff)
    return StepResult(DriveCommand(follower.t_us, tau, u), memory, internals)
