"""The MNAV100CA driver: a transport, the codec, and the start-up command sequence.

Start-up (``../shared/design/protocols.md``): the device talks at 38400 baud; the host sends
the scaled-mode and sample-rate commands, then the change-baud command, each at least
``COMMAND_SPACING_S`` after the previous one (the device drops commands that arrive back to
back), and then reopens its side at 57600 baud. Both rates are configurable. Time is
injected (``poll(t_us)``); nothing here sleeps.
"""

from __future__ import annotations

from firmware_py.drivers.mnav import codec
from firmware_py.drivers.transport import Transport
from firmware_py.kernel.messages import AttitudeSample, GpsFix, ImuSample, RcInput

DEFAULT_SEQUENCE = (codec.CMD_SCALED_MODE, codec.CMD_SAMPLE_RATE, codec.CMD_CHANGE_BAUD)


RC_STEER_CHANNEL = 0
RC_CENTRE = 32768


class MnavDriver:
    def __init__(self, transport: Transport, initial_baud: int = 38400, run_baud: int = 57600,
                 startup: tuple[bytes, ...] = DEFAULT_SEQUENCE, itow_bytes: int = 2) -> None:
        self.transport = transport
        self.decoder = codec.MnavDecoder(itow_bytes)
        self.initial_baud, self.run_baud = initial_baud, run_baud
        self._pending = list(startup)
        self._next_command_us = 0
        self.commands_sent = 0
        self.manual_override = False
        self.last_rc: RcInput | None = None
        if startup and hasattr(transport, "reconfigure"):
            transport.reconfigure(initial_baud)

    @property
    def configured(self) -> bool:
        return not self._pending

    def rc_steer_fraction(self) -> float | None:
        """The R/C steering stick (channel ``RC_STEER_CHANNEL``) as a fraction of full deflection,
        -1..1, or None before any R/C data. protocols.md gives no scale for the channels: 32768
        is taken as the centre and +-32767 counts as full deflection (calibrate on the robot)."""
        if self.last_rc is None:
            return None
        return max(-1.0, min(1.0, (self.last_rc.channels[RC_STEER_CHANNEL] - RC_CENTRE) / 32767.0))

    def poll(self, t_us: int) -> list[ImuSample | GpsFix | AttitudeSample | RcInput]:
        """Send a due start-up command, read what arrived, decode it."""
        if self._pending and t_us >= self._next_command_us:
            cmd = self._pending[0]
            if self.transport.write(cmd):
                self._pending.pop(0)
                self.commands_sent += 1
                self._next_command_us = t_us + int(codec.COMMAND_SPACING_S * 1e6)
                if cmd == codec.CMD_CHANGE_BAUD and hasattr(self.transport, "reconfigure"):
                    self.transport.reconfigure(self.run_baud)
        messages = self.decoder.feed(self.transport.read(), t_us)
        for m in messages:
            if isinstance(m, RcInput):
                self.last_rc = m
                self.manual_override = m.manual_override
        return messages
