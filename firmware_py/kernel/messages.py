"""Typed, frozen messages: one per topic, each with ``t_us`` and units in every field name.

Frames and conventions (used everywhere in the project):

* Positions are in a local tangent plane, ``x_m`` east and ``y_m`` north, of the robot's
  centre of gravity (CG), which sits at L/2 between the axles (thesis section 4).
* ``heading_rad`` is measured counter-clockwise from the x axis, wrapped to (-pi, pi].
* ``speed_mps`` is the longitudinal body speed v_u (the rear axle's speed, thesis eq 16).
* ``steer_rad`` is the front-wheel steering angle phi, positive to the left.
* ``t_us`` is the time of validity in microseconds on the clock of whoever stamped it.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import ClassVar


@dataclass(frozen=True, slots=True)
class VehicleState:
    """A robot's own state as the controllers need it (truth in HIL, the estimate on the robot)."""

    t_us: int
    x_m: float
    y_m: float
    heading_rad: float
    speed_mps: float
    steer_rad: float
    yaw_rate_radps: float


@dataclass(frozen=True, slots=True)
class LeaderState(VehicleState):
    """The state of the robot being followed, as broadcast over the radio link (its own
    topic; the same fields as a vehicle state)."""

    @classmethod
    def from_vehicle(cls, state: VehicleState) -> "LeaderState":
        return cls(state.t_us, state.x_m, state.y_m, state.heading_rad, state.speed_mps,
                   state.steer_rad, state.yaw_rate_radps)


@dataclass(frozen=True, slots=True)
class FormationSetpoint:
    """Desired separation L_LFD (rear of the followed robot to the front of this one) and
    bearing psi_LFD (from the followed robot's heading, counter-clockwise positive)."""

    separation_m: float
    bearing_rad: float

    # what a robot accepts (its FORM_SEP_M and FORM_BEAR_DEG parameters' ranges)
    SEPARATION_RANGE_M: ClassVar[tuple[float, float]] = (0.5, 100.0)
    BEARING_RANGE_DEG: ClassVar[tuple[float, float]] = (-180.0, 180.0)

    @classmethod
    def from_degrees(cls, separation_m: float, bearing_deg: float) -> "FormationSetpoint":
        return cls(separation_m, math.radians(bearing_deg))


@dataclass(frozen=True, slots=True)
class DriveCommand:
    """What the controllers command: rear-wheel drive torque and steering command u (eq 23)."""

    t_us: int
    tau_drive_n_m: float
    steer_cmd_rad: float

    def is_finite(self) -> bool:
        return math.isfinite(self.tau_drive_n_m) and math.isfinite(self.steer_cmd_rad)


@dataclass(frozen=True, slots=True)
class FormationError:
    """A follower's formation error as the robot itself sees it (its estimate, the followed
    robot's state its law used this tick): separation and bearing off the setpoint, and the
    body-frame errors (e1, e2, e3) of its formation definition."""

    t_us: int
    separation_error_m: float
    bearing_error_deg: float
    e1_m: float
    e2_m: float
    e3_rad: float


# --- device topics (drivers -> estimator / runtime) -------------------------------------


@dataclass(frozen=True, slots=True)
class ImuSample:
    """MNAV100CA inertial block, SI units, in the sensor's axes (x forward, y right, z down)."""

    t_us: int
    accel_x_mps2: float
    accel_y_mps2: float
    accel_z_mps2: float
    gyro_x_radps: float
    gyro_y_radps: float
    gyro_z_radps: float
    mag_x_t: float
    mag_y_t: float
    mag_z_t: float
    temp_x_degc: float
    temp_y_degc: float
    temp_z_degc: float
    pressure_alt_m: float
    airspeed_mps: float


@dataclass(frozen=True, slots=True)
class GpsFix:
    """MNAV100CA GPS sub-packet. ``fresh`` is False when no field changed since the previous
    packet: the receiver refreshes at about 4 Hz inside 50 Hz packets."""

    t_us: int
    lat_deg: float
    lon_deg: float
    alt_m: float
    vel_n_mps: float
    vel_e_mps: float
    vel_d_mps: float
    itow_ms: int
    fresh: bool


@dataclass(frozen=True, slots=True)
class AttitudeSample:
    """MNAV100CA 'I' packet attitude (roll, pitch, yaw), radians."""

    t_us: int
    roll_rad: float
    pitch_rad: float
    yaw_rad: float


@dataclass(frozen=True, slots=True)
class RcInput:
    """The eight R/C channels as the MNAV reports them (raw counts) and what they mean here:
    ``manual_override`` is True when channel index 4 is above 12000 (hardwired pass-through)."""

    t_us: int
    channels: tuple[int, ...]
    servo_status: int
    manual_override: bool


@dataclass(frozen=True, slots=True)
class WheelTicks:
    """A wheel encoder's cumulative, unwrapped count (x4 counts) and its decoder's error count."""

    t_us: int
    count: int
    errors: int


@dataclass(frozen=True, slots=True)
class WheelSpeed:
    """Speed and travelled distance of a wheel from its encoder (M/T method)."""

    t_us: int
    speed_mps: float
    distance_m: float
    quality: float       # 1 - errors / transitions, in [0, 1]
    mean_age_s: float = 0.0   # the speed is the mean over a window centred this long before t_us


@dataclass(frozen=True, slots=True)
class PulseTargets:
    """Servo/ESC pulse widths to send, microseconds, per channel."""

    t_us: int
    pulses_us: tuple[tuple[int, float], ...]    # (channel, width)
