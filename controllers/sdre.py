"""Thesis section 7: integrated tracking and optimal control by the SDRE.

Each control tick: E = [e_F1, e_F2, e_F3, e_vF, e_phiF, z0], A(E) and B from ``sdc``
(section 7: the nominal friction is in A), K(E) from the CARE (``riccati``, warm-started from
the previous tick), U = [tau_F, u] = -K(E) E (203), plus the integral action below.

Feed-forward (the thesis leaves it open): the rigid-formation motion of the desired pose,
v_FD = v_L - w_L L_LFD sin(psi_LFD), w_FD = w_L, phi_FD = atan(L w_FD / v_FD) (74) -- on the
thesis circle 4.6667 m/s and 0.01412 rad. Its rates (in a46, a56) are filtered backward
differences over the ticks, restarted from zero after a gap between ticks (``api.tick_timing``).

Working at the robot's rate and limits (docs/controllers.md): the weights
are in physical units, Q on the errors and R = diag(1/tau_ref^2, 1/u_ref^2) on the drive
torque (N m) and the steering command (rad); the thesis's R = I prices a radian of steering
like a newton-metre of torque, so its gain asks for 12 rad of steering and, sampled at
50 Hz, diverges.

Integral action (the thesis has none, and gives no gain for it). A steering trim, a steering
or drive gain error, a friction other than the nominal one in A: each is an input error d
(the wheels get U + d), which -K(E) E can only balance with a standing error -- on the thesis
circle about 34 mm of lateral error per 0.01 rad of trim. Each input gets an integral of the
position part of its own Riccati command:

    U = -K(E) E + I,   I' = k_I * (-K_p(E) e_p),   e_p = (e_F1, e_F2, e_F3),  K_p = K[:, 0:3]

with k_I = diag(``ki_per_s``) (drive, steering), in 1/s. Why this form:

* it integrates exactly the combination of errors by which the optimal law itself pushes
  each input, so it needs no weights of its own (an integral state in the CARE would need Q
  weights for it that the thesis never gives, and changes K(E) everywhere, with or without an
  error to absorb), and it is zero at the formation: no error, no integration;
* its rest point depends on the estimated pose only, not on the speed and steering estimates:
  in a steady formation the heading error follows from the other two, so K_p e_p = 0 leaves
  e_p = 0. The robot has no steering sensor and its filter's phi leans on the commanded u, so
  a trim leaves e_phiF biased, and an integral of the whole -K E would balance that bias with
  a position error. (A bias of the pose estimate itself no integral can see.)
* a disturbance observer from the model would need E' from the estimates (noise) and the
  model's unknown friction.

Anti-windup: a channel's integral does not move while its command is at or beyond the
actuator's limit (``VehicleModel``) and the signal pushes further, the steering integral not
while the robot stands (|v_F| < ``min_speed_mps``: steering moves nothing), and each is
clipped to ``i_limit_n_m`` / ``i_limit_rad`` (defaults: about twice the thesis circle's whole
drive torque, five times a 0.01 rad trim). The integrals step with the tick's bounded dt
(``api.tick_timing``), are held through a safe stop, and start from zero whenever the law is
(re)initialised (``init``: a fresh memory). Default k_I = 0.5/s for both inputs: a 2 s time
constant, slower than the position loop (settled in about 3 s from the scenarios' initial
errors) so the two do not fight; 0.2 to 1/s measured alike in full-stack HIL with the
``[actuators]`` errors.

Fallback when the Riccati equation has no usable solution (``RiccatiError``): the last good
gain for up to ``fallback_hold_s``, then a safe stop (no torque, wheels straight), counted
in the internals. The controller is pure; everything it carries is in its memory.
"""

from __future__ import annotations

import dataclasses
import functools
import math
from dataclasses import dataclass
from typing import Any, Literal

import numpy as np

from firmware_py.controllers import riccati, sdc
from firmware_py.controllers.api import FollowerParams, StepResult, TickTiming, check_signs, tick_timing
from firmware_py.controllers.geometry import FormationErrors, formation_errors
from firmware_py.controllers.vehicle import VehicleModel, clip, steering_for_yaw_rate
from firmware_py.kernel.messages import DriveCommand, FormationSetpoint, LeaderState, VehicleState

NAME = "sdre"
PARAM_PREFIX = "SDRE_"   # its parameters over MAVLink: SDRE_<GAIN>
WIRE_INDEX = 1          # FOLL_CTRL and MAV_CMD_USER_2 param1 name it by this number
N_NOISE_INPUTS = 0      # no neural network: the thesis input-noise test does not apply


@dataclass(frozen=True)
class Gains:
    q_diag: tuple[float, ...] = (1400.0, 900.0, 900.0, 900.0, 1.0, 1.0)   # the thesis's Q (7.4)
    # R in physical units, diag(1/tau_ref^2, 1/u_ref^2) with tau_ref = 1 N m, u_ref = 0.01 rad;
    # the thesis's R = I does not converge at 50 Hz with the steering limit (docs/controllers.md)
    r_diag: tuple[float, ...] = (1.0, 1.0e4)
    alpha: float = 1.0
    alpha1: float = 1.0
    lambda_per_s: float = 0.01
    z0: float = 1.0
    a46: Literal["corrected", "printed"] = "corrected"   # erratum 3 of the notes
    rate_filter_s: float = 0.2           # low-pass of the feed-forward's rate estimates
    fallback_hold_s: float = 0.5         # last good gain this long, then a safe stop
    riccati_tol: float = 1e-6
    min_speed_mps: float = 0.1
    # integral action (module docstring; the thesis gives none): the rate at which each input's
    # integral takes up the position part of its Riccati command, (drive, steering) in 1/s (0: off),
    # and the integrals' bounds
    ki_per_s: tuple[float, ...] = (0.5, 0.5)
    i_limit_n_m: float = 10.0
    i_limit_rad: float = 0.05

    def validate(self) -> None:
        check_weights(self.q_diag, self.r_diag)
        if self.a46 not in ("corrected", "printed"):
            raise ValueError(f"a46 must be 'corrected' or 'printed', got {self.a46!r}")
        check_signs(self, ("lambda_per_s", "z0"),
                    ("rate_filter_s", "fallback_hold_s", "i_limit_n_m", "i_limit_rad"))
        check_integral(self)


def check_integral(g: Any) -> None:
    """The integral action's gains (``ki_per_s``, ``i_limit_n_m``, ``i_limit_rad``), shared
    with the laws that carry the same integral."""
    if len(g.ki_per_s) != 2 or not all(math.isfinite(k) and k >= 0.0 for k in g.ki_per_s):
        raise ValueError(f"gain ki_per_s needs 2 finite values >= 0 (drive, steering), got {g.ki_per_s!r}")
    if not (math.isfinite(g.i_limit_n_m) and math.isfinite(g.i_limit_rad)):
        raise ValueError(f"gains i_limit_n_m and i_limit_rad must be finite, got "
                         f"{g.i_limit_n_m!r} and {g.i_limit_rad!r}")


def check_weights(q_diag: tuple[float, ...], r_diag: tuple[float, ...]) -> None:
    if len(q_diag) != 6 or len(r_diag) != 2:
        raise ValueError(f"q_diag needs 6 values and r_diag 2, got {len(q_diag)} and {len(r_diag)}")
    if any(not q > 0.0 for q in q_diag[:5]) or q_diag[5] < 0.0 or any(not r > 0.0 for r in r_diag):
        raise ValueError("the error weights in q_diag and every r_diag weight must be positive")


@dataclass(frozen=True)
class Feedforward:
    """The desired follower speed and steering, their estimated rates, and the time."""

    t_us: int | None = None
    v_fd: float = 0.0
    phi_fd: float = 0.0
    v_fd_rate: float = 0.0
    phi_fd_rate: float = 0.0


@dataclass(frozen=True)
class Memory:
    ff: Feedforward = Feedforward()
    s: np.ndarray | None = None          # last error-block Riccati solution (warm start)
    k_good: np.ndarray | None = None     # last good gain
    t_good_us: int | None = None
    riccati_failures: int = 0
    integral: tuple[float, float] = (0.0, 0.0)   # sdre's integral action (N m, rad); sdre_nn leaves it 0


def require_thesis_formation(name: str, params: FollowerParams) -> None:
    if params.formation != "thesis":
        raise ValueError(f"{name} is derived for the thesis formation only, not {params.formation!r}")


def check(params: FollowerParams[Gains]) -> None:
    params.gains.validate()
    require_thesis_formation(NAME, params)


def init(params: FollowerParams[Gains], seed: int | tuple[int, ...]) -> Memory:
    check(params)
    return Memory()


def sdc_params(model: VehicleModel, g: Gains, speed_mps: float = 0.0) -> sdc.SdcParams:
    """The SDC matrices' parameters: the body and the resistance the robot's configuration
    says (``VehicleModel``, the viscous part at ``speed_mps``), the splitting gains."""
    rear_n, front_n = model.axle_resistance_n(speed_mps)
    return sdc.SdcParams(model.length_m, model.mass_kg, model.wheel_radius_m, model.steer_tau_s,
                         rear_n, front_n, model.lateral_resistance_n, g.alpha, g.alpha1,
                         g.lambda_per_s, g.z0, a46_as_printed=getattr(g, "a46", "corrected") == "printed")


def feedforward(leader: LeaderState, setpoint: FormationSetpoint, model: VehicleModel, previous: Feedforward,
                t_us: int, timing: TickTiming, filter_s: float, min_speed_mps: float) -> Feedforward:
    """Rigid-formation v_FD, phi_FD and their filtered rates; the rates start from zero on the
    first tick and after a gap (``timing.restart``, see ``api.tick_timing``)."""
    w_l = leader.yaw_rate_radps
    v_fd = leader.speed_mps - w_l * setpoint.separation_m * math.sin(setpoint.bearing_rad)
    phi_fd = steering_for_yaw_rate(w_l, v_fd, model, min_speed_mps)
    if previous.t_us is None or timing.restart:
        return Feedforward(t_us, v_fd, phi_fd, 0.0, 0.0)
    dt_s = timing.dt_s
    blend = dt_s / (filter_s + dt_s)
    v_rate = previous.v_fd_rate + blend * ((v_fd - previous.v_fd) / dt_s - previous.v_fd_rate)
    phi_rate = previous.phi_fd_rate + blend * ((phi_fd - previous.phi_fd) / dt_s - previous.phi_fd_rate)
    return Feedforward(t_us, v_fd, phi_fd, v_rate, phi_rate)


def error_state(follower: VehicleState, leader: LeaderState, setpoint: FormationSetpoint, ff: Feedforward,
                model: VehicleModel, z0: float) -> tuple[np.ndarray, sdc.Operating, FormationErrors]:
    err = formation_errors(leader.x_m, leader.y_m, leader.heading_rad, follower.x_m, follower.y_m,
                           follower.heading_rad, setpoint.separation_m, setpoint.bearing_rad, model.d_m)
    e = np.array((err.e1_m, err.e2_m, err.e3_rad, ff.v_fd - follower.speed_mps, ff.phi_fd - follower.steer_rad, z0))
    op = sdc.Operating(leader.speed_mps, leader.yaw_rate_radps, err.separation_m, err.bearing_rad,
                       ff.v_fd, ff.phi_fd, ff.v_fd_rate, ff.phi_fd_rate)
    return e, op, err


@dataclass(frozen=True)
class GainOutcome:
    k: np.ndarray | None        # None: safe stop
    s: np.ndarray | None
    k_good: np.ndarray | None
    t_good_us: int | None
    failures: int
    newton_steps: int


@functools.lru_cache(maxsize=32)
def care_problem(b41: float, b52: float, q_diag: tuple[float, ...], r_diag: tuple[float, ...]) -> riccati.BiasedProblem:
    """The fixed part of the SDRE's Riccati problem (B, Q, R), built once per set of gains."""
    b = np.zeros((6, 2))
    b[3, 0], b[4, 1] = b41, b52
    return riccati.BiasedProblem.of(b, np.diag(q_diag), np.diag(r_diag))


def problem_for(p: sdc.SdcParams, q_diag: tuple[float, ...], r_diag: tuple[float, ...]) -> riccati.BiasedProblem:
    b = sdc.b_matrix(p)
    return care_problem(float(b[3, 0]), float(b[4, 1]), tuple(q_diag), tuple(r_diag))


def riccati_gain(problem: riccati.BiasedProblem, a: np.ndarray, t_us: int, tol: float, hold_s: float,
                 s_warm: np.ndarray | None, k_good: np.ndarray | None, t_good_us: int | None,
                 failures: int) -> GainOutcome:
    """K(E) with the defined fallback: last good gain for ``hold_s``, then a safe stop."""
    try:
        k, sol = riccati.gain_with_bias(problem, a, warm=s_warm, tol=tol)
    except riccati.RiccatiError:
        failures += 1
        if k_good is not None and t_good_us is not None and (t_us - t_good_us) * 1e-6 <= hold_s:
            return GainOutcome(k_good, None, k_good, t_good_us, failures, -1)
        return GainOutcome(None, None, k_good, t_good_us, failures, -1)
    k.setflags(write=False)
    return GainOutcome(k, sol.s, k, t_us, failures, sol.newton_steps if sol.method == "newton" else 0)


@dataclass(frozen=True)
class Tick:
    """One tick of the SDRE core: the feed-forward, the error state, the gain (or None)."""

    dt_s: float                  # bounded (``api.tick_timing``)
    ff: Feedforward
    e: np.ndarray
    err: FormationErrors
    k: np.ndarray | None
    s: np.ndarray | None         # this tick's error-block solution, None after a failure
    failures: int
    newton_steps: int


def solve_tick(follower: VehicleState, leader: LeaderState, setpoint: FormationSetpoint,
               params: FollowerParams, p: sdc.SdcParams, friction: bool, memory: Memory,
               steer_rate: bool | None = None) -> tuple[Tick, Memory]:
    """Feed-forward, E, A(E) (section 7 with ``friction``, section 8's nominal without) and K(E)
    with the fallback; shared by ``sdre`` and ``sdre_nn`` (whose gains carry the same names)."""
    g = params.gains
    model = params.model
    timing = tick_timing(follower.t_us, memory.ff.t_us, params.nominal_dt_s)
    ff = feedforward(leader, setpoint, model, memory.ff, follower.t_us, timing, g.rate_filter_s, g.min_speed_mps)
    e, op, err = error_state(follower, leader, setpoint, ff, model, g.z0)
    out = riccati_gain(problem_for(p, g.q_diag, g.r_diag), sdc.a_matrix(e, op, p, friction, steer_rate), follower.t_us,
                       g.riccati_tol, g.fallback_hold_s, memory.s, memory.k_good, memory.t_good_us,
                       memory.riccati_failures)
    tick = Tick(timing.dt_s, ff, e, err, out.k, out.s, out.failures, out.newton_steps)
    return tick, dataclasses.replace(memory, ff=ff, s=out.s if out.s is not None else memory.s, k_good=out.k_good,
                                     t_good_us=out.t_good_us, riccati_failures=out.failures)


def core_internals(tick: Tick, leader: LeaderState) -> dict[str, float]:
    return {"e1_m": tick.err.e1_m, "e2_m": tick.err.e2_m, "e3_rad": tick.err.e3_rad,
            "v_fd_mps": tick.ff.v_fd, "phi_fd_rad": tick.ff.phi_fd, "w_fd_radps": leader.yaw_rate_radps,
            "e_v_mps": float(tick.e[3]), "e_phi_rad": float(tick.e[4]),
            "v_fd_rate_mps2": tick.ff.v_fd_rate, "phi_fd_rate_radps": tick.ff.phi_fd_rate,
            "riccati_failures": float(tick.failures), "newton_steps": float(tick.newton_steps)}


def integrate(integral: tuple[float, float], signal: tuple[float, float], command: tuple[float, float],
              speed_mps: float, params: FollowerParams[Gains], dt_s: float) -> tuple[float, float]:
    """(I_tau, I_u) one step on: each channel's integral moves by ``ki * signal * dt`` unless its
    term is off (ki = 0), its command is at or beyond the actuator's limit with the signal
    pushing further, or (steering) the robot stands; then it is clipped to its bound."""
    g, model = params.gains, params.model
    out = []
    for i, (acc, sig, cmd, rate, bound, limit) in enumerate(zip(
            integral, signal, command, g.ki_per_s, (g.i_limit_n_m, g.i_limit_rad),
            (model.drive_torque_limit_n_m, model.steer_limit_rad))):
        saturated = (cmd >= limit and sig > 0.0) or (cmd <= -limit and sig < 0.0)
        standing = i == 1 and abs(speed_mps) < g.min_speed_mps     # steering moves nothing at rest
        if rate > 0.0 and not saturated and not standing and math.isfinite(sig):
            acc = clip(acc + rate * sig * dt_s, bound)
        out.append(acc)
    return out[0], out[1]


def step(follower: VehicleState, leader: LeaderState, setpoint: FormationSetpoint, params: FollowerParams[Gains],
         memory: Memory, noise: np.ndarray | None = None) -> StepResult:
    tick, memory = solve_tick(follower, leader, setpoint, params,
                              sdc_params(params.model, params.gains, follower.speed_mps), True, memory)
    i_tau, i_u = memory.integral
    if tick.k is None:                 # no gain: safe stop, the integrals held
        tau_opt = u_opt = tau = u = 0.0
    else:
        tau_opt, u_opt = (-(tick.k @ tick.e)).tolist()
        tau, u = tau_opt + i_tau, u_opt + i_u
        sig_tau, sig_u = (-(tick.k[:, :3] @ tick.e[:3])).tolist()     # the position part of -K E
        integral = integrate(memory.integral, (sig_tau, sig_u), (tau, u), follower.speed_mps, params, tick.dt_s)
        memory = dataclasses.replace(memory, integral=integral)
    internals = core_internals(tick, leader) | {"u_opt_tau_n_m": tau_opt, "u_opt_steer_rad": u_opt,
                                                "integral_tau_n_m": i_tau, "integral_steer_rad": i_u}
    return StepResult(DriveCommand(follower.t_us, tau, u), memory, internals)
