"""The leader's state on the radio link, as MAVLink messages both ways. Pure.

Sent: ``FOLLOW_TARGET`` (#144), what ArduPilot's follow mode reads, so our leader can lead
an ArduPilot rover:

* ``timestamp``: the state's time of validity, ms on the leader's clock (rounded);
* ``lat``/``lon`` (degE7, 1.1 cm) and ``alt`` of the CG, from the local frame (``kernel.geodesy``)
  about the fleet's origin;
* ``vel``: the CG's velocity, north/east/down m/s: v (cos, sin)(theta) + d w (-sin, cos)(theta);
* ``attitude_q``: level, yaw = pi/2 - theta (NED: from north, clockwise);
* ``rates``: (0, 0, -w) (body z down);
* ``position_cov``: the leader's own estimate's position variance (east, north, 0), m^2;
* ``est_capabilities`` = POS | VEL | ATT+RATES.

What the thesis controllers need beyond ArduPilot's fields is all in there: the speed is
the velocity's component along the heading (exactly v: the lever-arm term is across it),
the yaw rate is ``rates[2]``. The steering angle is not carried: it follows from the car-like
relation phi = atan(L w / v) (below ``MIN_SPEED_MPS`` it is taken as 0); the controllers
and the predictor use only v and w.

Received: ``FOLLOW_TARGET`` from our leader (or any tracker), or ``GLOBAL_POSITION_INT``
(#33) from an ArduPilot rover, whose yaw rate is the difference of successive headings
(``GlobalPositionTracker``).
"""

from __future__ import annotations

import math

from firmware_py.kernel import geodesy
from firmware_py.drivers.radio.mavlink import MAV
from firmware_py.kernel.angles import wrap_angle
from firmware_py.kernel.messages import LeaderState

EST_POS, EST_VEL, EST_ACCEL, EST_ATT_RATES = 1, 2, 4, 8
MIN_SPEED_MPS = 0.1
MAX_HEADING_GAP_S = 1.0       # GLOBAL_POSITION_INT: a longer gap gives no yaw rate


def follow_target(state: LeaderState, origin: tuple[float, float, float], lever_m: float,
                  position_var_m2: tuple[float, float] = (0.0, 0.0)):
    """The FOLLOW_TARGET message for ``state`` (CG position in the local frame about ``origin``)."""
    lat, lon, alt = geodesy.enu2geodetic(state.x_m, state.y_m, 0.0, *origin)
    c, s = math.cos(state.heading_rad), math.sin(state.heading_rad)
    w = state.yaw_rate_radps
    ve = state.speed_mps * c - lever_m * w * s
    vn = state.speed_mps * s + lever_m * w * c
    half = 0.5 * (math.pi / 2.0 - state.heading_rad)
    return MAV.MAVLink_follow_target_message(
        timestamp=int(round(state.t_us / 1000.0)), est_capabilities=EST_POS | EST_VEL | EST_ATT_RATES,
        lat=int(round(lat * 1e7)), lon=int(round(lon * 1e7)), alt=float(alt), vel=[vn, ve, 0.0],
        acc=[0.0, 0.0, 0.0], attitude_q=[math.cos(half), 0.0, 0.0, math.sin(half)], rates=[0.0, 0.0, -w],
        position_cov=[position_var_m2[0], position_var_m2[1], 0.0], custom_state=0)


def _steer(v: float, w: float, length_m: float) -> float:
    return math.atan(length_m * w / v) if abs(v) >= MIN_SPEED_MPS else 0.0


def from_follow_target(msg, origin: tuple[float, float, float], length_m: float) -> LeaderState | None:
    """The leader's state from a FOLLOW_TARGET (None when it lacks position, velocity or
    attitude, or holds non-finite numbers); ``t_us`` on the leader's clock."""
    caps = msg.est_capabilities
    if not (caps & EST_POS and caps & EST_VEL and caps & EST_ATT_RATES):
        return None
    q0, _, _, q3 = msg.attitude_q
    yaw = 2.0 * math.atan2(q3, q0)                 # level: the quaternion is a pure yaw
    theta = wrap_angle(math.pi / 2.0 - yaw)
    vn, ve = msg.vel[0], msg.vel[1]
    v = ve * math.cos(theta) + vn * math.sin(theta)
    w = -msg.rates[2]
    x, y, _ = geodesy.geodetic2enu(msg.lat * 1e-7, msg.lon * 1e-7, msg.alt, *origin)
    values = (float(x), float(y), theta, v, w)
    if not all(math.isfinite(a) for a in values):
        return None
    return LeaderState(int(msg.timestamp) * 1000, float(x), float(y), theta, v, _steer(v, w, length_m), w)


class GlobalPositionTracker:
    """Leader states from an ArduPilot rover's GLOBAL_POSITION_INT: heading from ``hdg``
    (or the velocity when ``hdg`` is unknown), speed from the ground velocity, yaw rate from
    successive headings no more than ``MAX_HEADING_GAP_S`` apart."""

    def __init__(self, origin: tuple[float, float, float], length_m: float) -> None:
        self.origin, self.length_m = origin, length_m
        self._last: tuple[int, float] | None = None

    def update(self, msg) -> LeaderState | None:
        t_us = int(msg.time_boot_ms) * 1000
        vn, ve = msg.vx * 0.01, msg.vy * 0.01
        if msg.hdg != 65535:
            theta = wrap_angle(math.pi / 2.0 - math.radians(msg.hdg * 0.01))
        elif math.hypot(vn, ve) >= MIN_SPEED_MPS:
            theta = math.atan2(vn, ve)
        else:
            return None
        v = ve * math.cos(theta) + vn * math.sin(theta)
        w = 0.0
        if self._last is not None and 0 < t_us - self._last[0] <= MAX_HEADING_GAP_S * 1e6:
            w = wrap_angle(theta - self._last[1]) / ((t_us - self._last[0]) * 1e-6)
        self._last = (t_us, theta)
        x, y, _ = geodesy.geodetic2enu(msg.lat * 1e-7, msg.lon * 1e-7, msg.alt * 1e-3, *self.origin)
        return LeaderState(t_us, float(x), float(y), theta, v, _steer(v, w, self.length_m), w)
