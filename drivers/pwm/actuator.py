"""The actuator map: a controller's ``DriveCommand`` -> pulse widths for the drive ESC and the
steering servo, and back (for the emulators); and ``ActuatorOutput``, the thin shell that
writes the pulses through a ``ServoCodec`` to a transport and leaves the robot at neutral
whatever happens.

The forward map, per channel (``ChannelCalibration``):

1. Normalise: drive torque / drive torque limit, steering command / steering limit, clipped
   to [-1, 1] (the clip is counted). Positive = forward drive, steering to the left.
2. ``direction`` (+1 / -1) says whether positive goes towards ``max_us`` or ``min_us``.
3. Dead band: ``dead_band_us`` is the half-width of the zone around ``centre_us`` in which
   the device does nothing (an ESC's neutral band). The map *jumps over it*: 0 gives
   ``centre_us`` and any other command starts at the band's edge, so a small steady torque
   (the thesis controllers settle at a few N m) still reaches the wheels. The inverse map
   models the device: a pulse inside the band is 0.
4. End points: from the band's edge to ``max_us`` for positive, to ``min_us`` for negative;
   they may be asymmetric about the centre.
5. Rate limit: at most ``rate_limit_us_per_s`` from the previous output, over the time between
   the two commands' ``t_us`` (time comes from the commands; nothing here reads a clock).
   The first command after ``reset()`` has no previous one and is not rate limited; a
   command older than the previous one holds the previous output (counted).
6. Hard limits: never outside [min_us, max_us].

A non-finite command gives neutral (``centre_us`` on every channel, immediately: cutting the
drive is not to be slewed) and is counted.

The layering rule keeps ``drivers`` free of ``controllers``: the limits are numbers here, and
``ActuatorMap.for_vehicle`` takes anything with ``drive_torque_limit_n_m`` and
``steer_limit_rad`` (``firmware_py.controllers.vehicle.VehicleModel``).
"""

from __future__ import annotations

import atexit
import math
from dataclasses import asdict, dataclass
from types import TracebackType
from typing import Protocol

from firmware_py.drivers.pwm import PwmRangeError, ServoCodec
from firmware_py.drivers.transport import Transport
from firmware_py.kernel.messages import DriveCommand, PulseTargets


class CalibrationError(ValueError):
    """A channel calibration or actuator map that cannot be used."""


class OutputClosedError(RuntimeError):
    """A command sent through an actuator output that was already closed."""


def _finite(name: str, value: float) -> float:
    if isinstance(value, bool) or not isinstance(value, (int, float)) or not math.isfinite(value):
        raise CalibrationError(f"{name} must be a finite number, not {value!r}")
    return float(value)


@dataclass(frozen=True, slots=True)
class ChannelCalibration:
    """One output channel: where neutral and the end points are, which way is positive, the
    device's dead band around the centre, and the fastest the pulse may move."""

    channel: int
    centre_us: float
    min_us: float
    max_us: float
    direction: int = 1
    dead_band_us: float = 0.0
    rate_limit_us_per_s: float = math.inf

    def __post_init__(self) -> None:
        if isinstance(self.channel, bool) or not isinstance(self.channel, int) or self.channel < 0:
            raise CalibrationError(f"channel must be a non-negative integer, not {self.channel!r}")
        for name in ("centre_us", "min_us", "max_us", "dead_band_us"):
            _finite(name, getattr(self, name))
        if not self.min_us < self.centre_us < self.max_us:
            raise CalibrationError(f"channel {self.channel}: need min_us < centre_us < max_us "
                                   f"({self.min_us}, {self.centre_us}, {self.max_us})")
        if self.direction not in (1, -1):
            raise CalibrationError(f"channel {self.channel}: direction must be +1 or -1, not {self.direction!r}")
        if not 0.0 <= self.dead_band_us < min(self.centre_us - self.min_us, self.max_us - self.centre_us):
            raise CalibrationError(f"channel {self.channel}: dead band {self.dead_band_us} us must be >= 0 and "
                                   f"narrower than both sides of the centre")
        if math.isnan(self.rate_limit_us_per_s) or not self.rate_limit_us_per_s > 0:
            raise CalibrationError(f"channel {self.channel}: rate limit must be > 0 us/s (inf: none)")

    def pulse_us(self, normalised: float) -> float:
        """Pulse width for a normalised command in [-1, 1] (clipped), without rate limit."""
        n = self.direction * min(max(normalised, -1.0), 1.0)
        if n > 0.0:
            return min(self.centre_us + self.dead_band_us + n * (self.max_us - self.centre_us - self.dead_band_us),
                       self.max_us)
        if n < 0.0:
            return max(self.centre_us - self.dead_band_us + n * (self.centre_us - self.min_us - self.dead_band_us),
                       self.min_us)
        return self.centre_us

    def normalised(self, pulse_us: float) -> float:
        """The inverse: what a device with this calibration does with ``pulse_us``, in [-1, 1]
        (0 inside the dead band, clipped at the end points)."""
        d = pulse_us - self.centre_us
        if abs(d) <= self.dead_band_us:
            return 0.0
        if d > 0.0:
            n = (d - self.dead_band_us) / (self.max_us - self.centre_us - self.dead_band_us)
        else:
            n = (d + self.dead_band_us) / (self.centre_us - self.min_us - self.dead_band_us)
        return self.direction * min(max(n, -1.0), 1.0)


class VehicleLimits(Protocol):
    drive_torque_limit_n_m: float
    steer_limit_rad: float


@dataclass
class ActuatorCounters:
    commands: int = 0
    non_finite: int = 0          # commands replaced by neutral
    clipped: int = 0             # commands beyond the torque or steering limit
    rate_limited: int = 0        # commands slowed by a channel's rate limit
    time_reversals: int = 0      # commands older than the previous one (previous output held)

    def as_dict(self) -> dict[str, int]:
        return asdict(self)


class ActuatorMap:
    """DriveCommand <-> pulse widths for the drive ESC and the steering servo.

    Holds the rate limiter's memory (the previous output and its time) and counters; no I/O
    and no clock reads.
    """

    def __init__(self, drive: ChannelCalibration, steering: ChannelCalibration, drive_torque_limit_n_m: float,
                 steer_limit_rad: float) -> None:
        if drive.channel == steering.channel:
            raise CalibrationError(f"drive and steering share channel {drive.channel}")
        for name, value in (("drive_torque_limit_n_m", drive_torque_limit_n_m), ("steer_limit_rad", steer_limit_rad)):
            if not _finite(name, value) > 0.0:
                raise CalibrationError(f"{name} must be > 0, not {value!r}")
        self.drive = drive
        self.steering = steering
        self.drive_torque_limit_n_m = float(drive_torque_limit_n_m)
        self.steer_limit_rad = float(steer_limit_rad)
        self.counters = ActuatorCounters()
        self._last_us: tuple[float, float] | None = None
        self._last_t_us = 0

    @classmethod
    def for_vehicle(cls, vehicle: VehicleLimits, drive: ChannelCalibration,
                    steering: ChannelCalibration) -> "ActuatorMap":
        return cls(drive, steering, vehicle.drive_torque_limit_n_m, vehicle.steer_limit_rad)

    @property
    def channels(self) -> tuple[ChannelCalibration, ChannelCalibration]:
        return self.drive, self.steering

    def reset(self) -> None:
        """Forget the previous output: the next command is not rate limited."""
        self._last_us = None

    def neutral(self, t_us: int) -> PulseTargets:
        """Every channel at its centre; the rate limiter continues from there."""
        self._last_us = (self.drive.centre_us, self.steering.centre_us)
        self._last_t_us = max(self._last_t_us, t_us)
        return PulseTargets(t_us, ((self.drive.channel, self.drive.centre_us),
                                   (self.steering.channel, self.steering.centre_us)))

    def to_pulses(self, command: DriveCommand) -> PulseTargets:
        """The pulse widths for a controller's command (the forward map, steps 1-6)."""
        self.counters.commands += 1
        if not command.is_finite():
            self.counters.non_finite += 1
            return self.neutral(command.t_us)
        n_drive = command.tau_drive_n_m / self.drive_torque_limit_n_m
        n_steer = command.steer_cmd_rad / self.steer_limit_rad
        if abs(n_drive) > 1.0 or abs(n_steer) > 1.0:
            self.counters.clipped += 1
        wanted = (self.drive.pulse_us(n_drive), self.steering.pulse_us(n_steer))
        if self._last_us is None:
            out = wanted
            self._last_t_us = command.t_us
        elif command.t_us < self._last_t_us:
            self.counters.time_reversals += 1
            out = self._last_us
        else:
            dt_s = (command.t_us - self._last_t_us) * 1e-6
            limited = False
            pulses = []
            for cal, want, last in zip(self.channels, wanted, self._last_us):
                step = cal.rate_limit_us_per_s * dt_s
                got = min(max(want, last - step), last + step)
                limited = limited or got != want
                pulses.append(min(max(got, cal.min_us), cal.max_us))
            if limited:
                self.counters.rate_limited += 1
            out = (pulses[0], pulses[1])
            self._last_t_us = command.t_us
        self._last_us = out
        return PulseTargets(command.t_us, ((self.drive.channel, out[0]), (self.steering.channel, out[1])))

    def to_command(self, targets: PulseTargets) -> DriveCommand:
        """The inverse map (emulators): what the devices do with these pulses, as drive torque
        and steering command. A channel absent from ``targets`` (or off) gives 0."""
        widths = dict(targets.pulses_us)
        tau = steer = 0.0
        if self.drive.channel in widths:
            tau = self.drive.normalised(widths[self.drive.channel]) * self.drive_torque_limit_n_m
        if self.steering.channel in widths:
            steer = self.steering.normalised(widths[self.steering.channel]) * self.steer_limit_rad
        return DriveCommand(targets.t_us, tau, steer)


@dataclass
class OutputCounters:
    commands_sent: int = 0
    neutral_sent: int = 0
    write_failures: int = 0      # writes the transport refused or failed (the bytes are lost)

    def as_dict(self) -> dict[str, int]:
        return asdict(self)


class ActuatorOutput:
    """DriveCommand -> actuator map -> codec -> transport, and neutral whenever it stops.

    Neutral is sent on ``stop()``, on ``close()`` (also at interpreter exit, through an atexit
    hook, if nobody closed it) and when the ``with`` block is left, normally or by an
    exception (which is not swallowed). Write failures are counted, never raised: the
    next tick sends again. The codec must accept every channel's end points and centre;
    that is checked here, before anything is sent.
    """

    def __init__(self, transport: Transport, codec: ServoCodec, actuator_map: ActuatorMap) -> None:
        for cal in actuator_map.channels:
            for width in (cal.min_us, cal.centre_us, cal.max_us):
                try:
                    codec.encode_targets(PulseTargets(0, ((cal.channel, width),)))
                except PwmRangeError as exc:
                    raise CalibrationError(f"channel {cal.channel}: the codec refuses {width} us: {exc}") from exc
        self.transport = transport
        self.codec = codec
        self.map = actuator_map
        self.counters = OutputCounters()
        self._closed = False
        self._last_t_us = 0
        atexit.register(self.close)

    @property
    def closed(self) -> bool:
        return self._closed

    def _write(self, data: bytes) -> bool:
        try:
            ok = self.transport.write(data)
        except OSError:
            ok = False
        if not ok:
            self.counters.write_failures += 1
        return ok

    def send(self, command: DriveCommand) -> bool:
        """Map, encode and write one command; False if the transport did not take it."""
        if self._closed:
            raise OutputClosedError(f"actuator output on {self.transport.url} is closed")
        self._last_t_us = command.t_us
        ok = self._write(self.codec.encode_targets(self.map.to_pulses(command)))
        self.counters.commands_sent += 1
        return ok

    def stop(self, t_us: int | None = None) -> bool:
        """Send neutral (stamped ``t_us``, default the last command's time)."""
        if self._closed:
            return False
        stamp = self._last_t_us if t_us is None else t_us
        ok = self._write(self.codec.encode_targets(self.map.neutral(stamp)))
        self.counters.neutral_sent += 1
        return ok

    def close(self) -> None:
        """Neutral, then close the transport; safe to call more than once."""
        if self._closed:
            return
        self.stop()
        self._closed = True
        atexit.unregister(self.close)
        self.transport.close()

    def __enter__(self) -> "ActuatorOutput":
        return self

    def __exit__(self, exc_type: type[BaseException] | None, exc: BaseException | None,
                 tb: TracebackType | None) -> None:
        self.close()
