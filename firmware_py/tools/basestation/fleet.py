"""The fleet as the base station sees it: for each system id heard, its last vehicle
HEARTBEAT, position, named values, parameters, STATUSTEXT lines and link statistics, built
from accepted messages (``Fleet.handle``; no I/O), and the table the tool prints and the
JSON it writes (``Vehicle.as_dict``). Times are seconds on a monotonic clock.
"""

from __future__ import annotations

import math
from collections import deque
from dataclasses import dataclass, field
from typing import Any, Sequence

from pymavlink import mavutil
from pymavlink.dialects.v20 import ardupilotmega as mavlink2

from firmware_py.drivers.radio.stats import LinkStats
from firmware_py.tools.basestation.actions import enum_name

RATE_WINDOW_S = 5.0             # rx/s is measured over this window
STATUSTEXT_KEPT = 10            # last lines per robot in the JSON


def link_stats() -> LinkStats:
    """One system's link statistics: every frame, rx/s over the last 5 s (over the time since
    the first frame, at least 1 s, while that is shorter)."""
    return LinkStats(RATE_WINDOW_S, min_span_s=1.0)


def _us(t_s: float) -> int:
    return round(t_s * 1e6)


def mode_name(mav_type: int, base_mode: int, custom_mode: int) -> str:
    """A HEARTBEAT's mode as a name, like ``mavutil.mode_string_v10`` (ArduPilot tables by
    vehicle type): 'FOLLOW', 'Mode(77)' for a number the table lacks, 'Mode(0x..)' when the
    custom-mode flag is clear."""
    if not base_mode & mavlink2.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED:
        return f"Mode(0x{base_mode:02x})"
    table = mavutil.mode_mapping_bynumber(mav_type) or {}
    return table.get(custom_mode, f"Mode({custom_mode})")


def _round(value: float | None, digits: int = 3) -> float | None:
    return None if value is None else round(value, digits)


_NOT_VEHICLES = frozenset((mavlink2.MAV_TYPE_GCS, mavlink2.MAV_TYPE_GIMBAL, mavlink2.MAV_TYPE_ADSB,
                           mavlink2.MAV_TYPE_ONBOARD_CONTROLLER))


def is_vehicle_heartbeat(msg: Any) -> bool:
    """A HEARTBEAT from a robot's autopilot, not from a GCS, gimbal or companion computer
    (the rule of pymavlink's ``probably_vehicle_heartbeat``)."""
    return msg.type not in _NOT_VEHICLES and msg.autopilot != mavlink2.MAV_AUTOPILOT_INVALID


@dataclass
class Vehicle:
    """The last known state of one system id, from the frames it sent."""

    sysid: int
    link: LinkStats = field(default_factory=link_stats)
    compid: int | None = None           # the component whose HEARTBEAT is the vehicle's
    heartbeat: Any = None               # the last vehicle HEARTBEAT
    heartbeat_s: float | None = None
    position: dict[str, Any] | None = None
    position_s: float | None = None
    named: dict[str, float] = field(default_factory=dict)
    params: dict[str, tuple[float, int]] = field(default_factory=dict)    # name -> value, MAV_PARAM_TYPE
    statustext: deque = field(default_factory=lambda: deque(maxlen=STATUSTEXT_KEPT))

    def as_dict(self, now_s: float) -> dict[str, Any]:
        hb = self.heartbeat
        out: dict[str, Any] = {"sysid": self.sysid, "compid": self.compid}
        if hb is None:
            out.update(type=None, autopilot=None, mode=None, custom_mode=None, armed=None,
                       system_status=None, heartbeat_age_s=None)
        else:
            out.update(type=enum_name("MAV_TYPE", hb.type, "MAV_TYPE_"),
                       autopilot=enum_name("MAV_AUTOPILOT", hb.autopilot, "MAV_AUTOPILOT_"),
                       mode=mode_name(hb.type, hb.base_mode, hb.custom_mode), custom_mode=hb.custom_mode,
                       armed=bool(hb.base_mode & mavlink2.MAV_MODE_FLAG_SAFETY_ARMED),
                       system_status=enum_name("MAV_STATE", hb.system_status, "MAV_STATE_"),
                       heartbeat_age_s=_round(now_s - self.heartbeat_s))
        out["position"] = None if self.position is None else {
            **self.position, "age_s": _round(now_s - self.position_s)}
        out["named_values"] = dict(self.named)
        out["params"] = {name: value for name, (value, _) in self.params.items()}
        out["statustext"] = [{"severity": sev, "text": text} for sev, text in self.statustext]
        out["link"] = self.link.as_dict(_us(now_s))
        return out


def position_from(msg: Any) -> dict[str, Any]:
    """GLOBAL_POSITION_INT -> degrees, metres, metres per second; heading None if unknown."""
    return {"lat_deg": msg.lat * 1e-7, "lon_deg": msg.lon * 1e-7, "alt_m": msg.alt * 1e-3,
            "relative_alt_m": msg.relative_alt * 1e-3, "speed_mps": math.hypot(msg.vx, msg.vy) * 0.01,
            "heading_deg": None if msg.hdg == 65535 else msg.hdg * 0.01}


class Fleet:
    """Every system id heard from. ``handle`` takes an accepted (decoded, signature-checked)
    message and the monotonic time it arrived; no I/O."""

    def __init__(self) -> None:
        self.vehicles: dict[int, Vehicle] = {}

    def vehicle(self, sysid: int) -> Vehicle:
        return self.vehicles.setdefault(sysid, Vehicle(sysid))

    def has_heartbeat(self, sysid: int) -> bool:
        v = self.vehicles.get(sysid)
        return v is not None and v.heartbeat is not None

    def handle(self, msg: Any, t_s: float) -> None:
        v = self.vehicle(msg.get_srcSystem())
        compid = msg.get_srcComponent()
        v.link.record(_us(t_s), compid, msg.get_seq())
        kind = msg.get_type()
        if kind == "HEARTBEAT":
            if is_vehicle_heartbeat(msg) and v.compid in (None, compid):
                v.compid, v.heartbeat, v.heartbeat_s = compid, msg, t_s
        elif kind == "GLOBAL_POSITION_INT":
            v.position, v.position_s = position_from(msg), t_s
        elif kind == "NAMED_VALUE_FLOAT":
            v.named[msg.name] = float(msg.value)
        elif kind == "PARAM_VALUE":
            v.params[msg.param_id] = (float(msg.param_value), msg.param_type)
        elif kind == "STATUSTEXT":
            v.statustext.append((enum_name("MAV_SEVERITY", msg.severity, "MAV_SEVERITY_"), msg.text))

    def snapshot(self, now_s: float) -> dict[str, dict[str, Any]]:
        return {str(s): self.vehicles[s].as_dict(now_s) for s in sorted(self.vehicles)}


def format_statustext(sysid: int, severity: str, text: str) -> str:
    return f"[{sysid}] {severity}: {text}"


_TABLE = (("sys", 4, ">"), ("mode", 10, "<"), ("armed", 5, "<"), ("status", 9, "<"),
          ("lat", 12, ">"), ("lon", 13, ">"), ("m/s", 6, ">"), ("SEP_ERR", 8, ">"),
          ("BEAR_ERR", 8, ">"), ("rx/s", 6, ">"), ("loss%", 6, ">"), ("age s", 6, ">"))


def _cell(value: Any, spec: str) -> str:
    if value is None:
        return "-"
    if isinstance(value, bool):
        return "yes" if value else "no"
    return format(value, spec) if spec else str(value)


def format_fleet_table(vehicles: Sequence[dict[str, Any]]) -> str:
    """The compact fleet table (header and one line per system) from ``Vehicle.as_dict``
    records: position in degrees, speed m/s, SEP_ERR m, BEAR_ERR deg, loss % of frames sent,
    age s since the last frame."""
    lines = [" ".join(f"{name:{align}{width}}" for name, width, align in _TABLE).rstrip()]
    for v in vehicles:
        pos = v.get("position") or {}
        named, link = v.get("named_values", {}), v["link"]
        cells = (_cell(v["sysid"], "d"), _cell(v.get("mode"), ""), _cell(v.get("armed"), ""),
                 _cell(v.get("system_status"), ""), _cell(pos.get("lat_deg"), ".7f"),
                 _cell(pos.get("lon_deg"), ".7f"), _cell(pos.get("speed_mps"), ".2f"),
                 _cell(named.get("SEP_ERR"), ".3f"), _cell(named.get("BEAR_ERR"), ".2f"),
                 _cell(link["rx_per_s"], ".1f"), _cell(link["loss_pct"], ".1f"), _cell(link["age_s"], ".1f"))
        lines.append(" ".join(f"{c:{align}{width}}" for c, (_, width, align) in zip(cells, _TABLE)).rstrip())
    return "\n".join(lines)
