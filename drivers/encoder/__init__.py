"""HEDS-5500 wheel encoder: decoding, count sources and wheel speed.

``quadrature``  x4 decoder of sampled A/B lines (illegal-transition errors, quality figure)
``unwrap``      cumulative count from a wrapping 24/32-bit hardware counter
``evdev``       pure codec of the Linux ``rotary-encoder`` input-event stream
``sources``     the thin I/O shell: sysfs Generic Counter, evdev, sampled lines
``speed``       M/T-method wheel speed (M-method fallback for polled counters)

The HIL emulator that renders a simulated wheel as these sources' inputs is
``firmware_py.hil.world.emulators.encoder``.
"""

from firmware_py.drivers.encoder.evdev import EvdevDecoder, EvdevError, InputEvent, encode_events, event_size
from firmware_py.drivers.encoder.quadrature import COUNTS_PER_REV, CYCLES_PER_REV, EncoderError, QuadratureDecoder
from firmware_py.drivers.encoder.sources import EvdevSource, SampledLinesSource, SysfsCounterSource
from firmware_py.drivers.encoder.speed import WHEEL_RADIUS_M, SpeedError, SpeedEstimator
from firmware_py.drivers.encoder.unwrap import Unwrapper, UnwrapError

__all__ = [
    "COUNTS_PER_REV", "CYCLES_PER_REV", "WHEEL_RADIUS_M",
    "EncoderError", "EvdevError", "SpeedError", "UnwrapError",
    "QuadratureDecoder", "Unwrapper", "EvdevDecoder", "InputEvent", "encode_events", "event_size",
    "SysfsCounterSource", "EvdevSource", "SampledLinesSource",
    "SpeedEstimator",
]
