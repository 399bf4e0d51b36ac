"""Every byte decoder by device name: what ``dump``, the codec benchmark and the fuzz script
work through. A decoder has ``feed(data, t_us) -> list[message]`` and ``counters``."""

from __future__ import annotations

from typing import Any, Callable


def _mnav() -> Any:
    from firmware_py.drivers.mnav.codec import MnavDecoder
    return MnavDecoder()


def _maestro() -> Any:
    from firmware_py.drivers.pwm.maestro import MaestroCommandDecoder
    return MaestroCommandDecoder()


def _encoder() -> Any:
    from firmware_py.drivers.encoder.evdev import EvdevDecoder
    return EvdevDecoder()


def _mnav_ss() -> Any:
    from firmware_py.drivers.pwm.mnav_ss import SsDecoder
    return SsDecoder()


DECODERS: dict[str, Callable[[], Any]] = {
    "mnav": _mnav,            # MNAV100CA device -> host frames
    "maestro": _maestro,      # Pololu Maestro host -> device commands
    "encoder": _encoder,      # rotary-encoder evdev input events
    "mnav-ss": _mnav_ss,      # MNAV 'SS' servo packets, host -> device
}


def decoder(device: str) -> Any:
    if device not in DECODERS:
        raise ValueError(f"unknown device {device!r}; expected one of {', '.join(DECODERS)}")
    return DECODERS[device]()
