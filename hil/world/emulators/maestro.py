"""Pololu Maestro emulator: the bytes a driver sends -> each channel's target and output pulse,
the exact reply bytes, and the plant's inputs (drive torque, steering command) through the
inverse actuator map.

What it models, in the guide's terms:

* Every command ``firmware_py.drivers.pwm.maestro`` decodes, in both protocols; Pololu-protocol commands
  for another device number are ignored (a daisy chain), as are Mini SSC channels outside
  ``mini_ssc_offset .. offset + channel_count - 1``.
* Targets are clamped to the channel's ``[min_us, max_us]``; target 0 turns the channel off
  (no pulses, position 0) at once. Set Multiple Targets exists on the Mini Maestros only:
  with ``channel_count <= 6`` (a Micro Maestro) it is a protocol error.
* Speed and acceleration limits move the output every 10 ms: by at most ``speed`` quarter-us
  per 10 ms, and, with an acceleration, with a velocity that grows by ``accel / 8`` per
  10 ms (the unit is per 80 ms) and shrinks again to arrive at the target. The speed-only
  profile is the guide's (1000 -> 1350 us at speed 140 takes 100 ms); the accelerated
  profile is an approximation of the firmware's ramp. A channel that was off jumps to its
  first target.
* Serial protocol errors (bytes the decoder drops, commands with impossible content, a
  channel that does not exist) set error bit 4 and send every channel to its home position
  (``home_us``: 0 = off, the factory setting; None = ignore), as the board does; Get Errors
  answers the register (2 bytes, little-endian) and clears it.

Time is injected: ``receive(data, t_us)``, ``advance_to(t_us)``. The emulator sits behind a
``pty://`` transport (``serve(transport, t_us)`` each step) or in-process as a ``SimDevice``
(``register_sim(name, emulator)``; then it runs on the time of its last ``advance_to``).
"""

from __future__ import annotations

import math
from collections import deque
from dataclasses import dataclass
from typing import Mapping

from firmware_py.drivers.pwm import maestro as m
from firmware_py.drivers.pwm.actuator import ActuatorMap
from firmware_py.drivers.transport import Transport
from firmware_py.kernel.messages import DriveCommand, PulseTargets

UPDATE_PERIOD_US = 10_000
ARRIVALS_KEPT = 1024          # the times of the host's last writes, for a fault's measured effect


class EmulatorConfigError(ValueError):
    """Emulator settings that no Maestro could have."""


@dataclass(frozen=True, slots=True)
class MaestroChannelSettings:
    """A channel's settings as stored on the board (factory defaults)."""

    min_us: float = m.FACTORY_MIN_US
    max_us: float = m.FACTORY_MAX_US
    home_us: float | None = 0.0          # on start-up and on error: 0 = off, None = ignore
    neutral_us: float = 1500.0           # Mini SSC: position 127
    range_us: float = 476.25             # Mini SSC: positions 0 and 254 are neutral -+ range

    def __post_init__(self) -> None:
        if not m.HARDWARE_MIN_US <= self.min_us < self.max_us <= m.HARDWARE_MAX_US:
            raise EmulatorConfigError(f"channel limits {self.min_us}..{self.max_us} us")
        if self.home_us is not None and self.home_us != 0 and not self.min_us <= self.home_us <= self.max_us:
            raise EmulatorConfigError(f"home {self.home_us} us is outside {self.min_us}..{self.max_us} us")


class _Channel:
    __slots__ = ("settings", "target_qus", "position_qus", "velocity", "speed", "accel")

    def __init__(self, settings: MaestroChannelSettings) -> None:
        self.settings = settings
        home = settings.home_us or 0.0
        self.target_qus = int(round(home * m.QUS_PER_US))
        self.position_qus = float(self.target_qus)
        self.velocity = 0.0             # quarter-us per 10 ms, magnitude
        self.speed = 0
        self.accel = 0

    @property
    def moving(self) -> bool:
        return self.target_qus != 0 and self.position_qus != self.target_qus

    def set_target(self, target_qus: int) -> None:
        if target_qus == 0:
            self.target_qus, self.position_qus, self.velocity = 0, 0.0, 0.0
            return
        s = self.settings
        target = min(max(target_qus, int(round(s.min_us * m.QUS_PER_US))), int(round(s.max_us * m.QUS_PER_US)))
        old_direction = self.target_qus - self.position_qus
        self.target_qus = target
        if self.position_qus == 0 or (self.speed == 0 and self.accel == 0):
            self.position_qus, self.velocity = float(target), 0.0
        elif old_direction * (target - self.position_qus) <= 0:
            self.velocity = 0.0         # reversing: start the ramp again

    def tick(self) -> None:
        if not self.moving:
            return
        distance = self.target_qus - self.position_qus
        if self.accel > 0:
            a = self.accel / 8.0
            v = min(self.velocity + a, self.speed if self.speed > 0 else math.inf, math.sqrt(2.0 * a * abs(distance)))
            v = max(v, a)
        else:
            v = float(self.speed)
        step = min(v, abs(distance))
        self.position_qus += math.copysign(step, distance)
        if step == abs(distance):
            self.position_qus, self.velocity = float(self.target_qus), 0.0
        else:
            self.velocity = v


class MaestroEmulator:
    """A Maestro at the bytes: commands in, replies out, output pulses and plant inputs."""

    def __init__(self, actuator_map: ActuatorMap, channel_count: int = 12,
                 device_number: int = m.DEFAULT_DEVICE_NUMBER, mini_ssc_offset: int = 0,
                 settings: Mapping[int, MaestroChannelSettings] | None = None, start_us: int = 0) -> None:
        if channel_count not in (6, 12, 18, 24):
            raise EmulatorConfigError(f"Maestros have 6, 12, 18 or 24 channels, not {channel_count}")
        if not 0 <= device_number <= 0x7F:
            raise EmulatorConfigError(f"device number {device_number} is outside 0..127")
        settings = dict(settings or {})
        unknown = [ch for ch in settings if not 0 <= ch < channel_count]
        for cal in actuator_map.channels:
            if not 0 <= cal.channel < channel_count:
                unknown.append(cal.channel)
        if unknown:
            raise EmulatorConfigError(f"channels {sorted(set(unknown))} do not exist on a {channel_count}-channel Maestro")
        self.map = actuator_map
        self.channel_count = channel_count
        self.device_number = device_number
        self.mini_ssc_offset = mini_ssc_offset
        self.decoder = m.MaestroCommandDecoder(mini_ssc=True)
        self.error_bits = 0
        self.protocol_errors = 0
        self.commands = 0                 # commands addressed to this board and carried out
        self._channels = [_Channel(settings.get(ch, MaestroChannelSettings())) for ch in range(channel_count)]
        self.connected = True              # False: the USB link is unplugged (fault injection)
        self._now_us = start_us
        self._next_tick_us = start_us + UPDATE_PERIOD_US
        self._output = bytearray()
        self.arrivals_us: deque[int] = deque(maxlen=ARRIVALS_KEPT)    # when the host's bytes came
        self.arrivals = 0

    # -- state ------------------------------------------------------------------------------

    @property
    def now_us(self) -> int:
        return self._now_us

    def target_qus(self, channel: int) -> int:
        return self._channels[channel].target_qus

    def position_qus(self, channel: int) -> int:
        """What Get Position answers: the pulse width being sent, quarter-us (0 = off)."""
        return int(round(self._channels[channel].position_qus))

    def speed(self, channel: int) -> int:
        return self._channels[channel].speed

    def acceleration(self, channel: int) -> int:
        return self._channels[channel].accel

    @property
    def moving(self) -> bool:
        return any(c.moving for c in self._channels)

    def pulses(self) -> PulseTargets:
        """The pulse widths being sent now, us, on every channel that is on."""
        return PulseTargets(self._now_us, tuple((ch, c.position_qus / m.QUS_PER_US)
                                                for ch, c in enumerate(self._channels) if c.position_qus > 0))

    def plant_inputs(self, t_us: int) -> DriveCommand:
        """Drive torque and steering command the devices produce from the pulses at ``t_us``
        (an ESC or servo without pulses gives 0)."""
        self.advance_to(t_us)
        return self.map.to_command(self.pulses())

    # -- time -------------------------------------------------------------------------------

    def advance_to(self, t_us: int) -> None:
        """Run the 10 ms output updates up to ``t_us`` (earlier times are ignored)."""
        if t_us <= self._now_us:
            return
        self._now_us = t_us
        while self._next_tick_us <= t_us:
            if not self.moving:
                behind = (t_us - self._next_tick_us) // UPDATE_PERIOD_US + 1
                self._next_tick_us += behind * UPDATE_PERIOD_US
                break
            for c in self._channels:
                c.tick()
            self._next_tick_us += UPDATE_PERIOD_US

    # -- bytes ------------------------------------------------------------------------------

    def receive(self, data: bytes, t_us: int) -> bytes:
        """Bytes from the host at ``t_us``; returns the reply bytes, in order.

        Fed one byte at a time so that a protocol error takes effect exactly where it
        happens in the stream (the decoder's result does not depend on the split).
        """
        self.advance_to(t_us)
        replies = bytearray()
        counters = self.decoder.counters
        for b in data:
            before = (counters.resyncs, counters.malformed)
            commands = self.decoder.feed(bytes((b,)), t_us)
            if (counters.resyncs, counters.malformed) != before:
                self._protocol_error()
            for command in commands:
                replies += self._apply(command)
        return bytes(replies)

    def _protocol_error(self) -> None:
        self.protocol_errors += 1
        self.error_bits |= m.ERROR_SERIAL_PROTOCOL
        self._go_home()

    def _go_home(self) -> None:
        for c in self._channels:
            if c.settings.home_us is not None:
                c.set_target(int(round(c.settings.home_us * m.QUS_PER_US)))

    def _exists(self, *channels: int) -> bool:
        if all(0 <= ch < self.channel_count for ch in channels):
            return True
        self._protocol_error()
        return False

    def _apply(self, command: m.MaestroCommand) -> bytes:
        device = getattr(command, "device", None)
        if device is not None and device != self.device_number:
            return b""
        match command:
            case m.MiniSscSetTarget():
                ch = command.channel - self.mini_ssc_offset
                if not 0 <= ch < self.channel_count:
                    return b""
                s = self._channels[ch].settings
                us = s.neutral_us + (command.position - 127) * s.range_us / 127.0
                self._channels[ch].set_target(int(round(us * m.QUS_PER_US)))
            case m.SetTarget():
                if not self._exists(command.channel):
                    return b""
                self._channels[command.channel].set_target(command.target_qus)
            case m.SetMultipleTargets():
                channels = range(command.first_channel, command.first_channel + len(command.targets_qus))
                if self.channel_count <= 6:
                    self._protocol_error()
                    return b""
                if not self._exists(*channels):
                    return b""
                for ch, target in zip(channels, command.targets_qus):
                    self._channels[ch].set_target(target)
            case m.SetSpeed():
                if not self._exists(command.channel):
                    return b""
                self._channels[command.channel].speed = command.speed_qus_per_10ms
            case m.SetAcceleration():
                if not self._exists(command.channel):
                    return b""
                self._channels[command.channel].accel = command.accel_qus_per_10ms_80ms
            case m.GetPosition():
                if not self._exists(command.channel):
                    return b""
                self.commands += 1
                return m.encode_position_reply(self.position_qus(command.channel))
            case m.GetMovingState():
                self.commands += 1
                return m.encode_moving_state_reply(self.moving)
            case m.GetErrors():
                self.commands += 1
                bits, self.error_bits = self.error_bits, 0
                return m.encode_errors_reply(bits)
            case m.GoHome():
                self._go_home()
        self.commands += 1
        return b""

    # -- in-process (SimDevice) and behind a pseudo-terminal ----------------------------------

    def device_input(self, data: bytes) -> None:
        self.arrivals_us.append(self._now_us)
        self.arrivals += 1
        self._output += self.receive(data, self._now_us)

    def device_output(self) -> bytes:
        out = bytes(self._output)
        self._output.clear()
        return out

    def serve(self, transport: Transport, t_us: int) -> int:
        """One step behind a transport: read what the host sent, answer it; bytes read."""
        data = transport.read()
        replies = self.receive(data, t_us)
        if replies:
            transport.write(replies)
        return len(data)
