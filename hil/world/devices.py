"""One simulated robot's devices for full-stack HIL, at the bytes, as ``sim://`` devices:
the plant's truth goes out as the MNAV100CA's packets and the wheel encoder's evdev
records, and the runtime's PWM bytes come back through the Maestro emulator as the plant's
inputs. The robot's runtime opens them by URL like the real ones
(``sim://hil-<run>/<robot>/mnav``, ``.../encoder``, ``.../pwm``, ``.../radio``).

* MNAV100CA ('N' packets at the control rate): IMU with bias, noise, quantisation and the
  device's saturation, at the CG (lever term included); GPS at 4 Hz, 0.1 s late, with the
  scenario's error profile (white plus the part shared by every robot, ``firmware_py.hil.world.gps_error``).
* Wheel encoder: REL_X steps (at most 64 counts per record) stamped at their edge times (on
  the reading robot's own clock),
  from the rear wheel's travel (trapezoidal over each tick: exact for a constant acceleration).
* Maestro: the emulator of ``firmware_py.hil.world.emulators.maestro``: commands in, servo pulses out, through
  the inverse actuator map to drive torque and steering command.

None of it reaches a robot's configuration: what its filter is told of these sensors is what
its config says (``[robot.estimator]`` in a scenario, else the shipped defaults).
"""

from __future__ import annotations

import math

import numpy as np

from firmware_py.drivers.encoder.evdev import EV_REL, EV_SYN, REL_X, SYN_REPORT, InputEvent, encode_events
from firmware_py.drivers.encoder.quadrature import COUNTS_PER_REV
from firmware_py.drivers.pwm.actuator import ActuatorMap
from firmware_py.kernel.messages import DriveCommand
from firmware_py.hil.world.actuators import ActuatorErrors, Actuators
from firmware_py.hil.world.emulators.maestro import MaestroEmulator
from firmware_py.hil.world.emulators.mnav import MnavEmulator, Truth
from firmware_py.hil.world.gps_error import GpsErrorModel, GpsProfile, SharedGpsError

MAX_STEP = 64
GPS_PERIOD_US = 250_000          # the MNAV's GPS: 4 Hz fixes (the emulator's default rate)


class MnavDevice:
    def __init__(self, seed: tuple[int, ...], profile: GpsProfile, shared: SharedGpsError,
                 origin: tuple[float, float, float], gps_phase_us: int = 0, gps_latency_s: float = 0.1) -> None:
        rng = np.random.default_rng(seed)
        self.gps_error = GpsErrorModel(profile, shared, rng)
        self.emulator = MnavEmulator(seed=int(rng.integers(1 << 31)), packet="N", origin=origin, gps_error=self.gps_error,
                                     gps_phase_us=gps_phase_us, gps_latency_s=gps_latency_s)
        self._out = bytearray()
        self.silent = False
        self.withheld_frames = 0            # frames not sent while silent
        self.injected_bytes = 0             # bytes not the device's (``inject``)

    def update(self, truth: Truth) -> None:
        frame = self.emulator.frame(truth)
        if not self.silent:                 # a dead IMU/GPS unit sends nothing
            self._out += frame
        else:
            self.withheld_frames += 1

    def inject(self, data: bytes) -> None:
        """Bytes that are not the device's (line noise, a garbage burst)."""
        self._out += data
        self.injected_bytes += len(data)

    def device_output(self) -> bytes:
        out = bytes(self._out)
        self._out.clear()
        return out

    def device_input(self, data: bytes) -> None:
        self.emulator.receive(data)


MAX_WHEEL_SLIP = 0.5        # |kappa| beyond the linear tire's range is held here


class EncoderDevice:
    """The rotary encoder's input device: the counts since the last update as evdev records."""

    def __init__(self, wheel_radius_m: float) -> None:
        self.counts_per_m = COUNTS_PER_REV / (2.0 * math.pi * wheel_radius_m)
        self.distance_m = 0.0
        self.epoch_us = 0          # the host's CLOCK_MONOTONIC at world time 0 (real time; 0 in one process)
        # the reader's own clock (``firmware_py.hil.world.clocks.RobotClock`` over the host's):
        # the records are stamped with its reading at each edge's time; None: the host's clock
        self.reader_clock = None
        self.stuck = False
        self.lost_counts = 0       # counts the wheel made while stuck, never sent
        self._count = 0
        self._last: tuple[int, float] | None = None
        self._out = bytearray()

    def update(self, t_us: int, speed_mps: float) -> None:
        if self._last is not None:
            t0, v0 = self._last
            self.distance_m += 0.5 * (v0 + speed_mps) * (t_us - t0) * 1e-6
            new = math.floor(self.distance_m * self.counts_per_m)
            if self.stuck:                   # a broken line: no edges, the counts it missed are lost
                self.lost_counts += abs(new - self._count)
                self._count = new
                self._last = (t_us, speed_mps)
                return
            delta = new - self._count
            events: list[InputEvent] = []
            sign = 1 if delta > 0 else -1
            done = 0
            while done != delta:
                step = sign * min(MAX_STEP, abs(delta - done))
                done += step
                edge_us = self.stamp_us(t0 + int((t_us - t0) * done / delta))   # the last count's edge
                events += [InputEvent.at(edge_us, EV_REL, REL_X, step), InputEvent.at(edge_us, EV_SYN, SYN_REPORT, 0)]
            self._count = new
            if events:
                self._out += encode_events(events)
        self._last = (t_us, speed_mps)

    def stamp_us(self, world_us: int) -> int:
        """An edge at world time ``world_us`` as the reader's CLOCK_MONOTONIC stamps it."""
        mono_us = self.epoch_us + world_us
        return mono_us if self.reader_clock is None else self.reader_clock.local_us(mono_us)

    def device_output(self) -> bytes:
        out = bytes(self._out)
        self._out.clear()
        return out

    def device_input(self, data: bytes) -> None:
        return None

    def inject(self, data: bytes) -> None:
        self._out += data


def sensed(t_us: int, state: tuple[float, ...], rate: tuple[float, ...], lever_m: float, length_m: float) -> Truth:
    """What the MNAV senses of a plant at ``t_us``: ``state`` is the plant's (x, y, heading, v,
    phi) of the CG (the single-track plant's also its yaw rate and slip angle: the CG's
    velocity along heading + slip), ``rate`` its time derivative; the device ``lever_m`` ahead."""
    x, y, th, v, phi = state[:5]
    w, accel = rate[2], rate[3]
    if len(state) > 6:                                   # single track: yaw rate and slip are states
        yaw_accel, slip = rate[5], state[6]
    else:
        yaw_accel, slip = (accel * math.tan(phi) + v * rate[4] / math.cos(phi) ** 2) / length_m, 0.0
    course = th + slip
    vel_e = v * math.cos(course) - lever_m * w * math.sin(th)
    vel_n = v * math.sin(course) + lever_m * w * math.cos(th)
    return Truth(t_us, x, y, th, v, accel, w, vel_e, vel_n, lever_m, yaw_accel)


class RobotDevices:
    """A robot's MNAV, encoder and Maestro; ``sense`` before the runtime's tick, ``plant_inputs``
    after it."""

    def __init__(self, seed: tuple[int, ...], profile: GpsProfile, shared: SharedGpsError,
                 origin: tuple[float, float, float], wheel_radius_m: float, actuator_map: ActuatorMap,
                 gps_phase_us: int = 0, actuator_errors: ActuatorErrors = ActuatorErrors(),
                 wheel_slip_per_n_m: float = 0.0, gps_latency_s: float = 0.1) -> None:
        self.mnav = MnavDevice(seed, profile, shared, origin, gps_phase_us, gps_latency_s)
        self.wheel_slip_per_n_m = wheel_slip_per_n_m     # the drive wheels' slip per N m (PlantParams)
        self._drive_n_m = 0.0                            # the torque the ESC gives the wheels now
        self.encoder = EncoderDevice(wheel_radius_m)
        self.maestro = MaestroEmulator(actuator_map)
        self.actuators = Actuators(actuator_map, actuator_errors)     # the ESC and servo on its outputs
        self.truth: Truth | None = None                 # what the devices sensed last (``sense``)

    def sense(self, t_us: int, state: tuple[float, ...], rate: tuple[float, ...], lever_m: float,
              length_m: float) -> None:
        """Emit what the devices send at ``t_us``: ``state`` is the plant's (``sensed``) and
        ``rate`` its time derivative."""
        self.truth = sensed(t_us, state, rate, lever_m, length_m)
        self.mnav.update(self.truth)
        slip = state[6] if len(state) > 6 else 0.0
        kappa = min(max(self._drive_n_m * self.wheel_slip_per_n_m, -MAX_WHEEL_SLIP), MAX_WHEEL_SLIP)
        # the body's longitudinal speed, slipping
        self.encoder.update(t_us, state[3] * math.cos(slip) * (1.0 + kappa))

    def plant_inputs(self, t_us: int) -> DriveCommand:
        """What the ESC and servo make of the Maestro's pulses at ``t_us``."""
        self.maestro.advance_to(t_us)
        cmd = self.actuators.inputs(self.maestro.pulses())
        self._drive_n_m = cmd.tau_drive_n_m
        return cmd
