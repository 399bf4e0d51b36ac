"""State-dependent coefficient (SDC) form of the integrated error system (thesis sections 6-8).

    E = [e_F1, e_F2, e_F3, e_vF, e_phiF, z],   E' = A(E) E + B U,   U = [tau_F, u]

with e_vF = v_FD - v_F, e_phiF = phi_FD - phi_F and the stable bias state z' = -lambda z
(z = z0 held each tick). ``a_matrix`` is (156)-(196) of section 7 (with ``friction=True``) or
the nominal (226)-(266) of section 8 (``friction=False``: no friction, no desired-
acceleration terms), written with the splitting parameters alpha and alpha1 exactly as
printed, with these changes:

* a46 uses F_uF cos(phi_FD) (erratum 3; as printed, sin).
* The lateral friction is F_w sign(phi_FD) sin(phi_F): the plant's F_w |sin phi| in both
  turn directions (identical to the thesis for left turns).
* Every removable singularity is evaluated without dividing by a state:
  (cos x - 1)/x = -sin(x/2) sinc(x/2), sin x / x = sinc x, tan x / x = sinc x / cos x,
  (cos 2x - 1)/x = -2 sin x sinc x, sin 2x / x = 2 sinc 2x.

``error_rates`` is the combined error system (113) written directly from the kinematics and
(75); the tests check A(E) E + B U against it to 1e-10 on random states.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from firmware_py.kernel import thesis_robot


def sinc(x: float) -> float:
    """sin(x)/x, with its series near zero (never divides by a small number)."""
    if abs(x) < 1e-4:
        x2 = x * x
        return 1.0 - x2 / 6.0 + x2 * x2 / 120.0
    return math.sin(x) / x


def cosm1_over(x: float) -> float:
    """(cos x - 1) / x."""
    return -math.sin(0.5 * x) * sinc(0.5 * x)


@dataclass(frozen=True, slots=True)
class SdcParams:
    """What the SDC matrices need besides the state: the robot, the nominal friction, the
    splitting parameters and the bias state."""

    length_m: float = thesis_robot.LENGTH_M
    mass_kg: float = thesis_robot.MASS_KG
    wheel_radius_m: float = thesis_robot.WHEEL_RADIUS_M
    steer_tau_s: float = thesis_robot.STEER_TAU_S
    friction_rear_n: float = thesis_robot.FRICTION_REAR_N
    friction_front_n: float = thesis_robot.FRICTION_FRONT_N
    friction_lateral_n: float = thesis_robot.FRICTION_LATERAL_N
    alpha: float = 1.0
    alpha1: float = 1.0
    lambda_per_s: float = 0.01
    z0: float = 1.0
    a46_as_printed: bool = False    # erratum 3: True keeps F_uF sin(phi_FD) in a46


@dataclass(frozen=True, slots=True)
class Operating:
    """The state-dependent parameters: the leader's motion, the measured geometry, the
    desired follower speed and steering and their rates."""

    v_l: float
    w_l: float
    separation_m: float     # L_LF
    bearing_rad: float      # psi_LF
    v_fd: float
    phi_fd: float
    v_fd_rate: float = 0.0
    phi_fd_rate: float = 0.0


def b_matrix(p: SdcParams) -> np.ndarray:
    """B of (197)-(202)."""
    b = np.zeros((6, 2))
    b[3, 0] = -1.0 / (p.wheel_radius_m * p.mass_kg)
    b[4, 1] = -1.0 / p.steer_tau_s
    return b


def a_matrix(e: np.ndarray | tuple[float, ...], op: Operating, p: SdcParams, friction: bool = True,
             steer_rate: bool | None = None) -> np.ndarray:
    """A(E) of (156)-(196) (``friction=True``, section 7) or (226)-(266) (section 8 nominal).
    ``steer_rate`` (default: as ``friction``) keeps phi_FD' in a56: section 8's nominal system
    leaves it to the network with the friction, though the law computes it itself."""
    if steer_rate is None:
        steer_rate = friction
    e1, e2, e3, ev, ephi = (float(x) for x in e[:5])
    z = p.z0
    length, d = p.length_m, 0.5 * p.length_m
    al, al1 = p.alpha, p.alpha1
    v_l, w_l, llf, psi = op.v_l, op.w_l, op.separation_m, op.bearing_rad
    v_fd, phi_fd = op.v_fd, op.phi_fd

    tan_fd, tan_e = math.tan(phi_fd), math.tan(ephi)
    den = 1.0 + tan_fd * tan_e
    t1 = tan_fd / den                                   # (133)
    t2 = tan_e / den
    t2_over_e = sinc(ephi) / math.cos(ephi) / den       # T2 / e_phiF
    c3m1 = cosm1_over(e3)                               # (cos e3 - 1)/e3
    s3 = sinc(e3)                                       # sin e3 / e3
    wl_s, wl_c = w_l * llf * math.sin(psi), w_l * llf * math.cos(psi)

    a = np.zeros((6, 6))
    # row 1: (156)-(161)
    a[0, 1] = -w_l + v_fd * t1 / length - al * v_fd * t2 / length + al * ev * t2 / length - al * ev * t1 / length
    a[0, 2] = v_l * c3m1 - wl_s * c3m1 - wl_c * s3
    a[0, 3] = 1.0 + (1 - al) * al1 * e2 * t2 / length - (1 - al) * e2 * t1 / length
    a[0, 4] = ((1 - al) * (1 - al1) * ev * e2 - (1 - al) * v_fd * e2) * t2_over_e / length
    a[0, 5] = (v_l - v_fd - wl_s) / z
    # row 2: (162)-(167)
    a[1, 0] = w_l - v_fd * t1 / length + al * v_fd * t2 / length - al * ev * t2 / length + al * ev * t1 / length
    a[1, 2] = v_l * s3 + wl_c * c3m1 - wl_s * s3
    a[1, 3] = (1 - al) * e1 * t1 / length - (1 - al) * al1 * e1 * t2 / length + d * t1 / length - al * d * t2 / length
    a[1, 4] = (-(1 - al) * (1 - al1) * ev * e1 + (1 - al) * v_fd * e1 + d * v_fd - (1 - al) * d * ev) * t2_over_e / length
    a[1, 5] = (-w_l * d - d * v_fd * t1 / length + wl_c) / z
    # row 3: (168)-(173)
    a[2, 3] = t1 / length - al * t2 / length
    a[2, 4] = (v_fd - (1 - al) * ev) * t2_over_e / length
    a[2, 5] = (w_l - v_fd * t1 / length) / z
    # row 4: (179)-(184), T3-T8 of (151), (174)-(178)
    c2fd, s2fd = math.cos(2 * phi_fd), math.sin(2 * phi_fd)
    t3 = length * length * (1.0 + math.cos(2 * (phi_fd - ephi)))
    t4 = -2.0 * math.sin(ephi) * sinc(ephi)             # (cos 2e - 1)/e
    t5 = math.cos(2 * ephi) * c2fd
    t6 = math.sin(2 * ephi) * s2fd
    t6_over_e = s2fd * 2.0 * sinc(2 * ephi)
    dv2 = d * v_fd * v_fd
    a[3, 3] = (2 * d * v_fd - al * 2 * d * v_fd * t5 - al * 2 * d * v_fd * t6 - d * ev
               - (1 - al) * 2 * d * v_fd * c2fd + al * d * ev * t5 + (1 - al) * d * ev * c2fd
               + al * d * ev * t6) / t3
    a[3, 4] = (dv2 * c2fd * t4 + dv2 * t6_over_e - (1 - al) * 2 * d * v_fd * c2fd * t4 * ev
               - (1 - al) * 2 * d * v_fd * t6_over_e * ev + (1 - al) * d * ev * ev * t6_over_e
               + (1 - al) * d * c2fd * t4 * ev * ev) / t3
    a[3, 5] = (dv2 * c2fd - dv2) / (t3 * z)
    if friction:
        m = p.mass_kg
        f_uf = p.friction_front_n
        f_w = p.friction_lateral_n if phi_fd >= 0.0 else -p.friction_lateral_n
        cfd, sfd = math.cos(phi_fd), math.sin(phi_fd)
        t7 = cosm1_over(ephi)
        t8_over_e = sfd * sinc(ephi)
        a[3, 4] += (f_uf * cfd * t7 + f_uf * t8_over_e + f_w * sfd * t7 - f_w * cfd * sinc(ephi)) / m
        f_uf_term = f_uf * (sfd if p.a46_as_printed else cfd)
        a[3, 5] += (p.friction_rear_n / m + f_w * sfd / m + f_uf_term / m + op.v_fd_rate) / z
    # row 5: (185)-(190); row 6: (191)-(196)
    a[4, 4] = -1.0 / p.steer_tau_s
    a[4, 5] = ((op.phi_fd_rate if steer_rate else 0.0) + phi_fd / p.steer_tau_s) / z
    a[5, 5] = -p.lambda_per_s
    return a


def error_rates(e: np.ndarray | tuple[float, ...], u: np.ndarray | tuple[float, float], op: Operating,
                p: SdcParams, friction: bool = True, steer_rate: bool | None = None) -> np.ndarray:
    """The combined error system (113) (with z' = -lambda z), from the kinematics and (75).

    ``friction=False`` drops F_1 and F_2 (the section 8 nominal system (222)-(223));
    ``steer_rate=True`` keeps F_2 = phi_FD' (default: as ``friction``).
    """
    if steer_rate is None:
        steer_rate = friction
    e1, e2, e3, ev, ephi, z = (float(x) for x in e)
    tau, steer = float(u[0]), float(u[1])
    length, d = p.length_m, 0.5 * p.length_m
    v_f, phi_f = op.v_fd - ev, op.phi_fd - ephi
    w_f = v_f * math.tan(phi_f) / length
    gamma = op.bearing_rad + e3
    de1 = op.v_l * math.cos(e3) - v_f + op.w_l * (-op.separation_m * math.sin(gamma) - e2) + w_f * e2
    de2 = (op.v_l * math.sin(e3) + op.w_l * (e1 - d) + op.w_l * op.separation_m * math.cos(gamma)
           - w_f * (e1 + d))
    de3 = op.w_l - w_f
    f1 = 0.0
    f2 = op.phi_fd_rate if steer_rate else 0.0
    if friction:
        f_w = p.friction_lateral_n if op.phi_fd >= 0.0 else -p.friction_lateral_n
        f1 = (p.friction_rear_n + p.friction_front_n * math.cos(phi_f) + f_w * math.sin(phi_f)) / p.mass_kg + op.v_fd_rate
    dev = f1 - d * (v_f * math.tan(phi_f) / length) ** 2 - tau / (p.wheel_radius_m * p.mass_kg)
    dephi = f2 + op.phi_fd / p.steer_tau_s - ephi / p.steer_tau_s - steer / p.steer_tau_s
    return np.array([de1, de2, de3, dev, dephi, -p.lambda_per_s * z])
