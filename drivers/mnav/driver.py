"""The MNAV100CA driver: a transport, the codec, and the start-up command sequence.

Start-up: the device talks at 38400 baud; the host sends
the scaled-mode and sample-rate commands, then the change-baud command, each at least
``COMMAND_SPACING_S`` after the previous one (the device drops commands that arrive back to
back), and then reopens its side at 57600 baud. Both rates are configurable. Time is
injected (``poll(t_us)``); nothing here sleeps.

Each frame's messages are stamped with the time the device sent it, on the host's clock
(``firmware_py.drivers.mnav.timing.FrameClock``: the frame count at the device's
``frame_rate_hz``, mapped by the lower envelope of the read times), not with the poll's: a
backlog read at once after the reader stalled keeps its samples' real times, and a GPS fix
in it the time of the frame that first carried it. The link's baud switch restarts the map.
"""

from __future__ import annotations

import math

from firmware_py.drivers.mnav import codec
from firmware_py.drivers.mnav.timing import FrameClock
from firmware_py.drivers.transport import Transport
from firmware_py.kernel.messages import AttitudeSample, GpsFix, ImuSample, RcInput

DEFAULT_SEQUENCE = (codec.CMD_SCALED_MODE, codec.CMD_SAMPLE_RATE, codec.CMD_CHANGE_BAUD)


RC_STEER_CHANNEL = 0
RC_CENTRE = 32768


class MnavDriver:
    def __init__(self, transport: Transport, initial_baud: int = 38400, run_baud: int = 57600,
                 startup: tuple[bytes, ...] = DEFAULT_SEQUENCE, itow_bytes: int = 2, frame_rate_hz: float = codec.FRAME_RATE_HZ,
                 clock_window_s: float = 2.0, arrival_jitter_s: float = 0.03) -> None:
        """``frame_rate_hz``: the device's frame rate (its clock's nominal cadence; the rate
        error is fitted); ``clock_window_s``: the reads whose earliest sets the offset of the
        device's time to the host's; ``arrival_jitter_s``: how much later than the earliest a
        frame may be read on time (the serial driver's latency spread) before a frame is taken
        to mean the device was silent."""
        if not (isinstance(frame_rate_hz, (int, float)) and math.isfinite(frame_rate_hz) and frame_rate_hz > 0):
            raise ValueError(f"frame_rate_hz must be a positive finite number, got {frame_rate_hz!r}")
        self.transport = transport
        self.decoder = codec.MnavDecoder(itow_bytes)
        self.clock = FrameClock(1.0 / frame_rate_hz, clock_window_s, jitter_s=arrival_jitter_s)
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
        """Send a due start-up command, read what arrived, decode it: the messages in the
        order sent, each frame's stamped with the time it was sent."""
        if self._pending and t_us >= self._next_command_us:
            cmd = self._pending[0]
            if self.transport.write(cmd):
                self._pending.pop(0)
                self.commands_sent += 1
                self._next_command_us = t_us + int(codec.COMMAND_SPACING_S * 1e6)
                if cmd == codec.CMD_CHANGE_BAUD:
                    # the stream starts again at the new rate, whatever carries it (a serial port
                    # follows it; a recorded stream or a socket has no baud to change)
                    if hasattr(self.transport, "reconfigure"):
                        self.transport.reconfigure(self.run_baud)
                    self.clock.restart()
        frames = self.decoder.split(self.transport.read())
        # bytes skipped before a frame: that many frames' worth lost in the stream
        stamps = self.clock.stamps(t_us, [round(skipped / len(frame)) for frame, skipped in frames])
        messages = []
        for (frame, _), t in zip(frames, stamps):
            messages += self.decoder.decode(frame, t)
        for m in messages:
            if isinstance(m, RcInput):
                self.last_rc = m
                self.manual_override = m.manual_override
        return messages
