"""One robot's MAVLink application protocol: its ports, their codecs, what comes in and
what goes out. What the messages mean to the robot is the application's (the robot core,
``firmware_py.onboard.robot.Robot``, an ``Application``).

In (``receive``): every port is read and every frame decoded (one codec per port each way:
framing buffers, sequence numbers and signing are per link), written to the tlog, and
dispatched (each port's frames, both ways, into that port's tlog when it has one: the radio's
apart from the base station's link):

| message | from | goes to |
|---|---|---|
| FOLLOW_TARGET, GLOBAL_POSITION_INT | the followed system (``Application.follows``) | its state to ``Application.leader_heard`` (``leader_unusable`` if it cannot be used); once a FOLLOW_TARGET was heard, GLOBAL_POSITION_INT is not used (our robots send both) |
| PARAM_* | anyone | the parameter protocol (``link.params``), its answers sent at once |
| COMMAND_LONG, COMMAND_INT (DO_SET_HOME), SET_MODE | to this system | the typed request (``link.commands``) to ``Application.request``, its result as COMMAND_ACK; AUTOPILOT_VERSION and HOME_POSITION (``Application.home``) answered here, HOME_POSITION after a DO_SET_HOME too |
| TIMESYNC request (``tc1 = 0``) | to this system, or broadcast | answered at once on the port it came by: ``tc1`` = our clock (ns), ``ts1`` echoed |
| TIMESYNC answer | the system we sync with | if its ``ts1`` is one of our pending requests: a sample for the clock-offset estimate (``estimator.time_sync``) |
| MISSION_* | to this system | the mission protocol (``link.mission``), its answers sent at once |
| REQUEST_DATA_STREAM | to this system | the streams' rates (``SR0_`` parameters), within the telemetry budget |
| FILE_TRANSFER_PROTOCOL | | refused |

Out: the robot's own state as FOLLOW_TARGET on the radio port (``broadcast``, on absolute
deadlines: no burst after a stall), and to the base station (``report``: on the gcs port if
there is one, else the radio) the telemetry due (``link.telemetry``), the parameter stream
and the events queued (``events``) as STATUSTEXT. A message a field of which its type cannot
carry is dropped and counted (``unencodable``); every frame sent goes to the tlog too.

Time sync (``sync``): TIMESYNC requests to a peer (the followed robot) on the radio port at a
rate, ``ts1`` = our monotonic clock in ns (the clock the robot's states are stamped with), the
last ``SYNC_PENDING`` kept to match the answers; ``peer_offset_us`` is the peer's clock minus
ours. The dialect's TIMESYNC (ardupilotmega, pymavlink) carries no target fields, so a request
is a broadcast that every robot on the channel answers; a dialect that has
``target_system``/``target_component`` gets them set (the request to the peer, the answer to the
requester), and then a request addressed to another system is not answered.
"""

from __future__ import annotations

import struct
from collections import deque
from typing import Callable, Protocol

from firmware_py.drivers.radio.mavlink import MAV, MavCodec, StreamStats
from firmware_py.drivers.radio.tlog import TlogWriter
from firmware_py.drivers.transport import Transport
from firmware_py.estimator import time_sync
from firmware_py.kernel.messages import LeaderState, VehicleState
from firmware_py.onboard.link import commands as cmd
from firmware_py.onboard.link import leader as leader_msgs
from firmware_py.onboard.link import telemetry as tm
from firmware_py.onboard.link.mission import MissionProtocol
from firmware_py.onboard.link.params import ParamProtocol
from firmware_py.onboard.params import ParamRegistry

PARAMS_PER_TICK = 10                     # PARAM_VALUEs streamed per report (500/s at 50 Hz)
SYNC_PENDING = 8                         # TIMESYNC requests kept to match their answers
TIMESYNC_TARGETED = "target_system" in MAV.MAVLink_timesync_message.fieldnames


def timesync_message(tc1_ns: int, ts1_ns: int, target_system: int = 0, target_component: int = 0):
    """A TIMESYNC (a request with ``tc1_ns = 0``); the target only where the dialect carries one."""
    if TIMESYNC_TARGETED:
        return MAV.MAVLink_timesync_message(tc1_ns, ts1_ns, target_system, target_component)
    return MAV.MAVLink_timesync_message(tc1_ns, ts1_ns)


def timesync_answer(msg, system_id: int, now_ns: int):
    """The answer to the TIMESYNC request ``msg`` at our ``now_ns``; None if it is not a
    request or is addressed to another system."""
    if msg.tc1 != 0 or getattr(msg, "target_system", 0) not in (0, system_id):
        return None
    # tc1 = 0 would read as a request: at our clock's very start the answer says 1 ns
    return timesync_message(max(now_ns, 1), msg.ts1, msg.get_srcSystem(), msg.get_srcComponent())


class Application(Protocol):
    """What the link serves."""

    follows: int                         # the system id whose states are the followed robot's
    home: tuple[float, float, float] | None   # lat deg, lon deg, alt m (None: not set yet)

    def leader_heard(self, state: LeaderState, t_us: int) -> None:
        """The followed robot's state, arrived at ``t_us``."""

    def leader_unusable(self) -> None:
        """A state from the followed system that could not be used."""

    def request(self, request: cmd.Request) -> int:
        """Carry out an operator's request; the MAV_RESULT to answer it with."""


class LinkSession:
    """The link of the robot ``system_id`` over ``ports`` (by name: ``radio``, ``gcs``),
    serving the parameters ``params``. ``origin``: the fleet's (the local frame's geodetic
    origin); ``length_m``: the followed robot's wheelbase (its states' steering angle);
    ``lever_m``: the broadcast own state's CG ahead of the rear axle; ``persist``: saves the
    parameters after a PARAM_SET."""

    def __init__(self, system_id: int, ports: dict[str, Transport], params: ParamRegistry, *,
                 origin: tuple[float, float, float], length_m: float, lever_m: float,
                 signing_key: bytes | None = None, telemetry: tm.TelemetryRates = tm.TelemetryRates(),
                 telemetry_budget_bytes_per_s: float = tm.TELEMETRY_BUDGET_BYTES_PER_S, tlogs: dict[str, TlogWriter] | None = None, persist: Callable[[], None] | None = None,
                 time_sync_config: time_sync.TimeSyncConfig = time_sync.TimeSyncConfig()) -> None:
        self.system_id = system_id
        self.ports = dict(ports)
        self.origin = origin
        self.lever_m = lever_m
        self.tlogs = {name: w for name, w in (tlogs or {}).items() if name in self.ports}   # a tlog per port
        self.encoders = {name: MavCodec(system_id, key=signing_key) for name in self.ports}
        self.decoders = {name: MavCodec(system_id, key=signing_key) for name in self.ports}
        self.param_protocol = ParamProtocol(params, system_id, persist=persist)
        self.schedule = tm.Schedule(telemetry)
        # each stream's rate is its SR0_ parameter (the file's overrides too); a change that would
        # take the streams over the budget is refused by the parameters' rule
        self.params = params
        self.telemetry_budget_bytes_per_s = telemetry_budget_bytes_per_s
        self._refused_streams: set[tuple[int, float]] = set()   # REQUEST_DATA_STREAMs already refused
        for stream in tm.STREAMS:
            if tm.stream_param(stream) in params:
                self.schedule.set_rate(stream, params.get(tm.stream_param(stream)))
        params.add_rule(tm.RATE_PARAM_PREFIX, self._rate_refusal)
        params.subscribe(lambda name, value: self.schedule.set_rate(tm.param_stream(name), value), tm.RATE_PARAM_PREFIX)
        self.events: deque[tuple[int, str]] = deque()   # (severity, text) to go out as STATUSTEXT
        self.home_changed: tuple[float, float, float] | None = None   # a new home to announce (HOME_POSITION)
        self.outbox: deque = deque()                   # messages for the base station at the next report
        self.mission: MissionProtocol | None = None    # the mission protocol, when the application keeps one
        self.unencodable: dict[str, int] = {}          # messages dropped: a field out of its type's range
        self._length_m = length_m
        self._gpi = leader_msgs.GlobalPositionTracker(origin, length_m)
        self._follow_target_seen = False
        self._next_broadcast_us = 0
        self._sync_config = time_sync_config
        self.time_sync = time_sync.TimeSyncState(time_sync_config)   # the peer's clock against ours
        self._sync_peer: int | None = None
        self._sync_pending: deque[int] = deque(maxlen=SYNC_PENDING)
        self._next_sync_us = 0
        self.heartbeat_us: dict[int, int] = {}      # each system's last HEARTBEAT, by system id

    # -- in -----------------------------------------------------------------------------------

    def receive(self, t_us: int, unix_us: int, app: Application) -> None:
        """Read every port and dispatch every message in it (see the module docstring)."""
        for name, port in self.ports.items():
            data = port.read()
            if not data:
                continue
            decoder = self.decoders[name]
            decoder.set_time(unix_us)
            tlog = self.tlogs.get(name)
            for msg in decoder.feed(data, t_us):
                if tlog is not None:
                    tlog.write(unix_us, bytes(msg.get_msgbuf()))
                self._dispatch(name, msg, t_us, unix_us, app)

    def _dispatch(self, port: str, msg, t_us: int, unix_us: int, app: Application) -> None:
        kind = msg.get_type()
        if kind in ("FOLLOW_TARGET", "GLOBAL_POSITION_INT"):
            if msg.get_srcSystem() == app.follows:
                self._leader(kind, msg, t_us, app)
            return
        if kind.startswith("PARAM_"):
            for reply in self.param_protocol.handle(msg):
                self._send(port, reply, unix_us)
            return
        if kind.startswith("MISSION_") and self.mission is not None:
            for reply in self.mission.handle(msg):
                self._send(port, reply, unix_us)
            return
        if kind == "REQUEST_DATA_STREAM":
            self._data_stream(port, msg, unix_us)
            return
        if kind == "FILE_TRANSFER_PROTOCOL":
            reply = cmd.ftp_refusal(msg, self.system_id)
            if reply is not None:
                self._send(port, reply, unix_us)
            return
        if kind in ("COMMAND_LONG", "COMMAND_INT", "SET_MODE"):
            self._command(port, msg, t_us, unix_us, app)
            return
        if kind == "TIMESYNC":
            self._timesync(port, msg, t_us, unix_us)
        elif kind == "HEARTBEAT":
            self.heartbeat_us[msg.get_srcSystem()] = t_us

    def _timesync(self, port: str, msg, t_us: int, unix_us: int) -> None:
        now_ns = t_us * 1000
        if msg.tc1 == 0:
            reply = timesync_answer(msg, self.system_id, now_ns)
            if reply is not None:
                self._send(port, reply, unix_us)
            return
        if msg.get_srcSystem() != self._sync_peer or msg.ts1 not in self._sync_pending:
            return                   # an answer to someone else's request, or a stale one
        if getattr(msg, "target_system", 0) not in (0, self.system_id):
            return
        self._sync_pending.remove(msg.ts1)
        self.time_sync = time_sync.update(self.time_sync, msg.ts1, msg.tc1, now_ns)

    # -- telemetry rates ------------------------------------------------------------------------

    def _rates(self, **changes: float) -> dict[str, float]:
        rates = {n: self.schedule.rate_hz(n) for n in tm.STREAMS}
        rates.update(changes)
        return rates

    def _over_budget(self, rates: dict[str, float]) -> str | None:
        load = tm.load_bytes_per_s(rates, signed=True)
        if load <= self.telemetry_budget_bytes_per_s + 1e-9:
            return None
        return f"over budget {load:.0f}>{self.telemetry_budget_bytes_per_s:.0f} B/s"     # (a STATUSTEXT's 50)

    def _rate_refusal(self, name: str, value: float) -> str | None:
        return self._over_budget(self._rates(**{tm.param_stream(name): value}))

    def _apply_rates(self, rates: dict[str, float]) -> None:
        """Set the streams' parameters to ``rates`` (lowered ones first: every step within the budget)."""
        for stream in sorted(rates, key=lambda n: rates[n] - self.schedule.rate_hz(n)):
            self.params.set(tm.stream_param(stream), rates[stream])

    def _set_interval(self, port: str, request: cmd.SetMessageInterval, unix_us: int) -> int:
        streams = tm.streams_of(request.message_id)
        if not streams:
            self._send(port, tm.statustext(f"MSG_INTERVAL {request.message_id}: not sent here",
                                           MAV.MAV_SEVERITY_WARNING), unix_us)
            return MAV.MAV_RESULT_DENIED
        if request.interval_us == 0:               # the configured default
            hz = {n: self.params.spec(tm.stream_param(n)).default for n in streams}
        else:
            hz = dict.fromkeys(streams, 0.0 if request.interval_us < 0 else 1e6 / request.interval_us)
        why = "above %g Hz" % tm.MAX_RATE_HZ if max(hz.values()) > tm.MAX_RATE_HZ else self._over_budget(self._rates(**hz))
        if why is not None:
            self._send(port, tm.statustext(f"MSG_INTERVAL refused: {why}", MAV.MAV_SEVERITY_WARNING), unix_us)
            return MAV.MAV_RESULT_DENIED
        self._apply_rates(hz)
        return MAV.MAV_RESULT_ACCEPTED

    def _data_stream(self, port: str, msg, unix_us: int) -> None:
        """REQUEST_DATA_STREAM: a group of streams (``tm.DATA_STREAMS``) to a rate, or off; one
        that would go over the budget is refused, said once per distinct request."""
        if msg.target_system != self.system_id or msg.target_component not in (0, 1):
            return
        streams = tm.DATA_STREAMS.get(msg.req_stream_id, ())
        hz = float(min(msg.req_message_rate, tm.MAX_RATE_HZ)) if msg.start_stop else 0.0
        if not streams:
            return
        rates = dict.fromkeys(streams, hz)
        why = self._over_budget(self._rates(**rates))
        if why is None:
            self._apply_rates(rates)
        elif (msg.req_stream_id, hz) not in self._refused_streams:
            self._refused_streams.add((msg.req_stream_id, hz))
            self._send(port, tm.statustext(f"STREAM {msg.req_stream_id} @{hz:g}Hz refused: {why}",
                                           MAV.MAV_SEVERITY_WARNING), unix_us)

    def _leader(self, kind: str, msg, t_us: int, app: Application) -> None:
        state = (leader_msgs.from_follow_target(msg, self.origin, self._length_m)
                 if kind == "FOLLOW_TARGET" else self._gpi.update(msg))
        if state is None:
            app.leader_unusable()
            return
        if kind == "FOLLOW_TARGET":
            self._follow_target_seen = True
        elif self._follow_target_seen:
            return                   # our robots send both: FOLLOW_TARGET is the one to use
        app.leader_heard(state, t_us)

    def _command(self, port: str, msg, t_us: int, unix_us: int, app: Application) -> None:
        request = cmd.decode(msg, self.system_id)
        if request is None:
            if msg.get_type() in ("COMMAND_LONG", "COMMAND_INT") and cmd.for_us(msg, self.system_id):
                self._send(port, cmd.ack(msg, MAV.MAV_RESULT_UNSUPPORTED), unix_us)
            return
        if isinstance(request, cmd.RequestVersion):
            self._send(port, cmd.autopilot_version(), unix_us)
            result = MAV.MAV_RESULT_ACCEPTED
        elif isinstance(request, cmd.SetMessageInterval):
            result = self._set_interval(port, request, unix_us)
        elif isinstance(request, cmd.GetMessageInterval):
            streams = tm.streams_of(request.message_id)
            hz = max((self.schedule.rate_hz(n) for n in streams), default=0.0)
            interval = (int(round(1e6 / hz)) if hz > 0.0 else -1) if streams else 0     # -1 off, 0 not available
            self._send(port, MAV.MAVLink_message_interval_message(request.message_id, interval), unix_us)
            result = MAV.MAV_RESULT_ACCEPTED
        elif isinstance(request, cmd.RequestHome):
            result = MAV.MAV_RESULT_ACCEPTED if app.home is not None else MAV.MAV_RESULT_FAILED   # no fix yet
        else:
            result = app.request(request)
        reply = cmd.ack(msg, result)
        if reply is not None:
            self._send(port, reply, unix_us)
        if isinstance(request, (cmd.RequestHome, cmd.SetHome)) and result == MAV.MAV_RESULT_ACCEPTED:
            self._send(port, tm.home_position(t_us, app.home, self.origin), unix_us)
            self.home_changed = None

    def stream(self, port: str, system_id: int, component_id: int = 1) -> StreamStats | None:
        """What ``port`` received from (``system_id``, ``component_id``): frames and gaps."""
        decoder = self.decoders.get(port)
        return None if decoder is None else decoder.streams.get((system_id, component_id))

    # -- out ----------------------------------------------------------------------------------

    def broadcast(self, t_us: int, unix_us: int, own: VehicleState | None, rate_hz: float) -> None:
        """``own`` as FOLLOW_TARGET on the radio port, at ``rate_hz`` (0: never)."""
        if own is None or rate_hz <= 0.0 or t_us < self._next_broadcast_us:
            return
        period = int(1e6 / rate_hz)
        self._next_broadcast_us += period                 # absolute deadlines; no burst after a stall
        if self._next_broadcast_us <= t_us:
            self._next_broadcast_us = t_us + period
        msg = leader_msgs.follow_target(LeaderState.from_vehicle(own), self.origin, self.lever_m)
        self._send("radio", msg, unix_us)

    def sync(self, t_us: int, unix_us: int, peer: int, rate_hz: float) -> None:
        """A TIMESYNC request to system ``peer`` on the radio port, at ``rate_hz`` (0: never).
        A new peer starts the estimate afresh."""
        if peer != self._sync_peer:
            self._sync_peer = peer
            self.time_sync = time_sync.TimeSyncState(self._sync_config)
            self._sync_pending.clear()
        if rate_hz <= 0.0 or t_us < self._next_sync_us:
            return
        period = int(1e6 / rate_hz)
        self._next_sync_us += period                      # absolute deadlines; no burst after a stall
        if self._next_sync_us <= t_us:
            self._next_sync_us = t_us + period
        ts1_ns = t_us * 1000
        self._sync_pending.append(ts1_ns)
        self._send("radio", timesync_message(0, ts1_ns, peer, 0), unix_us)

    def peer_offset_us(self, t_us: int) -> float | None:
        """The sync peer's clock minus ours at our ``t_us`` (None before enough exchanges)."""
        return time_sync.offset_us(self.time_sync, t_us)

    def report(self, t_us: int, unix_us: int, status: Callable[[int], tm.Status]) -> None:
        """To the base station: the telemetry due (``status(t_us)`` asked only then), the
        parameter stream's next values, the events queued."""
        port = "gcs" if "gcs" in self.ports else "radio"
        if port not in self.ports:
            return
        due = self.schedule.due(t_us)
        if due:
            now = status(t_us)
            for name in due:
                for msg in tm.messages(name, now, self.origin):
                    self._send(port, msg, unix_us)
        for msg in self.param_protocol.pending(PARAMS_PER_TICK):
            self._send(port, msg, unix_us)
        if self.home_changed is not None:
            self._send(port, tm.home_position(t_us, self.home_changed, self.origin), unix_us)
            self.home_changed = None
        while self.outbox:
            self._send(port, self.outbox.popleft(), unix_us)
        while self.events:
            severity, text = self.events.popleft()
            self._send(port, tm.statustext(text, severity), unix_us)

    def _send(self, port: str, msg, unix_us: int) -> None:
        if port not in self.ports:
            port = "radio" if "radio" in self.ports else "gcs"
            if port not in self.ports:
                return
        encoder = self.encoders[port]
        encoder.set_time(unix_us)
        try:
            frame = encoder.encode(msg)
        except (struct.error, ValueError, OverflowError, TypeError):
            # a value the message cannot carry (a position beyond int32 degE7, a NaN in an
            # integer field): that message is dropped and counted, the loop goes on
            self.unencodable[msg.get_type()] = self.unencodable.get(msg.get_type(), 0) + 1
            return
        self.ports[port].write(frame)
        tlog = self.tlogs.get(port)
        if tlog is not None:
            tlog.write(unix_us, frame)

    def close(self) -> None:
        """Close the tlogs (the ports are their opener's)."""
        for tlog in self.tlogs.values():
            tlog.close()
