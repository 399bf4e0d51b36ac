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


def _ssc32() -> Any:
    from firmware_py.drivers.pwm.ssc32 import Ssc32CommandDecoder
    return Ssc32CommandDecoder()


def _ssc32_replies() -> Any:
    from firmware_py.drivers.pwm.ssc32 import Ssc32ReplyDecoder
    return Ssc32ReplyDecoder()


DECODERS: dict[str, Callable[[], Any]] = {
    "mnav": _mnav,            # MNAV100CA device -> host frames
    "maestro": _maestro,      # Pololu Maestro host -> device commands
    "encoder": _encoder,      # rotary-encoder evdev input events
    "mnav-ss": _mnav_ss,      # MNAV 'SS' servo packets, host -> device
    "ssc32": _ssc32,          # Lynxmotion SSC-32 host -> board commands
    "ssc32-replies": _ssc32_replies,   # SSC-32 board -> host movement status
}


def decoder(device: str) -> Any:
    if device not in DECODERS:
        raise ValueError(f"unknown device {device!r}; expected one of {', '.join(DECODERS)}")
    return DECODERS[device]()
