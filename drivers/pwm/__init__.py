"""PWM motor controller: the drive ESC and the steering servo behind one codec interface.

The controllers command a ``DriveCommand`` (drive torque, steering angle); the actuator map
(``firmware_py.drivers.pwm.actuator``) turns it into pulse widths (``PulseTargets``); a ``ServoCodec``
turns those into the bytes of one particular controller board:

* ``firmware_py.drivers.pwm.maestro``  -- Pololu Maestro, compact and Pololu protocols (the reference board)
* ``firmware_py.drivers.pwm.ssc32``    -- Lynxmotion SSC-32, ASCII group moves
* ``firmware_py.drivers.pwm.mnav_ss``  -- the MNAV100CA's own servo outputs, the 'SS' packet

Every codec is pure (no I/O, no threads, no clock reads); ``ActuatorOutput`` in
``firmware_py.drivers.pwm.actuator`` is the thin shell that writes the bytes to a transport. This module
holds only what they share, so that it can be imported without importing any board.
"""

from __future__ import annotations

from typing import Protocol, runtime_checkable

from firmware_py.kernel.messages import PulseTargets


class PwmRangeError(ValueError):
    """A channel, pulse width or field value that the controller board cannot take.

    Raised at encode time, never on the wire: a pulse the board would clamp or misread is a
    configuration error that must surface before the robot moves.
    """


@runtime_checkable
class ServoCodec(Protocol):
    """What the actuator output needs of a controller board: pulse widths -> bytes."""

    def encode_targets(self, targets: PulseTargets) -> bytes:
        """The bytes that set every ``(channel, width_us)`` of ``targets``; raises
        ``PwmRangeError`` for a channel or width the board cannot take."""
        ...
