"""Thesis section 8: SDRE on the nominal system plus a neural-network extra control.

    U = U_OPT + U_EX,  U_OPT = -K(E) E  (nominal A(E) of (226)-(266): no friction, no
    desired-acceleration terms),  U_EX = -B_SUB^-1 D_hat = [r m F1_hat, tau_s F2_hat]  (281)

F1 (friction/m + v_FD') and F2 (phi_FD') are each estimated by a functional-link network
(20 neurons, its own fixed random basis from the scenario seed) on the inputs of section 5,
x = [e_F1, e_F2, e_F3, phi_FD, v_FD, L_LF, gamma_F].

Learning laws (``learning_law``):

* ``"thesis"``, (290)-(291): W_i' = L_i (phi_i s_i - k_NEW,i |s_i| W_i) with s = (e_vF, e_phiF),
  L1 = 0.044, L2 = 1, k_NEW = 100. It cannot remove the friction offset (thesis-notes erratum
  8): the e-modification caps each output near ||phi||^2 / k_NEW (about 0.06 against F1 of
  4.35 m/s^2), and its learning signal e_vF vanishes while the uncancelled friction settles
  as an offset in e_F1 instead.
* ``"riccati"`` (the default): the same structure driven by the Riccati-weighted error,
  s = (S e)_(4,5), the part of the SDRE value function's gradient dV/de = 2 S e that the
  uncertainty enters (V = e^T S e in place of the thesis's e^T e in (287)). A formation
  offset left by an unlearnt F1 shows up in s through S's coupling of e_vF to e_F1..e_F3, so
  the networks keep learning until it is gone; with k_new small enough that ||phi||^2 / k_new
  exceeds |F1|, s = 0 is the only rest point, and s = 0 forces D_tilde = 0 and then E = 0.
  Both laws use the normalised discretisation of ``nn`` (the thesis law too).

``rate_ff`` (default true; the thesis has it false): a56 keeps phi_FD', the rate of
the law's own steering feed-forward (a filtered backward difference, as in ``sdre``), so F2
is left to the network only for what the law cannot compute. A follower behind or ahead of a
leader whose curvature jumps must turn with it: on figure8-tight the network alone lagged the
turn by 0.12 deg RMS of bearing, the feed-forward 0.094 deg. On a circle phi_FD' is zero and
nothing changes.

``extra_control = false`` (the scenario's key) keeps U_EX = 0 and the networks out of the
loop: the thesis's ablation.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Literal

import numpy as np

from firmware_py.controllers import nn, sdc
from firmware_py.controllers import sdre as sdre_core
from firmware_py.controllers.api import FollowerParams, StepResult, check_signs
from firmware_py.kernel.messages import DriveCommand, FormationSetpoint, LeaderState, VehicleState

NAME = "sdre_nn"
PARAM_PREFIX = "SDNN_"   # its parameters over MAVLink: SDNN_<GAIN>
WIRE_INDEX = 2          # FOLL_CTRL and MAV_CMD_USER_2 param1 name it by this number
N_INPUTS = 7
N_NOISE_INPUTS = N_INPUTS


@dataclass(frozen=True)
class Gains:
    q_diag: tuple[float, ...] = (900.0, 900.0, 900.0, 900.0, 400.0, 1.0)   # the thesis's Q (8.5)
    r_diag: tuple[float, ...] = (1.0, 1.0e4)     # physical units, as for sdre (docs/controllers.md)
    alpha: float = 1.0
    alpha1: float = 1.0
    lambda_per_s: float = 0.01
    z0: float = 1.0
    extra_control: bool = True
    rate_ff: bool = True    # phi_FD' in a56 (see above); False: the thesis's nominal system
    learning_law: Literal["riccati", "thesis"] = "riccati"
    # thesis law (290)-(291)
    thesis_l1: float = 0.044
    thesis_l2: float = 1.0
    thesis_k_new1: float = 100.0
    thesis_k_new2: float = 100.0
    # Riccati-weighted law
    riccati_gain1: float = 0.5
    riccati_gain2: float = 0.001
    riccati_k_new1: float = 0.05
    riccati_k_new2: float = 0.05
    nn_neurons: int = 20
    nn_input_scale: tuple[float, ...] = (1.0, 1.0, 0.1, 0.05, 5.0, 4.0, 1.5)
    rate_filter_s: float = 0.2
    fallback_hold_s: float = 0.5
    riccati_tol: float = 1e-6
    min_speed_mps: float = 0.1

    def validate(self) -> None:
        sdre_core.check_weights(self.q_diag, self.r_diag)
        if self.learning_law not in ("riccati", "thesis"):
            raise ValueError(f"learning_law must be 'riccati' or 'thesis', got {self.learning_law!r}")
        if len(self.nn_input_scale) != N_INPUTS:
            raise ValueError(f"nn_input_scale needs {N_INPUTS} values, got {len(self.nn_input_scale)}")
        check_signs(self, ("lambda_per_s", "z0", "thesis_l1", "thesis_l2", "riccati_gain1", "riccati_gain2"),
                    ("thesis_k_new1", "thesis_k_new2", "riccati_k_new1", "riccati_k_new2", "rate_filter_s",
                     "fallback_hold_s"))


@dataclass(frozen=True)
class Memory:
    nets: nn.ChannelNetworks
    core: sdre_core.Memory = sdre_core.Memory()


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
    p = sdc.SdcParams(model.length_m, model.mass_kg, model.wheel_radius_m, model.steer_tau_s,
                      alpha=g.alpha, alpha1=g.alpha1, lambda_per_s=g.lambda_per_s, z0=g.z0)
    tick, core = sdre_core.solve_tick(follower, leader, setpoint, params, p, False, memory.core,
                                      g.rate_ff)
    e, err, ff = tick.e, tick.err, tick.ff

    x = np.array((err.e1_m, err.e2_m, err.e3_rad, ff.phi_fd, ff.v_fd, err.separation_m, err.gamma_rad))
    if noise is not None and params.input_noise_fraction > 0.0:
        x = x + params.input_noise_fraction * np.abs(x) * noise
    phi = memory.nets.features(x)
    f1_hat, f2_hat = memory.nets.outputs(phi)
    rm = model.wheel_radius_m * model.mass_kg
    u_ex = (rm * f1_hat, model.steer_tau_s * f2_hat) if g.extra_control else (0.0, 0.0)

    u_opt = (0.0, 0.0) if tick.k is None else tuple((-(tick.k @ e)).tolist())
    tau, u = u_opt[0] + u_ex[0], u_opt[1] + u_ex[1]
    if tick.k is None:
        tau, u = 0.0, 0.0                 # no usable gain: safe stop
    if tick.k is None or not g.extra_control:
        # nothing learnt on a safe stop; in the ablation the networks are out of the loop
        nets = memory.nets
        signal = (math.nan, math.nan)
    elif g.learning_law == "thesis":
        signal = (float(e[3]), float(e[4]))
        nets = memory.nets.learned(phi, signal, (g.thesis_l1, g.thesis_l2), (g.thesis_k_new1, g.thesis_k_new2),
                                   tick.dt_s)
    else:
        weighted = core.s[3:5] @ e[:5]
        signal = (float(weighted[0]), float(weighted[1]))
        nets = memory.nets.learned(phi, signal, (g.riccati_gain1, g.riccati_gain2),
                                   (g.riccati_k_new1, g.riccati_k_new2), tick.dt_s)
    w1_norm, w2_norm = nets.norms()
    internals = sdre_core.core_internals(tick, leader) | {
        "F_hat_1": f1_hat, "F_hat_2": f2_hat, "u_opt_tau_n_m": u_opt[0], "u_opt_steer_rad": u_opt[1],
        "u_ex_tau_n_m": u_ex[0], "u_ex_steer_rad": u_ex[1],
        "learning_signal_1": signal[0], "learning_signal_2": signal[1],
        "w1_norm": w1_norm, "w2_norm": w2_norm,
        **{f"nn_input_{i}": float(v) for i, v in enumerate(x)}}
    memory = Memory(nets, core)
    return StepResult(DriveCommand(follower.t_us, tau, u), memory, internals)
