"""The car-like robot as the thesis controllers assume it (sections 2-3).

State (x, y, theta, v, phi): CG position, heading, longitudinal speed, steering angle.

* Kinematics (16)/(30)/(31) with a = b = d = L/2:
  x' = v cos(theta) - d w sin(theta),  y' = v sin(theta) + d w cos(theta),  theta' = w,
  w = v tan(phi) / L.
* Drive dynamics (75) with tau = r F_dr:
  v' = tau/(r m) - (s(v) (F_uR + F_uF cos(phi) + F_w |sin(phi)|) + c_v v)/m + d v^2 tan^2(phi) / L^2,
  c_v a viscous resistance (``friction_viscous_n_per_mps``, not in the thesis: 0 by default).
* Steering lag (23): phi' = (u - phi)/tau_s.

Two departures from the printed model, both identical to it in the thesis's runs (forward
motion, left turns): the friction forces resist the motion, ``s(v) = clip(v / v_eps, -1, 1)``
(so a standing robot is not pushed backwards), and the lateral term uses |sin(phi)| (a
cornering force brakes in right turns too; as printed it would push the robot forwards).

Known property of (75), kept because it is the model the thesis controllers are designed
on: the term d v^2 tan^2(phi)/L^2 (the CG's lateral velocity times the yaw rate) is there
but the longitudinal share of the front wheel's lateral constraint force, which would
cancel it, is not (the thesis treats F_w as a given friction). So a turning robot gains
d w^2 of acceleration: 0.003 m/s^2 in the thesis scenario, but at 10 m/s and full steering
it exceeds the friction and the model runs away. A richer plant (inertia, slip) would fix
it; the scenarios stay inside the envelope where it does not matter.

Limits: the drive torque is clipped to +-``drive_torque_limit_n_m`` and the steering command
to +-``steer_limit_rad`` before it enters the lag, so phi never leaves the mechanical range.

Integration: classic fixed-step RK4, step <= 1 ms, with the input held over each control
period (sample and hold), so the plant is integrated independently of the control rate.

A second plant, structurally different from the design model (``[plant] model =
"single_track"``): the CommonRoad single-track model with tire slip (``st``, Althoff and
Wuersching, "CommonRoad: Vehicle Models", the ``commonroad-vehicle-models`` library's
``vehicle_dynamics_st``), with yaw inertia, linear tire forces proportional to the axle loads
(with load transfer) and a side-slip state. It is driven as the thesis plant is: the steering
through the lag (23), its rate ``(u - phi) / tau_s`` the model's steering-velocity input; the
drive torque as the model's longitudinal-acceleration input, ``(tau / r - s(v) (F_uR +
F_uF)) / m`` (the thesis's rolling friction; its lateral friction F_w is the tires' now). The
state is (x, y, theta, v, phi, w, beta): the CG, the heading, the CG's speed, the steering
angle, the yaw rate and the slip angle at the CG; the CG's velocity points along theta + beta.
Below 0.1 m/s the library switches to its kinematic model; reversing takes that branch too
(its tire equations assume forward motion and in reverse spin the body up without bound:
``_kinematic_st``, the library's branch written out for it). The thesis robot's parameters
for it (``PlantParams``' defaults): mass, wheelbase and CG (at L/2) are the thesis's; the rest
are not in the thesis and come from the F1/10 car's parameter set of the F1TENTH gym (a
1/10 car on the same library's model: 3.74 kg, wheelbase 0.3302 m, I_z 0.04712 kg m^2, CG
height 0.074 m, friction coefficient 1.0489, cornering stiffness 4.718 / 5.4562 per rad
front / rear): the yaw inertia scaled by m L^2 (0.506 kg m^2), the CG height by L (0.177 m),
the friction coefficient as it is, and the cornering stiffness -- normalised by the axle
load, so scale-free -- the mean of front and rear (5.09 per rad: the library's model takes
one for both axles). ``single_track_drift`` (``std``, with wheel dynamics) is named in the
format and refused until its tire parameters are derived.
"""

from __future__ import annotations

import collections
import math
from dataclasses import dataclass
from functools import lru_cache
from typing import Literal, get_args

from firmware_py.controllers.vehicle import VehicleModel
from firmware_py.kernel import thesis_robot
from firmware_py.kernel.tables import positive, ranged

PlantModel = Literal["thesis", "single_track", "single_track_drift"]
PLANT_MODELS: tuple[str, ...] = get_args(PlantModel)
SUPPORTED_MODELS = ("thesis", "single_track")
GRAVITY_MPS2 = 9.81
KINEMATIC_BELOW_MPS = 0.1          # the library's st switches to its kinematic model below this speed


@dataclass(frozen=True, slots=True)
class PlantParams:
    model: PlantModel = "thesis"
    mass_kg: float = positive(thesis_robot.MASS_KG, 1e5)
    length_m: float = positive(thesis_robot.LENGTH_M, 50.0)
    wheel_radius_m: float = positive(thesis_robot.WHEEL_RADIUS_M, 5.0)
    steer_tau_s: float = positive(thesis_robot.STEER_TAU_S, 5.0)
    friction_rear_n: float = ranged(thesis_robot.FRICTION_REAR_N, 0.0, 1e6)       # F_uR
    friction_front_n: float = ranged(thesis_robot.FRICTION_FRONT_N, 0.0, 1e6)      # F_uF
    friction_lateral_n: float = ranged(thesis_robot.FRICTION_LATERAL_N, 0.0, 1e6)    # F_w
    steer_limit_rad: float = positive(thesis_robot.STEER_LIMIT_RAD, 1.5)
    drive_torque_limit_n_m: float = positive(thesis_robot.DRIVE_TORQUE_LIMIT_N_M, 1e6)
    friction_speed_eps_mps: float = positive(0.05, 10.0)  # below this speed Coulomb friction fades linearly
    friction_viscous_n_per_mps: float = ranged(0.0, 0.0, 1e6)   # c_v: a resistance growing with the speed (air, bearings)
    steer_rate_limit_radps: float = positive(thesis_robot.STEER_RATE_LIMIT_RADPS, 100.0)   # slew limit of the steering command (servo, 0.13 s/60 deg)
    # the single-track model's (see the module docstring for where each comes from)
    yaw_inertia_kg_m2: float = positive(0.506, 1e6)
    cg_height_m: float = positive(0.177, 10.0)
    friction_coefficient: float = positive(1.0489, 5.0)
    cornering_stiffness_per_rad: float = positive(5.09, 100.0)
    # the drive wheels' longitudinal slip stiffness per unit load (F_x = C kappa F_z): what the
    # encoder sees (the wheel turns at v (1 + kappa)); 0: the wheels roll at the body's speed
    wheel_slip_stiffness: float = ranged(0.0, 0.0, 1000.0)

    def wheel_slip_per_n_m(self) -> float:
        """kappa per newton-metre of drive torque: 1 / (r C F_z), F_z the rear axle's load
        (the CG at L/2: half the weight); 0 without slip."""
        c = self.wheel_slip_stiffness
        return 0.0 if c == 0.0 else 1.0 / (self.wheel_radius_m * c * 0.5 * self.mass_kg * GRAVITY_MPS2)

    def nominal_model(self) -> VehicleModel:
        """What the controllers are designed with: this body and its limits, not its friction."""
        return VehicleModel(self.mass_kg, self.length_m, self.wheel_radius_m, self.steer_tau_s,
                            self.steer_limit_rad, self.drive_torque_limit_n_m)


def clip_inputs(tau_n_m: float, steer_cmd_rad: float, p: PlantParams) -> tuple[float, float]:
    """The actuator limits; a non-finite input is refused (the runtime must never send one)."""
    if not (math.isfinite(tau_n_m) and math.isfinite(steer_cmd_rad)):
        raise ValueError(f"non-finite plant input tau={tau_n_m!r} u={steer_cmd_rad!r}")
    tl, sl = p.drive_torque_limit_n_m, p.steer_limit_rad
    return min(max(tau_n_m, -tl), tl), min(max(steer_cmd_rad, -sl), sl)


# x_m, y_m, heading_rad, speed_mps, steer_rad (single_track: then yaw_rate_radps, slip_rad)
State = tuple[float, ...]


def start_state(x_m: float, y_m: float, heading_rad: float, speed_mps: float, steer_rad: float,
                p: PlantParams) -> State:
    """The plant's state for a pose, speed and steering angle: for the single-track model
    rolling without slip at them (the kinematic yaw rate and slip angle)."""
    if p.model == "thesis":
        return (x_m, y_m, heading_rad, speed_mps, steer_rad)
    tan = math.tan(steer_rad)
    return (x_m, y_m, heading_rad, speed_mps, steer_rad, speed_mps * tan / p.length_m,
            math.atan(0.5 * tan))


def _rhs(tau_n_m: float, steer_cmd_rad: float, p: PlantParams):
    """The right-hand side for inputs already inside the limits, as a closure over the
    constants (the innermost code of every simulation: kept to local names)."""
    length = p.length_m
    d = 0.5 * length
    inv_l = 1.0 / length
    inv_m = 1.0 / p.mass_kg
    inv_eps = 1.0 / p.friction_speed_eps_mps
    f_r, f_f, f_w = p.friction_rear_n, p.friction_front_n, p.friction_lateral_n
    c_v = p.friction_viscous_n_per_mps
    drive = tau_n_m / p.wheel_radius_m
    u = steer_cmd_rad
    inv_tau_s = 1.0 / p.steer_tau_s
    cos, sin, tan = math.cos, math.sin, math.tan

    def f(th: float, v: float, phi: float) -> State:
        w = v * tan(phi) * inv_l
        c = cos(th)
        s = sin(th)
        sv = v * inv_eps
        sv = 1.0 if sv > 1.0 else (-1.0 if sv < -1.0 else sv)
        sp = sin(phi)
        friction = sv * (f_r + f_f * cos(phi) + f_w * (sp if sp >= 0.0 else -sp)) + c_v * v
        return (v * c - d * w * s, v * s + d * w * c, w,
                (drive - friction) * inv_m + d * w * w, (u - phi) * inv_tau_s)

    return f


def derivative(state: State, tau_n_m: float, steer_cmd_rad: float, p: PlantParams) -> State:
    """State derivative for inputs already inside the limits (see ``clip_inputs``)."""
    if p.model != "thesis":
        return _single_track_rhs(tau_n_m, steer_cmd_rad, p)(state)
    return _rhs(tau_n_m, steer_cmd_rad, p)(state[2], state[3], state[4])


def integrate(state: State, tau_n_m: float, steer_cmd_rad: float, p: PlantParams, step_s: float,
              steps: int) -> State:
    """``steps`` RK4 steps of ``step_s`` with the (clipped) input held constant."""
    if p.model != "thesis":
        return _integrate_single_track(state, *clip_inputs(tau_n_m, steer_cmd_rad, p), p, step_s, steps)
    f = _rhs(*clip_inputs(tau_n_m, steer_cmd_rad, p), p)
    h = step_s
    h2 = 0.5 * h
    h6 = h / 6.0
    x, y, th, v, phi = state
    for _ in range(steps):
        k1 = f(th, v, phi)
        k2 = f(th + h2 * k1[2], v + h2 * k1[3], phi + h2 * k1[4])
        k3 = f(th + h2 * k2[2], v + h2 * k2[3], phi + h2 * k2[4])
        k4 = f(th + h * k3[2], v + h * k3[3], phi + h * k3[4])
        x += h6 * (k1[0] + 2.0 * (k2[0] + k3[0]) + k4[0])
        y += h6 * (k1[1] + 2.0 * (k2[1] + k3[1]) + k4[1])
        th += h6 * (k1[2] + 2.0 * (k2[2] + k3[2]) + k4[2])
        v += h6 * (k1[3] + 2.0 * (k2[3] + k3[3]) + k4[3])
        phi += h6 * (k1[4] + 2.0 * (k2[4] + k3[4]) + k4[4])
    return (x, y, th, v, phi)


class DelayedInputs:
    """A plant's inputs as its robot's hardware gives them, ``(from t_us, tau, u)`` in world
    time, acting ``delay_us`` later (the path from the PWM write to the ESC and servo)."""

    def __init__(self, tau_n_m: float, steer_cmd_rad: float, delay_us: int = 0) -> None:
        self.delay_us = int(delay_us)
        self._q: collections.deque[tuple[int, float, float]] = collections.deque([(-(1 << 62), tau_n_m, steer_cmd_rad)])

    def push(self, t_us: int, tau_n_m: float, steer_cmd_rad: float) -> None:
        self._q.append((int(t_us), tau_n_m, steer_cmd_rad))

    def acting(self, t_us: int) -> tuple[float, float]:
        """The input the ESC and servo act on at ``t_us``."""
        return next(e for e in reversed(self._q) if e[0] + self.delay_us <= t_us)[1:]

    def pieces(self, a_us: int, b_us: int, step_us: int = 1) -> list[tuple[int, int, float, float]]:
        """``(start, end, tau, u)`` covering ``a_us``..``b_us``: each input from the first
        multiple of ``step_us`` at or after it acts (1: from the instant it acts); inputs that
        stopped acting by ``a_us`` are dropped."""
        q, lag = self._q, self.delay_us
        while len(q) > 1 and q[1][0] + lag <= a_us:
            q.popleft()
        out = []
        for i, (t_in, tau, u) in enumerate(q):
            start = a_us if i == 0 else max(a_us, -(-(t_in + lag) // step_us) * step_us)
            end = b_us if i + 1 == len(q) else min(b_us, -(-(q[i + 1][0] + lag) // step_us) * step_us)
            if end > start:
                out.append((start, end, tau, u))
        return out


def yaw_rate(state: State, p: PlantParams) -> float:
    if p.model != "thesis":
        return state[5]
    return state[3] * math.tan(state[4]) / p.length_m


def slip_angle(state: State) -> float:
    """The slip angle at the CG (0 for the thesis plant, which does not slip)."""
    return state[6] if len(state) > 6 else 0.0


@lru_cache(maxsize=16)
def library_parameters(p: PlantParams):
    """The ``commonroad-vehicle-models`` parameter set of ``p`` (its body, tires and our limits;
    its own longitudinal and steering constraints opened wide: ours are the plant's)."""
    if p.model not in SUPPORTED_MODELS:
        raise ValueError(f"[plant] model {p.model!r} is not supported yet (one of {SUPPORTED_MODELS})")
    from vehiclemodels.vehicle_parameters import VehicleParameters
    lib = VehicleParameters()
    lib.m, lib.I_z, lib.h_s = p.mass_kg, p.yaw_inertia_kg_m2, p.cg_height_m
    lib.a = lib.b = 0.5 * p.length_m
    lib.l = p.length_m
    lib.tire.p_dy1 = p.friction_coefficient
    lib.tire.p_ky1 = -p.cornering_stiffness_per_rad * p.friction_coefficient   # C_S = -p_ky1 / p_dy1
    lib.steering.min, lib.steering.max = -p.steer_limit_rad, p.steer_limit_rad
    lib.steering.v_min, lib.steering.v_max = -1e6, 1e6
    lib.longitudinal.a_max, lib.longitudinal.v_switch = 1e6, 1e6
    lib.longitudinal.v_min, lib.longitudinal.v_max = -1e6, 1e6
    return lib


LIBRARY_KINEMATIC_BELOW_MPS = 0.1     # vehicle_dynamics_st's own switch to its kinematic model


def _kinematic_st(x: list[float], u: tuple[float, float], lib) -> list[float]:
    """The library's low-speed branch of ``vehicle_dynamics_st`` (its kinematic model at the
    CG, with the yaw rate and slip angle carried along by their kinematic derivatives), for
    any speed. The library takes it only for |v| < 0.1 m/s; its tire equations assume
    forward motion, and for v <= -0.1 m/s (a robot rolling back as it stops) their 1/v
    terms make the yaw rate grow without bound, so reversing takes this branch too."""
    from vehiclemodels.utils.vehicle_dynamics_ks_cog import vehicle_dynamics_ks_cog
    lwb = lib.a + lib.b
    steer_rate, accel = u
    f = list(vehicle_dynamics_ks_cog(x[:5], u, lib))
    tan, cos = math.tan(x[2]), math.cos(x[2])
    d_beta = lib.b * steer_rate / (lwb * cos ** 2 * (1.0 + (tan ** 2 * lib.b / lwb) ** 2))
    dd_psi = (accel * math.cos(x[6]) * tan - x[3] * math.sin(x[6]) * d_beta * tan
              + x[3] * math.cos(x[6]) * steer_rate / cos ** 2) / lwb
    return f + [dd_psi, d_beta]


def _single_track_rhs(tau_n_m: float, steer_cmd_rad: float, p: PlantParams):
    """The single-track model's right-hand side in our state order (module docstring)."""
    from vehiclemodels.vehicle_dynamics_st import vehicle_dynamics_st
    lib = library_parameters(p)
    drive, rolling, c_v = tau_n_m / p.wheel_radius_m, p.friction_rear_n + p.friction_front_n, p.friction_viscous_n_per_mps
    inv_m, inv_eps, inv_tau_s = 1.0 / p.mass_kg, 1.0 / p.friction_speed_eps_mps, 1.0 / p.steer_tau_s

    def f(s: State) -> State:
        x, y, th, v, phi, w, beta = s
        sv = min(1.0, max(-1.0, v * inv_eps))
        u = ((steer_cmd_rad - phi) * inv_tau_s, (drive - sv * rolling - c_v * v) * inv_m)
        state = [x, y, phi, v, th, w, beta]                              # the library's order
        d = (vehicle_dynamics_st(state, u, lib) if v > -LIBRARY_KINEMATIC_BELOW_MPS
             else _kinematic_st(state, u, lib))                           # (x, y, delta, v, psi, psi', beta)'
        return (d[0], d[1], d[4], d[3], d[2], d[5], d[6])

    return f


def _integrate_single_track(state: State, tau_n_m: float, steer_cmd_rad: float, p: PlantParams, step_s: float,
                            steps: int) -> State:
    f = _single_track_rhs(tau_n_m, steer_cmd_rad, p)
    h = step_s
    s = tuple(state)
    for _ in range(steps):
        k1 = f(s)
        k2 = f(tuple(a + 0.5 * h * b for a, b in zip(s, k1)))
        k3 = f(tuple(a + 0.5 * h * b for a, b in zip(s, k2)))
        k4 = f(tuple(a + h * b for a, b in zip(s, k3)))
        s = tuple(a + h / 6.0 * (b1 + 2.0 * (b2 + b3) + b4) for a, b1, b2, b3, b4 in zip(s, k1, k2, k3, k4))
    return s
