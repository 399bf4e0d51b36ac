"""A HIL run watched as it happens: ``sim SCENARIO --live`` serves the fleet over the Foxglove
WebSocket protocol (the ``foxglove-sdk`` package, the ``[live]`` extra); open Foxglove, connect
to ``ws://HOST:PORT`` (default ``ws://127.0.0.1:8765``) and load
``docs/foxglove/firmware_py.json`` for the layout.

Channels, per robot NAME (log times: the run's wall clock, ``SIM_EPOCH`` based in one process):

* ``/NAME/truth``: ``foxglove.PoseInFrame`` in frame ``enu``, the simulated plant's pose;
* ``/NAME/estimate``: ``foxglove.PoseInFrame``, the robot's navigation filter (once it is
  ready; none in real time, where the filters run in the robots' processes);
* ``/NAME/formation`` (followers): JSON ``{"separation_error_m", "bearing_error_deg",
  "tau_n_m", "steer_cmd_rad", "speed_mps"}``, the truth's formation errors and the command.

``speed``: the run is paced to ``speed`` times real time (1: as it happens; 0: as fast as it
goes, what the tests use).
"""

from __future__ import annotations

import math
import time
from typing import Any

FORMATION_SCHEMA = {
    "type": "object", "title": "firmware_py.LiveFormation",
    "properties": {"separation_error_m": {"type": "number"}, "bearing_error_deg": {"type": "number"},
                   "tau_n_m": {"type": "number"}, "steer_cmd_rad": {"type": "number"}, "speed_mps": {"type": "number"}}}
DEFAULT_PORT = 8765


class LiveError(ValueError):
    """The live view cannot start (the extra is not installed, the port is taken)."""


class LiveView:
    def __init__(self, robots: list[str], followers: list[str], host: str = "127.0.0.1", port: int = DEFAULT_PORT,
                 speed: float = 1.0, name: str = "firmware_py HIL") -> None:
        try:
            import foxglove
            import foxglove.messages
            from foxglove.channels import PoseInFrameChannel
        except ImportError:
            raise LiveError("sim --live needs the foxglove-sdk package: pip install 'firmware_py[live]'") from None
        if not (math.isfinite(speed) and speed >= 0.0):
            raise LiveError(f"--live-speed must be a number >= 0, got {speed!r}")
        self._m = foxglove.messages
        self._ctx = foxglove.Context()
        try:
            self.server = foxglove.start_server(name=name, host=host, port=port, context=self._ctx)
        except Exception as exc:            # noqa: BLE001 - the SDK's own error types vary
            raise LiveError(f"sim --live: cannot serve on {host}:{port}: {exc}") from None
        self.port = self.server.port
        self.speed = speed
        self._truth = {n: PoseInFrameChannel(f"/{n}/truth", context=self._ctx) for n in robots}
        self._estimate = {n: PoseInFrameChannel(f"/{n}/estimate", context=self._ctx) for n in robots}
        self._formation = {n: foxglove.Channel(f"/{n}/formation", schema=FORMATION_SCHEMA, context=self._ctx)
                           for n in followers}
        self._wall0: float | None = None

    def _pose(self, x: float, y: float, heading: float, log_ns: int) -> Any:
        m = self._m
        half = 0.5 * heading
        return m.PoseInFrame(timestamp=m.Timestamp(log_ns // 1_000_000_000, log_ns % 1_000_000_000), frame_id="enu",
                             pose=m.Pose(position=m.Vector3(x=x, y=y, z=0.0),
                                         orientation=m.Quaternion(x=0.0, y=0.0, z=math.sin(half), w=math.cos(half))))

    def tick(self, t_s: float, unix_us: int, sampled: dict[str, Any], estimates: dict[str, Any],
             formation: dict[str, dict[str, float]]) -> None:
        """One tick: every robot's poses, every follower's errors; then wait for the pace."""
        log_ns = unix_us * 1000
        for name, s in sampled.items():
            self._truth[name].log(self._pose(s.x_m, s.y_m, s.heading_rad, log_ns), log_time=log_ns)
            est = estimates.get(name)
            if est is not None:
                e = est.state
                self._estimate[name].log(self._pose(e.x_m, e.y_m, e.heading_rad, log_ns), log_time=log_ns)
        for name, row in formation.items():           # strict JSON: a non-finite value as null
            self._formation[name].log({k: (v if math.isfinite(v) else None) for k, v in row.items()}, log_time=log_ns)
        if self.speed > 0.0:
            now = time.perf_counter()
            if self._wall0 is None:
                self._wall0 = now - t_s / self.speed
            wait = self._wall0 + t_s / self.speed - now
            if wait > 0:
                time.sleep(wait)

    def close(self) -> None:
        self.server.stop()
