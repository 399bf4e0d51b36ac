"""The MAVLink mission protocol (``MAV_MISSION_TYPE_MISSION``) over a robot's stored mission,
pure: ``MissionProtocol.handle`` takes a decoded message and returns the messages to send;
the link sends them. What a mission means to the robot (the leader's route) is the
application's: an upload is handed to ``accept(items)``, which answers with a
``MAV_MISSION_RESULT``.

* upload: MISSION_COUNT -> MISSION_REQUEST_INT for each item in turn (MISSION_ITEM_INT or
  MISSION_ITEM answers it) -> MISSION_ACK with ``accept``'s result; a count of 0 clears.
  An item out of turn is asked for again; a new MISSION_COUNT restarts the upload.
* download: MISSION_REQUEST_LIST -> MISSION_COUNT; MISSION_REQUEST_INT (or MISSION_REQUEST) of
  an item -> MISSION_ITEM_INT (MISSION_ITEM); a request beyond the count -> MISSION_ACK
  ``MAV_MISSION_INVALID_SEQUENCE``.
* MISSION_CLEAR_ALL -> ``accept(())`` and its MISSION_ACK.

Only the mission type is served: a fence or rally request is answered with MISSION_ACK
``MAV_MISSION_UNSUPPORTED`` (a ground station then knows the robot has none).
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any, Callable

from firmware_py.drivers.radio.mavlink import MAV

MISSION_TYPE = MAV.MAV_MISSION_TYPE_MISSION
MAX_ITEMS = 200                      # a route longer than this is refused (MAV_MISSION_NO_SPACE)


@dataclass(frozen=True, slots=True)
class MissionItem:
    """One mission item as MISSION_ITEM_INT carries it (x, y: degrees x 1e7 in the global frames)."""

    seq: int
    frame: int
    command: int
    current: int
    autocontinue: int
    params: tuple[float, float, float, float]
    x: int
    y: int
    z: float

    @classmethod
    def from_message(cls, msg: Any) -> "MissionItem":
        if msg.get_type() == "MISSION_ITEM":                       # floats: degrees
            x, y = int(round(msg.x * 1e7)), int(round(msg.y * 1e7))
        else:
            x, y = int(msg.x), int(msg.y)
        return cls(int(msg.seq), int(msg.frame), int(msg.command), int(msg.current), int(msg.autocontinue),
                   (float(msg.param1), float(msg.param2), float(msg.param3), float(msg.param4)), x, y, float(msg.z))

    def message(self, target_system: int, target_component: int, as_int: bool = True) -> Any:
        p1, p2, p3, p4 = self.params
        if as_int:
            return MAV.MAVLink_mission_item_int_message(target_system, target_component, self.seq, self.frame,
                                                        self.command, self.current, self.autocontinue, p1, p2, p3, p4,
                                                        self.x, self.y, self.z, MISSION_TYPE)
        return MAV.MAVLink_mission_item_message(target_system, target_component, self.seq, self.frame, self.command,
                                                self.current, self.autocontinue, p1, p2, p3, p4, self.x * 1e-7,
                                                self.y * 1e-7, self.z, MISSION_TYPE)

    def as_dict(self) -> dict[str, Any]:
        return {"seq": self.seq, "frame": self.frame, "command": self.command, "current": self.current,
                "autocontinue": self.autocontinue, "params": list(self.params), "x": self.x, "y": self.y, "z": self.z}

    @classmethod
    def from_dict(cls, d: dict[str, Any]) -> "MissionItem":
        return cls(int(d["seq"]), int(d["frame"]), int(d["command"]), int(d["current"]), int(d["autocontinue"]),
                   tuple(float(v) for v in d["params"]), int(d["x"]), int(d["y"]), float(d["z"]))  # type: ignore[arg-type]


class MissionProtocol:
    """Answers the mission messages addressed to ``system_id``; ``items`` the mission in force."""

    def __init__(self, system_id: int, accept: Callable[[tuple[MissionItem, ...]], int],
                 items: tuple[MissionItem, ...] = (), component_id: int = 1) -> None:
        self.system_id = system_id
        self.component_id = component_id
        self.items = items
        self._accept = accept
        self._upload: list[MissionItem] | None = None      # the items received so far
        self._upload_count = 0
        self._uploader = (0, 0)

    def _for_us(self, msg: Any) -> bool:
        return msg.target_system == self.system_id and msg.target_component in (self.component_id, 0)

    def handle(self, msg: Any) -> list:
        kind = msg.get_type()
        if not kind.startswith("MISSION_") or kind in ("MISSION_CURRENT", "MISSION_ITEM_REACHED") or not self._for_us(msg):
            return []
        src = (msg.get_srcSystem(), msg.get_srcComponent())
        if getattr(msg, "mission_type", MISSION_TYPE) != MISSION_TYPE:
            if kind == "MISSION_ACK":
                return []
            return [self._ack(src, MAV.MAV_MISSION_UNSUPPORTED, getattr(msg, "mission_type", MISSION_TYPE))]
        if kind == "MISSION_REQUEST_LIST":
            return [MAV.MAVLink_mission_count_message(src[0], src[1], len(self.items), MISSION_TYPE)]
        if kind in ("MISSION_REQUEST_INT", "MISSION_REQUEST"):
            if not 0 <= msg.seq < len(self.items):
                return [self._ack(src, MAV.MAV_MISSION_INVALID_SEQUENCE)]
            return [self.items[msg.seq].message(src[0], src[1], as_int=kind == "MISSION_REQUEST_INT")]
        if kind == "MISSION_CLEAR_ALL":
            return [self._ack(src, self._accepted(()))]
        if kind == "MISSION_COUNT":
            if msg.count > MAX_ITEMS:
                return [self._ack(src, MAV.MAV_MISSION_NO_SPACE)]
            if msg.count == 0:
                return [self._ack(src, self._accepted(()))]
            self._upload, self._upload_count, self._uploader = [], int(msg.count), src
            return [self._request(0)]
        if kind in ("MISSION_ITEM_INT", "MISSION_ITEM") and self._upload is not None:
            if msg.seq != len(self._upload):
                return [self._request(len(self._upload))]        # out of turn: ask again for the one due
            self._upload.append(MissionItem.from_message(msg))
            if len(self._upload) < self._upload_count:
                return [self._request(len(self._upload))]
            items, self._upload = tuple(self._upload), None
            return [self._ack(src, self._accepted(items))]
        return []

    def _accepted(self, items: tuple[MissionItem, ...]) -> int:
        result = self._accept(items)
        if result == MAV.MAV_MISSION_ACCEPTED:
            self.items = items
        return result

    def _request(self, seq: int) -> Any:
        return MAV.MAVLink_mission_request_int_message(self._uploader[0], self._uploader[1], seq, MISSION_TYPE)

    def _ack(self, to: tuple[int, int], result: int, mission_type: int = MISSION_TYPE) -> Any:
        return MAV.MAVLink_mission_ack_message(to[0], to[1], result, mission_type)
