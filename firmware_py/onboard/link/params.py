"""The MAVLink parameter protocol over a ``firmware_py.onboard.params.ParamRegistry``, pure.

``ParamProtocol.handle`` takes a decoded message and returns the message objects to send
now; ``pending`` drains an ongoing PARAM_REQUEST_LIST stream at the pace the link allows.
Nothing here packs bytes or does I/O: the link packs (sequence numbers, signing) and sends.

* PARAM_REQUEST_LIST (to us, or broadcast to system 0): (re)start streaming every parameter
  in index order.
* PARAM_REQUEST_READ: by ``param_index`` if >= 0, else by ``param_id``; an unknown one gets
  no answer (as ArduPilot), only a count.
* a parameter the robot changes itself (the formation and controller commands, a refused
  change reverted): its PARAM_VALUE at the next report, unasked.
* PARAM_SET: the stored value comes back as PARAM_VALUE, after ``persist()`` when there are
  unsaved changes. A refused value gets the *current* value (so the client sees the set did
  not take) and a STATUSTEXT warning with the reason; an unknown name only the STATUSTEXT. A
  parameter that is not live also gets a notice that it takes effect at the restart. A
  ``persist`` that fails with ``OSError`` (a full or read-only disk) is reported by a
  STATUSTEXT, not raised: the value is applied, the robot keeps running.

float32 on the wire: PARAM_VALUE and PARAM_SET carry a float32, the registry keeps float64.
A PARAM_VALUE reports the float32 rounding of the stored value (packing rounds it). A
PARAM_SET's float32 stands for every float64 that rounds to it; the one stored is, in order,
the current value (a client writing back what it read changes nothing), a bound of the range
(so the limit itself can be set), else the shortest decimal that rounds to that float32
(what the user typed: 0.3, not 0.30000001192092896). So any value inside the range is
accepted, and reads back equal to the float32 that was sent. Integer parameters
(MAV_PARAM_TYPE_INT32) carry their value as a float too ("C cast", as ArduPilot).
"""

from __future__ import annotations

from dataclasses import asdict, dataclass
from typing import Any, Callable

import numpy as np
from pymavlink.dialects.v20 import ardupilotmega as mavlink2

from firmware_py.onboard.link.telemetry import statustext
from firmware_py.onboard.params import ParamError, ParamRegistry, ParamSpec



@dataclass
class ParamCounters:
    list_requests: int = 0
    read_requests: int = 0
    sets_accepted: int = 0
    sets_rejected: int = 0      # refused values and unknown names
    unknown_names: int = 0      # in a read or a set
    persist_failures: int = 0

    def as_dict(self) -> dict[str, int]:
        return asdict(self)


def param_id(raw: str | bytes) -> str:
    """A ``param_id`` as received (str or bytes, NUL padded) -> the name."""
    if isinstance(raw, bytes):
        raw = raw.decode("ascii", errors="replace")
    return raw.split("\0", 1)[0]


def from_wire(value: float, spec: ParamSpec, current: float) -> float:
    """The float64 to store for a PARAM_SET's float32 ``value`` (see the module docstring)."""
    f32 = np.float32(value)
    for candidate in (current, spec.min, spec.max):
        if np.float32(candidate) == f32:
            return candidate
    return float(str(f32))


class ParamProtocol:
    """Answers the parameter messages addressed to ``system_id``/``component_id``."""

    def __init__(self, registry: ParamRegistry, system_id: int, component_id: int = 1,
                 persist: Callable[[], None] | None = None) -> None:
        self.registry = registry
        self.system_id = system_id
        self.component_id = component_id
        self._persist = persist
        self.counters = ParamCounters()
        self._next = len(registry)   # index of the next streamed PARAM_VALUE; len: no stream
        self._answering: str | None = None    # the name a PARAM_SET is being answered for
        self._changed: dict[str, None] = {}   # changed by the robot (a command, a revert): to announce
        registry.subscribe(self._on_change)

    def _on_change(self, name: str, value: float) -> None:
        if name != self._answering:
            self._changed[name] = None

    def _for_us(self, msg: Any, broadcast: bool = False) -> bool:
        system_ok = msg.target_system == self.system_id or (broadcast and msg.target_system == 0)
        return system_ok and msg.target_component in (self.component_id, 0)

    def handle(self, msg: Any) -> list:
        """The messages to send now in answer to the decoded message ``msg``."""
        kind = msg.get_type()
        if kind == "PARAM_REQUEST_LIST" and self._for_us(msg, broadcast=True):
            self.counters.list_requests += 1
            self._next = 0
        elif kind == "PARAM_REQUEST_READ" and self._for_us(msg):
            return self._read(msg)
        elif kind == "PARAM_SET" and self._for_us(msg):
            return self._set(msg)
        return []

    def pending(self, budget: int) -> list:
        """Up to ``budget`` PARAM_VALUEs: first of the parameters the robot changed itself (a
        command's, a mode's, a refused change reverted: a ground station stays in step without
        a fetch), then of the ongoing PARAM_REQUEST_LIST stream."""
        out = []
        while self._changed and len(out) < budget:
            name = next(iter(self._changed))
            del self._changed[name]
            out.append(self._value(self.registry.index(name)))
        while self._next < len(self.registry) and len(out) < budget:
            out.append(self._value(self._next))
            self._next += 1
        return out

    def _value(self, index: int) -> Any:
        name = self.registry.name_at(index)
        kind = mavlink2.MAV_PARAM_TYPE_INT32 if self.registry.spec(name).integer else mavlink2.MAV_PARAM_TYPE_REAL32
        return mavlink2.MAVLink_param_value_message(
            name.encode("ascii"), self.registry.get(name), kind, len(self.registry), index)

    def _read(self, msg: Any) -> list:
        self.counters.read_requests += 1
        try:
            name = self.registry.name_at(msg.param_index) if msg.param_index >= 0 else param_id(msg.param_id)
            index = self.registry.index(name)
        except ParamError:
            self.counters.unknown_names += 1
            return []
        return [self._value(index)]

    def _set(self, msg: Any) -> list:
        name = param_id(msg.param_id)
        if name not in self.registry:
            self.counters.unknown_names += 1
            self.counters.sets_rejected += 1
            return [statustext(f"PARAM_SET {name} refused: unknown", mavlink2.MAV_SEVERITY_WARNING)]
        spec, index = self.registry.spec(name), self.registry.index(name)
        self._answering = name
        try:
            self.registry.set(name, from_wire(msg.param_value, spec, self.registry.get(name)))
        except ParamError as exc:
            self.counters.sets_rejected += 1
            return [self._value(index),
                    statustext(f"PARAM_SET {name} refused: {exc.reason}", mavlink2.MAV_SEVERITY_WARNING)]
        finally:
            self._answering = None
        self.counters.sets_accepted += 1
        out = [self._value(index)]
        if self._persist is not None and self.registry.dirty:
            try:
                self._persist()
            except OSError as exc:
                self.counters.persist_failures += 1
                out.append(statustext(f"{name} set, not saved: {exc.strerror or exc}", mavlink2.MAV_SEVERITY_WARNING))
        if not spec.live:
            out.append(statustext(f"{name} takes effect at restart", mavlink2.MAV_SEVERITY_NOTICE))
        return out
