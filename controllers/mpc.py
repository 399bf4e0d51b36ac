"""A constrained model-predictive follower: the baseline a control engineer would pick today,
beside the thesis laws. Not in the thesis.

Model. Section 7's error system in its state-dependent form, E' = A(E) E + B u with E = (e1,
e2, e3, e_v, e_phi, z) and u = (drive torque, steering command) (``controllers.sdc``, the
nominal friction as ``sdre`` has it), frozen at this tick's E over the horizon (linearised
along the desired motion, as the SDRE freezes it for its Riccati equation) and discretised at
the control period h: A_d = I + A h + A^2 h^2 / 2, B_d = (I h + A h^2 / 2) B.

Cost, the continuous one the SDRE minimises sampled: sum over k = 1..N-1 of
(x_k' Q x_k + du_{k-1}' R du_{k-1}) h, plus du_{N-1}' R du_{N-1} h and the terminal x_N' S x_N,
S the error block of this tick's CARE solution (``riccati.gain_with_bias``: the cost-to-go of
the infinite-horizon law beyond the horizon), du = u - u_ss the input's departure from the one
that holds zero error (B u_ss = -A's bias column times z). Q and R are ``sdre``'s (R in
physical units).

Constraints, hard: |tau_k| <= the drive torque limit (the law model's: the guard's cap), |phi_k|
<= the steering limit, |phi_k - phi_{k-1}| <= the slew limit times h (phi_{-1}: the last
command). Horizon N (``horizon``, 25: 0.5 s, twice the servo's time constant, so that a
steering change is seen to act within it).

Offset-free: ``sdre``'s integral action, unchanged (its gains ``ki_per_s``, ``i_limit_n_m``,
``i_limit_rad``; the signal the position part of the CARE gain's command, -K_p(E) e_p). Its
integral I is the estimate of the input error d (a friction other than the nominal one, a
steering trim): the plan is made for the wheels' input v = u - I, with the constraints on u
itself (each bound moved by I), so the command u = v_0 + I keeps every limit and a standing
input error leaves no standing formation error.

Solver. The condensed QP in the 2N inputs, solved with OSQP (the ``osqp`` package, the
``[mpc]`` extra; imported at the first tick: a robot without it refuses the controller when
it is configured or selected), set up afresh each tick (the same sparsity; the law stays pure:
the memory holds the last plan, not a solver) and warm-started from the last plan shifted by
one step. Its budget is ``max_iter`` iterations (deterministic: a HIL run is the same on any
machine); a solve that ends without ``solved`` falls back to the last plan shifted, for at most
``fallback_hold_s``, then a safe stop (no torque, the steering turned back towards neutral
within its slew limit); both counted. Every command, the fallbacks' included, keeps the
steering's slew limit.
"""

from __future__ import annotations

import functools
from dataclasses import dataclass

import numpy as np

from firmware_py.controllers import riccati, sdc, sdre
from firmware_py.controllers.api import FollowerParams, StepResult, check_signs, tick_timing
from firmware_py.kernel.messages import DriveCommand, FormationSetpoint, LeaderState, VehicleState

NAME = "mpc"
PARAM_PREFIX = "MPC_"    # its parameters over MAVLink: MPC_<GAIN>
WIRE_INDEX = 5          # FOLL_CTRL and MAV_CMD_USER_2 param1 name it by this number
N_NOISE_INPUTS = 0      # no neural network: the thesis input-noise test does not apply
N_STATES, N_INPUTS = 6, 2


@dataclass(frozen=True)
class Gains:
    horizon: int = 25                    # steps of the control period (0.5 s at 50 Hz)
    q_diag: tuple[float, ...] = sdre.Gains.q_diag
    r_diag: tuple[float, ...] = sdre.Gains.r_diag
    alpha: float = sdre.Gains.alpha
    alpha1: float = sdre.Gains.alpha1
    lambda_per_s: float = sdre.Gains.lambda_per_s
    z0: float = sdre.Gains.z0
    rate_filter_s: float = sdre.Gains.rate_filter_s
    min_speed_mps: float = sdre.Gains.min_speed_mps
    ki_per_s: tuple[float, ...] = sdre.Gains.ki_per_s
    i_limit_n_m: float = sdre.Gains.i_limit_n_m
    i_limit_rad: float = sdre.Gains.i_limit_rad
    max_iter: int = 200                  # OSQP's budget per tick (deterministic)
    eps: float = 1e-4                    # OSQP's absolute and relative tolerance
    fallback_hold_s: float = 0.5         # the last plan, shifted, this long; then a safe stop

    def validate(self) -> None:
        sdre.check_weights(self.q_diag, self.r_diag)
        if not (isinstance(self.horizon, int) and 2 <= self.horizon <= 200):
            raise ValueError(f"gain horizon must be an integer in 2..200, got {self.horizon!r}")
        if not (isinstance(self.max_iter, int) and self.max_iter >= 1):
            raise ValueError(f"gain max_iter must be a positive integer, got {self.max_iter!r}")
        check_signs(self, ("lambda_per_s", "z0", "eps"),
                    ("rate_filter_s", "fallback_hold_s",
                     "i_limit_n_m", "i_limit_rad"))
        sdre.check_integral(self)


@dataclass(frozen=True)
class Memory:
    ff: sdre.Feedforward = sdre.Feedforward()
    s: np.ndarray | None = None          # the last CARE solution (warm start and terminal cost)
    plan: np.ndarray | None = None       # the last solved plan (2N: tau_0, phi_0, tau_1, ...), read-only
    t_plan_us: int | None = None         # when it was solved
    last_steer_rad: float | None = None  # the last command's steering (the slew constraint's start)
    solves: int = 0
    fallbacks: int = 0                   # ticks on the shifted plan
    safe_stops: int = 0                  # ticks with no plan to fall back on
    integral: tuple[float, float] = (0.0, 0.0)   # (N m, rad): the input error's estimate (offset-free)


def solver_available() -> bool:
    try:
        import osqp  # noqa: F401
    except ImportError:
        return False
    return True


def check(params: FollowerParams[Gains]) -> None:
    params.gains.validate()
    sdre.require_thesis_formation(NAME, params)
    if not solver_available():
        raise ValueError("controller mpc needs the osqp package: pip install 'firmware_py[mpc]'")


def init(params: FollowerParams[Gains], seed: int | tuple[int, ...]) -> Memory:
    check(params)
    return Memory()


def discretise(a: np.ndarray, b: np.ndarray, h: float) -> tuple[np.ndarray, np.ndarray]:
    """A_d = I + A h + A^2 h^2/2, B_d = (I h + A h^2/2) B."""
    ah = a * h
    ad = np.eye(a.shape[0]) + ah + 0.5 * ah @ ah
    bd = (np.eye(a.shape[0]) * h + 0.5 * ah * h) @ b
    return ad, bd


def condensed(ad: np.ndarray, bd: np.ndarray, n: int) -> tuple[np.ndarray, np.ndarray]:
    """(Phi, Gamma) with x_1..x_N = Phi x_0 + Gamma U: Phi (6N, 6), Gamma (6N, 2N)."""
    powers = np.empty((n + 1, N_STATES, N_STATES))
    powers[0] = np.eye(N_STATES)
    for k in range(1, n + 1):
        powers[k] = ad @ powers[k - 1]
    pb = powers[:n] @ bd                                  # (n, 6, 2): A_d^k B_d
    i, j = np.indices((n, n))
    lag = i - j
    blocks = np.where((lag >= 0)[..., None, None], pb[np.clip(lag, 0, None)], 0.0)   # (n, n, 6, 2)
    gamma = blocks.transpose(0, 2, 1, 3).reshape(n * N_STATES, n * N_INPUTS)
    return powers[1:].reshape(n * N_STATES, N_STATES), gamma


@functools.lru_cache(maxsize=8)
def _constraint_matrix(n: int):
    """Rows: every input (its box), then the steering's N differences (the slew)."""
    import scipy.sparse as sp
    m = n * N_INPUTS
    eye = sp.identity(m, format="csc")
    rows, cols, vals = [], [], []
    for k in range(n):
        rows.append(k)
        cols.append(2 * k + 1)
        vals.append(1.0)
        if k:
            rows.append(k)
            cols.append(2 * k - 1)
            vals.append(-1.0)
    slew = sp.csc_matrix((vals, (rows, cols)), shape=(n, m))
    return sp.vstack([eye, slew], format="csc")


@dataclass(frozen=True)
class Plan:
    inputs: np.ndarray | None            # (2N,) or None when the solve failed
    status: str
    iterations: int


def solve_plan(x0: np.ndarray, a: np.ndarray, b: np.ndarray, s_terminal: np.ndarray, q: np.ndarray,
               r: np.ndarray, h: float, n: int, tau_limit: float, steer_limit: float, slew: float,
               last_steer: float, warm: np.ndarray | None, max_iter: int, eps: float,
               offset: tuple[float, float] = (0.0, 0.0)) -> Plan:
    """One constrained QP: the plan that minimises the cost from ``x0`` (module docstring).
    ``offset``: the integral I; the QP's variables are v = u - I, the plan returned is u."""
    import osqp
    import scipy.sparse as sp
    ad, bd = discretise(a, b, h)
    phi, gamma = condensed(ad, bd, n)
    qbar = np.tile(q * h, n)                               # the stage weights of x_1..x_N (diagonal)
    qg = gamma * qbar[:, None]
    term = slice((n - 1) * N_STATES, n * N_STATES)          # x_N: the terminal cost instead
    qg[term] = s_terminal @ gamma[term]
    hess = 2.0 * (gamma.T @ qg)
    hess[np.diag_indices_from(hess)] += 2.0 * np.tile(r * h, n)
    free = phi @ x0
    wx = free * qbar
    wx[term] = s_terminal @ free[term]
    grad = 2.0 * (gamma.T @ wx)
    # the inputs are weighted as departures from the ones that hold zero error (u_ss: B u_ss =
    # -A e_z z, the bias column): weighting them absolutely would pull the plan off the
    # formation by what holding it costs (the friction's torque, the turn's steering)
    u_ss = -(a[:, N_STATES - 1] * x0[N_STATES - 1]) @ np.linalg.pinv(b).T
    grad -= 2.0 * np.tile(r * h * u_ss, n)
    m = n * N_INPUTS
    limits = np.tile((tau_limit, steer_limit), n)
    step = slew * h
    off = np.tile(offset, n)
    lo = np.concatenate((-limits - off, np.full(n, -step)))
    hi = np.concatenate((limits - off, np.full(n, step)))
    lo[m] += last_steer - offset[1]                         # phi_0 - phi_{-1}, phi_{-1} the last command
    hi[m] += last_steer - offset[1]
    solver = osqp.OSQP()
    solver.setup(P=sp.triu(sp.csc_matrix(0.5 * (hess + hess.T)), format="csc"), q=grad, A=_constraint_matrix(n),
                 l=lo, u=hi, verbose=False, warm_starting=True, polishing=False, max_iter=max_iter,
                 eps_abs=eps, eps_rel=eps)
    if warm is not None and warm.shape == (m,):
        solver.warm_start(x=warm - off)
    res = solver.solve(raise_error=False)
    status = str(res.info.status)
    ok = status == "solved" and res.x is not None and np.isfinite(res.x).all()
    return Plan(project(res.x + off, tau_limit, steer_limit, step, last_steer) if ok else None, status,
                int(res.info.iter))


def project(plan: np.ndarray, tau_limit: float, steer_limit: float, step: float, last_steer: float) -> np.ndarray:
    """The plan moved onto the constraints exactly (OSQP meets them to its tolerance, a few
    1e-3 rad after its scaling): each torque clipped, each steering clipped to its step from
    the one before and then to the limit."""
    out = np.array(plan, dtype=float)
    np.clip(out[0::2], -tau_limit, tau_limit, out=out[0::2])
    prev = min(max(last_steer, -steer_limit), steer_limit)
    for k in range(1, out.size, 2):
        prev = min(max(out[k], prev - step, -steer_limit), prev + step, steer_limit)
        out[k] = prev
    return out


def step(follower: VehicleState, leader: LeaderState, setpoint: FormationSetpoint, params: FollowerParams[Gains],
         memory: Memory, noise: np.ndarray | None = None) -> StepResult:
    g, model = params.gains, params.model
    n = g.horizon
    timing = tick_timing(follower.t_us, memory.ff.t_us, params.nominal_dt_s)
    ff = sdre.feedforward(leader, setpoint, model, memory.ff, follower.t_us, timing, g.rate_filter_s, g.min_speed_mps)
    e, op, err = sdre.error_state(follower, leader, setpoint, ff, model, g.z0)
    p = sdre.sdc_params(model, g, follower.speed_mps)
    a = sdc.a_matrix(e, op, p, True)
    b = sdc.b_matrix(p)
    problem = sdre.problem_for(p, g.q_diag, g.r_diag)
    s_block = k = None
    try:
        k, sol = riccati.gain_with_bias(problem, a, warm=memory.s)
        s_block = sol.s
    except riccati.RiccatiError:
        pass
    last_steer = follower.steer_rad if memory.last_steer_rad is None else memory.last_steer_rad
    warm = None
    if memory.plan is not None:
        warm = np.concatenate((memory.plan[N_INPUTS:], memory.plan[-N_INPUTS:]))
    plan = None
    iterations = 0
    if s_block is not None and np.isfinite(e).all() and np.isfinite(a).all():
        s6 = np.zeros((N_STATES, N_STATES))
        s6[:5, :5] = s_block
        result = solve_plan(e, a, b, s6, np.asarray(g.q_diag, float), np.asarray(g.r_diag, float),
                            params.nominal_dt_s, n, model.drive_torque_limit_n_m, model.steer_limit_rad,
                            model.steer_rate_limit_radps, last_steer, warm, g.max_iter, g.eps, memory.integral)
        plan, iterations = result.inputs, result.iterations
    solves, fallbacks, safe, integral = memory.solves, memory.fallbacks, memory.safe_stops, memory.integral
    if plan is not None:
        plan.setflags(write=False)
        tau, u = float(plan[0]), float(plan[1])
        new_plan, t_plan = plan, follower.t_us
        solves += 1
        signal = (-(k[:, :3] @ e[:3])).tolist()             # sdre's integral: the position part of -K E
        integral = sdre.integrate(integral, (signal[0], signal[1]), (tau, u), follower.speed_mps, params, timing.dt_s)
    elif (memory.plan is not None and memory.t_plan_us is not None
          and (follower.t_us - memory.t_plan_us) * 1e-6 <= g.fallback_hold_s):
        shifted = np.concatenate((memory.plan[N_INPUTS:], memory.plan[-N_INPUTS:]))
        shifted.setflags(write=False)
        tau, u = float(shifted[0]), float(shifted[1])
        new_plan, t_plan = shifted, memory.t_plan_us
        fallbacks += 1
    else:
        # the safe stop: no drive torque, the wheels turned back towards straight no faster
        # than the steering's own slew limit allows in a period
        step = model.steer_rate_limit_radps * params.nominal_dt_s
        tau, u = 0.0, max(-step, min(step, 0.0 - last_steer)) + last_steer
        new_plan, t_plan = None, memory.t_plan_us
        safe += 1
    internals = {"e1_m": err.e1_m, "e2_m": err.e2_m, "e3_rad": err.e3_rad, "v_fd_mps": ff.v_fd, "phi_fd_rad": ff.phi_fd,
                 "e_v_mps": float(e[3]), "e_phi_rad": float(e[4]), "qp_iterations": float(iterations),
                 "qp_solved": float(plan is not None), "fallbacks": float(fallbacks), "safe_stops": float(safe),
                 "integral_tau_n_m": memory.integral[0], "integral_steer_rad": memory.integral[1]}
    memory = Memory(ff, s_block if s_block is not None else memory.s, new_plan, t_plan, u, solves, fallbacks, safe,
                    integral)
    return StepResult(DriveCommand(follower.t_us, tau, u), memory, internals)
