"""The robot's ESC and steering servo in the HIL world: what they do with the pulses they get.

A robot's actuator map (``firmware_py.drivers.pwm.actuator.ActuatorMap``, from its config's
``[calibration]``) says what the robot *believes* a pulse width does. The devices in the
world differ from that belief, as real ones do after any calibration:

* steering: ``steer = steer_gain * u + steer_trim_rad``, ``u`` the angle the robot's own map
  gives the pulse; a servo reads its pulse once per frame (``servo_frame_s``, 20 ms for an
  R/C servo), so a pulse that changes within a frame acts at the next frame's start;
* drive: ``tau = drive_gain * t`` outside the ESC's neutral dead band, 0 inside it
  (``|t| <= drive_deadband * limit``), ``t`` the torque the robot's map gives the pulse; the
  dead band is taken off (the ESC's output starts from 0 at its edge);
* the servo's dead band (``servo_deadband_us``, a servo datasheet's figure, 1-8 us): a pulse
  that differs from the one the servo last moved to by no more than the band does not move
  it (the angle the band is worth: the robot's map's steering scale).

With ``ActuatorErrors()`` (no error, no frame) the devices are the exact inverse of the
robot's map, bit for bit. ``draw`` gives each robot its own errors from a scenario's spreads
(``[actuators]``) and a seeded generator. The plant's steering lag and slew limit stay the
plant's (``[plant] steer_tau_s``, ``steer_rate_limit_radps``).
"""

from __future__ import annotations

import collections
import dataclasses
import math
from dataclasses import dataclass

import numpy as np

from firmware_py.drivers.pwm.actuator import ActuatorMap
from firmware_py.kernel.tables import ranged
from firmware_py.kernel.messages import DriveCommand, PulseTargets

FRAME_WAITS_KEPT = 20_000          # the servo's latest frame waits (400 s of 50 Hz frames)


@dataclass(frozen=True)
class ActuatorErrors:
    """One robot's ESC and servo, as they are (not as its config believes)."""

    steer_trim_rad: float = 0.0
    steer_gain: float = 1.0
    drive_gain: float = 1.0
    drive_deadband: float = 0.0        # fraction of the torque limit around neutral with no output
    servo_frame_s: float = 0.0         # the servo reads a new pulse every frame (0: at once)
    servo_deadband_us: float = 0.0     # a pulse change this small does not move the servo

    def __post_init__(self) -> None:
        for f in dataclasses.fields(self):
            if not math.isfinite(getattr(self, f.name)):
                raise ValueError(f"actuator error {f.name} must be finite, got {getattr(self, f.name)!r}")
        if not (self.steer_gain > 0.0 and self.drive_gain > 0.0):
            raise ValueError("actuator gains must be positive")
        if not 0.0 <= self.drive_deadband < 1.0:
            raise ValueError(f"drive_deadband must be in [0, 1), got {self.drive_deadband!r}")
        if self.servo_frame_s < 0.0:
            raise ValueError(f"servo_frame_s must be >= 0, got {self.servo_frame_s!r}")
        if self.servo_deadband_us < 0.0:
            raise ValueError(f"servo_deadband_us must be >= 0, got {self.servo_deadband_us!r}")


@dataclass(frozen=True)
class ActuatorSpread:
    """A scenario's ``[actuators]``: how far each robot's devices are from its calibration.
    Each robot draws its trim uniformly in +-``steer_trim_rad``, its gains uniformly in
    1 +- ``steer_gain_error`` / ``drive_gain_error``, its ESC's dead band uniformly in
    ``drive_deadband`` +- ``drive_deadband_spread`` (not below 0); the servo's frame and dead
    band are the devices' (every robot's the same)."""

    steer_trim_rad: float = ranged(0.0, 0.0, 1.5)
    steer_gain_error: float = ranged(0.0, 0.0, 1.0, high_open=True)
    drive_gain_error: float = ranged(0.0, 0.0, 1.0, high_open=True)
    drive_deadband: float = ranged(0.0, 0.0, 1.0, high_open=True)
    servo_frame_s: float = ranged(0.0, 0.0, 1.0)
    servo_deadband_us: float = ranged(0.0, 0.0, 500.0)
    drive_deadband_spread: float = ranged(0.0, 0.0, 1.0, high_open=True)

    def draw(self, rng: np.random.Generator) -> ActuatorErrors:
        """One robot's errors; draws nothing when there is no spread (the defaults)."""
        def spread(half_width: float) -> float:
            return float(rng.uniform(-half_width, half_width)) if half_width > 0.0 else 0.0
        trim, steer, drive = spread(self.steer_trim_rad), spread(self.steer_gain_error), spread(self.drive_gain_error)
        band = max(self.drive_deadband + spread(self.drive_deadband_spread), 0.0)
        return ActuatorErrors(trim, 1.0 + steer, 1.0 + drive, band, self.servo_frame_s, self.servo_deadband_us)


class Actuators:
    """Pulses in (the Maestro's outputs), the plant's inputs out."""

    def __init__(self, actuator_map: ActuatorMap, errors: ActuatorErrors = ActuatorErrors()) -> None:
        self.map = actuator_map
        self.errors = errors
        self._exact = errors == ActuatorErrors()
        self._frame_us = int(round(errors.servo_frame_s * 1e6))
        self._next_frame_us: int | None = None
        self._held_steer_rad = 0.0
        st = actuator_map.steering
        self._band_rad = errors.servo_deadband_us * actuator_map.steer_limit_rad / (st.max_us - st.centre_us)
        self._servo_rad: float | None = None          # where the servo last moved to (its dead band)
        # how long a new steering pulse waits for the frame that reads it (the latency the
        # servo's frame adds, as the world has it: commissioning's truth)
        self._unread_since_us: int | None = None
        self._last_steer_us: float | None = None
        self.frame_waits: collections.deque[tuple[int, int]] = collections.deque(maxlen=FRAME_WAITS_KEPT)  # (frame, wait) us

    @property
    def next_frame_us(self) -> int | None:
        """When the servo reads its next pulse (None: it reads every pulse as it comes)."""
        return self._next_frame_us if self._frame_us > 0 and not self._exact else None

    def inputs(self, pulses: PulseTargets) -> DriveCommand:
        believed = self.map.to_command(pulses)
        if self._exact:
            return believed
        e, t_us = self.errors, pulses.t_us
        steer = e.steer_gain * believed.steer_cmd_rad + e.steer_trim_rad
        if self._band_rad > 0.0:
            if self._servo_rad is None or abs(steer - self._servo_rad) > self._band_rad:
                self._servo_rad = steer
            steer = self._servo_rad
        if self._frame_us > 0:
            width = dict(pulses.pulses_us).get(self.map.steering.channel)
            if width != self._last_steer_us:
                self._last_steer_us = width
                if self._unread_since_us is None:
                    self._unread_since_us = t_us
            if self._next_frame_us is None or t_us >= self._next_frame_us:    # a frame starts: read the pulse
                if self._unread_since_us is not None:
                    frame_us = t_us if self._next_frame_us is None else self._next_frame_us
                    self.frame_waits.append((frame_us, max(frame_us - self._unread_since_us, 0)))
                    self._unread_since_us = None
                self._held_steer_rad = steer
                base = t_us if self._next_frame_us is None else self._next_frame_us
                self._next_frame_us = base + self._frame_us * ((t_us - base) // self._frame_us + 1)
            steer = self._held_steer_rad
        band = e.drive_deadband * self.map.drive_torque_limit_n_m
        tau = believed.tau_drive_n_m
        if abs(tau) <= band:
            tau = 0.0
        else:
            tau = e.drive_gain * math.copysign((abs(tau) - band) / (1.0 - e.drive_deadband), tau)
        return DriveCommand(t_us, tau, steer)
