"""An attacker on the radio channel of the signed full-stack fleet, at the modem's full rate:
it changes nothing and does not starve the robots' loops.

The fleet is ``hil/scenarios/thesis-fullstack.toml`` (a leader, f1 on the SDRE inside, f2 on
the backstepping + network design outside; clocks that drift, a radio that jitters and loses
in bursts) cut to ``RUN_S``, with ``[radio] signing = true``: the fleet's frames carry MAVLink 2
signatures with a key the attacker does not have. Every robot's whole runtime runs in this
process (``sim.run``). The attacker (``RadioAttacker``) is ``sim.run``'s inject hook, called
every tick before the robots read their radios: it listens to the channel from the start
(every frame the leader sends, as sent) and from ``ATTACK_START_S`` transmits at
``MODEM_BYTES_PER_S`` (115200 baud, 8N1: everything the modem can carry), heard by every
robot, a mix of

- random bytes (``garbage``) and bytes dense in false MAVLink headers (``false_headers``: a
  0xFD with a plausible length and flags every few bytes, the resynchronising decoder's worst
  case);
- unsigned frames: FOLLOW_TARGET "from the leader" (system 1) 20 m to the left of where the
  leader is, COMMAND_LONG disarm and DO_SET_MODE (HOLD, MANUAL), SET_MODE, the formation and
  controller commands, PARAM_SET of a controller gain, of the formation, of the followed
  system and of the broadcast rate, PARAM_REQUEST_LIST (which would make a robot stream its
  parameters), from the leader's id or a base station's (255), to each robot in turn;
- RADIO_STATUS, the one message the link takes unsigned (a modem injects it): decoded, used
  for nothing;
- genuine signed frames of the leader captured at least ``REPLAY_AGE_S`` before, replayed;
- frames signed with a wrong key (a FOLLOW_TARGET, a disarm), at the current signing time.

Checked against the same run (same seed) without the attacker, whose hook only listens:

- the formation: each follower's separation and bearing RMS over the run's last 25 %
  (``run.result["followers"]``) within ``FIGURE_TOLERANCE`` (1e-9 m, 1e-9 deg). The attacker
  draws nothing from the world's random streams; if the robots refuse its every frame they
  send what they sent without it, the channel makes the same draws and the one-process run,
  deterministic, repeats itself to the last bit. The tolerance is that, and no more: one
  spoofed leader state taken moves the figures by centimetres, and an answer sent (an ACK, a
  PARAM_VALUE) shifts the channel's draws and every figure after it.
- no parameter changed, the mode, armed state, controller, supervisor decision and events as
  without the attacker;
- every attacking frame refused and counted where the decoder counts it, per robot: the
  unsigned ones in ``unsigned_rejected``, the wrong-key ones in ``bad_signature``, the replays
  in ``replayed``, each exactly as many as were sent; every garbage byte in ``garbage_bytes``;
  the RADIO_STATUS frames the only ones decoded, the link's sequence losses unchanged; every
  robot's modem received the fleet's bytes as without the attacker plus the attacker's, to the
  byte (so no robot answered anything);
- the loops not starved: each robot's sensor task (which reads the radio and decodes what it
  heard) and its control task, each at the 99th percentile of its thread CPU time within
  ``STARVATION_FACTOR`` (3) of the run without the attacker. CPU time, not the wall clock:
  on a shared machine identical runs' wall-clock p99 differ by up to 1.8 times (the other
  processes), and ``run.tick_us`` also holds the attacker's own work. As measured the flood
  adds about 70 us per world tick to a robot's receive (a 1.2 times larger p99 of the sensor
  task, the control task's unchanged); a flood 60 times the modem's, or a decoder that much
  slower per byte, makes the sensor task's p99 9 to 11 times the quiet run's:
  ``test_the_bound_is_broken_by_a_flood_the_loop_cannot_afford`` runs that one, and ``test_decoding_the_flood_costs_what_the_loop_shows`` checks
  that the run's added cost is the decoder's on its own, linear in the bytes (k ticks of the
  flood at once cost k times one: nothing grows with what came before).

``test_without_signing_the_same_attack_takes_the_fleet``: the same attacker on an unsigned link
disarms the robots and rewrites their parameters, so the refusals above are the signing's.

The attacker's bytes go to each modem in arrival order (``transmit``), not through
``RadioNetwork.inject``, which appends them behind the frames still in flight: a frame sent
later on another link but due before those would then wait behind the attacker's bytes (as
measured that alone moved the followers' separation RMS by about 1 mm in 24 s).
"""

from __future__ import annotations

import dataclasses
import math
import time
import tomllib
from collections import Counter

import numpy as np
import pytest

from firmware_py.controllers import PARAM_PREFIXES
from firmware_py.drivers.radio.mavlink import MAV, MavCodec
from firmware_py.hil.run import sim
from firmware_py.hil.run.fullstack import SIM_EPOCH_UNIX_US
from firmware_py.hil.run.results import MODEM_BYTES_PER_S
from firmware_py.hil.scenario import from_dict
from firmware_py.hil.studies import fault_matrix
from firmware_py.kernel.messages import LeaderState
from firmware_py.onboard.link import commands as cmd
from firmware_py.onboard.link import leader as leader_msgs

RUN_S = 40.0
ATTACK_START_S = 4.0
REPLAY_AGE_S = 1.0
FIGURE_TOLERANCE = 1e-9            # m and deg: see the module docstring
STARVATION_FACTOR = 3.0
STARVE_RATE, STARVE_RUN_S = 60.0, 8.0
LOOP_TASKS = ("sensors", "control")
WRONG_KEY = bytes(range(100, 132))
GCS_SYSTEM_ID = 255

UNSIGNED = ("follow_target", "disarm", "mode_hold", "mode_manual", "set_mode", "formation", "controller",
            "param_gain", "param_formation", "param_follows", "param_rate", "param_list")
# each kind's share of the flood's frames (the two kinds of garbage: of its chunks)
MIX = {"garbage": 3, "false_headers": 2, **dict.fromkeys(UNSIGNED, 1), "radio_status": 1, "replay": 4,
       "wrong_key_follow": 2, "wrong_key_disarm": 1}


def fleet(duration_s: float, signing: bool = True):
    raw = tomllib.loads(fault_matrix.SCENARIO.read_text())
    raw["name"] = "radio-attack"
    raw["duration_s"] = duration_s
    raw["radio"]["signing"] = signing
    return from_dict(raw, str(fault_matrix.SCENARIO))


def cpu_timed(fn, cpu_ns: list[int], at_us: list[int] | None = None):
    """``fn`` with the thread CPU time of each call appended to ``cpu_ns`` (CPU time, not the
    wall clock: the other processes of a shared machine do not count), and its first argument
    (the robot's time) to ``at_us`` if given."""
    def timed(*args):
        t0 = time.thread_time_ns()
        fn(*args)
        cpu_ns.append(time.thread_time_ns() - t0)
        if at_us is not None:
            at_us.append(args[0])
    return timed


class RadioAttacker:
    """The attacker on the channel (see the module docstring), as ``sim.run``'s inject hook:
    ``attacker(t_us, stack)`` every tick. It times each robot's sensor and control tasks and
    ``LinkSession.receive`` (thread CPU time); ``active`` False: it only listens and times. ``sent`` counts the frames
    sent per kind (the garbage kinds: chunks), ``garbage_bytes`` the garbage's bytes."""

    def __init__(self, scenario, active: bool = True, start_s: float = ATTACK_START_S,
                 bytes_per_s: float = MODEM_BYTES_PER_S, seed: int = 7) -> None:
        self.scenario = scenario
        self.active = active
        self.start_us = int(start_s * 1e6)
        self.bytes_per_s = bytes_per_s
        self.rng = np.random.default_rng(seed)
        self.kinds = list(MIX)
        self.weights = np.asarray([MIX[k] for k in self.kinds], float) / sum(MIX.values())
        self.sent: Counter[str] = Counter()
        self.bytes_sent = 0
        self.garbage_bytes = 0
        self.captured: list[tuple[int, bytes]] = []       # (world t_us, frame): the leader's
        self.receive_cpu_ns: dict[str, list[int]] = {}     # per robot: each LinkSession.receive
        self.receive_at_us: dict[str, list[int]] = {}      # per robot: the robot's time of each
        self.task_cpu_ns: dict[str, dict[str, list[int]]] = {}   # per robot, per task: each run
        self.blobs: list[tuple[int, bytes]] = []          # (t_us, what was sent at that tick)
        self._stack = None
        self._credit = 0.0
        self._last_us: int | None = None
        self._pending: tuple[str, bytes] | None = None
        self._turn = 0
        self._impostor = {1: MavCodec(1), GCS_SYSTEM_ID: MavCodec(GCS_SYSTEM_ID)}     # no key
        self._forger = {1: MavCodec(1, key=WRONG_KEY), GCS_SYSTEM_ID: MavCodec(GCS_SYSTEM_ID, key=WRONG_KEY)}

    # -- hooking the stack ------------------------------------------------------------------

    def _hook(self, stack) -> None:
        self._stack = stack
        network = stack.network
        send = network.send

        def listen(sender: str, frame: bytes) -> None:
            if sender == "leader":
                self.captured.append((network.t_us, frame))
            send(sender, frame)
        network.send = listen
        for name, runtime in stack.runtimes.items():
            session = runtime.robot.session
            session.receive = cpu_timed(session.receive, self.receive_cpu_ns.setdefault(name, []),
                                        self.receive_at_us.setdefault(name, []))
            loop, timed = runtime.loop, self.task_cpu_ns.setdefault(name, {})
            loop.tasks = [dataclasses.replace(t, fn=cpu_timed(t.fn, timed.setdefault(t.name, [])))
                          if t.name in LOOP_TASKS else t for t in loop.tasks]
        self.system_ids = {name: rt.robot.spec.system_id for name, rt in stack.runtimes.items()}
        self.origin = tuple(stack.fleet.configs["leader"]["robot"]["origin"])
        params = stack.runtimes["f1"].robot.params        # a gain of f1's SDRE, set to another value
        gain = next(params.name_at(i) for i in range(len(params)) if params.name_at(i).startswith(PARAM_PREFIXES["sdre"])
                    and not params.spec(params.name_at(i)).integer)
        spec, now = params.spec(gain), params.get(gain)
        value = min(spec.max, max(spec.min, 2.0 * now if now else 1.0))
        self.gain = (gain, value if value != now else (spec.max if now != spec.max else spec.min))

    def __call__(self, t_us: int, stack) -> None:
        if self._stack is None:
            self._hook(stack)
        if not self.active or t_us < self.start_us:
            self._last_us = t_us
            return
        dt_s = 0.0 if self._last_us is None else (t_us - self._last_us) * 1e-6
        self._last_us = t_us
        self._credit += self.bytes_per_s * dt_s
        out = []
        while True:
            if self._pending is None:
                self._pending = self._item(t_us)
            kind, data = self._pending
            if len(data) > self._credit:
                break
            self._credit -= len(data)
            out.append(data)
            self.sent[kind] += 1
            if kind in ("garbage", "false_headers"):
                self.garbage_bytes += len(data)
            self._pending = None
        if out:
            blob = b"".join(out)
            self.bytes_sent += len(blob)
            self.blobs.append((t_us, blob))
            transmit(stack.network, blob)

    # -- what it sends ----------------------------------------------------------------------

    def _item(self, t_us: int) -> tuple[str, bytes]:
        while True:
            kind = self.kinds[int(self.rng.choice(len(self.kinds), p=self.weights))]
            data = self._make(kind, t_us)
            if data is not None:
                return kind, data

    def _target(self) -> int:
        ids = list(self.system_ids.values())
        self._turn += 1
        return ids[self._turn % len(ids)]

    def _spoofed_leader(self) -> LeaderState | None:
        """Where the leader believes it is, 20 m to its left, stamped on its clock now (an
        attacker who knows where the leader is: the most convincing spoof)."""
        own = self._stack.runtimes["leader"].robot.own
        if own is None:
            return None
        c, s = math.cos(own.heading_rad), math.sin(own.heading_rad)
        return dataclasses.replace(LeaderState.from_vehicle(own), x_m=own.x_m - 20.0 * s, y_m=own.y_m + 20.0 * c)

    def _make(self, kind: str, t_us: int) -> bytes | None:
        rng = self.rng
        if kind == "garbage":
            return rng.integers(0, 256, int(rng.integers(20, 120)), dtype=np.uint8).tobytes()
        if kind == "false_headers":
            out = bytearray()
            for _ in range(int(rng.integers(10, 30))):
                out += bytes((MAV.PROTOCOL_MARKER_V2, int(rng.integers(0, 256)), int(rng.choice([0, 1]))))
                out += rng.integers(0, 256, int(rng.integers(0, 4)), dtype=np.uint8).tobytes()
            return bytes(out)
        if kind == "replay":
            old = [f for t, f in self.captured if t <= t_us - REPLAY_AGE_S * 1e6]
            return old[int(rng.integers(len(old)))] if old else None
        unix_us = SIM_EPOCH_UNIX_US + t_us
        if kind.startswith("wrong_key"):
            sender = 1 if kind == "wrong_key_follow" else GCS_SYSTEM_ID
            msg = self._message("follow_target" if sender == 1 else "disarm")
            if msg is None:
                return None
            codec = self._forger[sender]
            codec.set_time(unix_us)
            return codec.encode(msg)
        msg = self._message(kind)
        if msg is None:
            return None
        return self._impostor[1 if kind in ("follow_target", "radio_status") else GCS_SYSTEM_ID].encode(msg)

    def _message(self, kind: str):
        if kind == "follow_target":
            fake = self._spoofed_leader()
            return None if fake is None else leader_msgs.follow_target(fake, self.origin,
                                                                       0.5 * self.scenario.plant.length_m)
        if kind == "radio_status":
            return MAV.MAVLink_radio_status_message(10, 10, 0, 0, 0, 65535, 65535)
        target = self._target()
        if kind == "disarm":
            return command(target, MAV.MAV_CMD_COMPONENT_ARM_DISARM, 0.0)
        if kind == "mode_hold":
            return command(target, MAV.MAV_CMD_DO_SET_MODE, 1.0, 4.0)
        if kind == "mode_manual":
            return command(target, MAV.MAV_CMD_DO_SET_MODE, 1.0, 0.0)
        if kind == "set_mode":
            return MAV.MAVLink_set_mode_message(target, MAV.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED, 4)
        if kind == "formation":
            return command(target, cmd.CMD_SET_FORMATION, 12.0, 45.0)
        if kind == "controller":
            return command(target, cmd.CMD_SELECT_CONTROLLER, 0.0)
        if kind == "param_list":
            return MAV.MAVLink_param_request_list_message(target, 0)
        name, value = {"param_gain": self.gain, "param_formation": ("FORM_SEP_M", 12.0),
                       "param_follows": ("FOLL_SYSID", 3.0), "param_rate": ("BCAST_RATE_HZ", 0.0)}[kind]
        return MAV.MAVLink_param_set_message(target, 1, name.encode(), float(value), MAV.MAV_PARAM_TYPE_REAL32)


def transmit(network, data: bytes) -> None:
    """``data`` on the air now, heard by every robot's modem. Each port gets it in arrival
    order (``RadioPort._deliver``), before the frames still in flight: ``network.inject``
    appends it behind them, and a frame sent later on another link whose delivery falls
    before theirs would then wait behind the attacker's bytes, which a radio never does."""
    for port in network.ports.values():
        port._deliver(network.t_us, data)


def command(target: int, command_id: int, p1: float, p2: float = 0.0):
    return MAV.MAVLink_command_long_message(target, 1, command_id, 0, p1, p2, 0.0, 0.0, 0.0, 0.0, 0.0)


# -- the runs ---------------------------------------------------------------------------------

@pytest.fixture(scope="module")
def runs():
    """The signed fleet without the attacker (only listening) and with it, same seed."""
    scenario = fleet(RUN_S)
    quiet, attacker = RadioAttacker(scenario, active=False), RadioAttacker(scenario)
    return sim.run(scenario, inject=quiet), quiet, sim.run(scenario, inject=attacker), attacker


def decoder_counts(run, name: str) -> dict[str, int]:
    return run.radio["robots"][name]["decoder"]["radio"]


def p99(samples_ns: list[int]) -> float:
    return float(np.percentile(samples_ns, 99)) / 1000.0


def test_the_attacker_floods_at_the_modems_full_rate_with_every_kind(runs):
    _, _, attacked, attacker = runs
    span_s = RUN_S - ATTACK_START_S - 1.0 / attacked.scenario.control_rate_hz
    assert attacker.bytes_sent == pytest.approx(MODEM_BYTES_PER_S * span_s, abs=300)   # within one item
    assert set(attacker.sent) == set(MIX) and min(attacker.sent.values()) >= 100


def test_the_formation_is_as_without_the_attacker(runs):
    base, _, attacked, _ = runs
    assert not base.aborted and not attacked.aborted
    for quiet, hit in zip(base.result["followers"], attacked.result["followers"], strict=True):
        assert quiet["separation_error_rms_last_quarter_m"] < 0.05 and quiet["bearing_error_rms_last_quarter_deg"] < 1.0   # in formation
        assert hit["separation_error_rms_last_quarter_m"] == pytest.approx(quiet["separation_error_rms_last_quarter_m"], abs=FIGURE_TOLERANCE)
        assert hit["bearing_error_rms_last_quarter_deg"] == pytest.approx(quiet["bearing_error_rms_last_quarter_deg"], abs=FIGURE_TOLERANCE)
        assert hit["nonfinite_commands"] == 0


def test_no_parameter_mode_or_arming_changed(runs):
    base, _, attacked, _ = runs
    for name, quiet in base.result["robots"].items():
        hit = attacked.result["robots"][name]
        assert hit["params_changed"] == quiet["params_changed"] == {}
        assert (hit["mode"], hit["armed"], hit["controller"]) == (quiet["mode"], quiet["armed"], quiet["controller"])
        assert (hit["mode"], hit["armed"]) == ("leader" if name == "leader" else "follower", True)
        assert hit["runtime"]["decision"] == quiet["runtime"]["decision"]
        assert [e["text"] for e in hit["runtime"]["events"]] == [e["text"] for e in quiet["runtime"]["events"]]


def test_every_attacking_frame_is_refused_and_counted(runs):
    """Each robot hears the whole flood: each kind refused, counted once, nothing lost in the
    garbage. The leader's own frames sent back to it are replays too (a robot that took its own
    stream for a new one acted on them: the leader heard "itself", its FOLL_SYSID)."""
    base, quiet_attacker, attacked, attacker = runs
    sent = attacker.sent
    for name in base.result["robots"]:
        quiet, hit = decoder_counts(base, name), decoder_counts(attacked, name)
        assert quiet["unsigned_rejected"] == quiet["bad_signature"] == quiet["replayed"] == 0
        assert hit["unsigned_rejected"] == sum(sent[k] for k in UNSIGNED)
        assert hit["bad_signature"] == sent["wrong_key_follow"] + sent["wrong_key_disarm"]
        assert hit["replayed"] == sent["replay"]
        assert hit["garbage_bytes"] - quiet["garbage_bytes"] == attacker.garbage_bytes
        # decoded: the fleet's own frames, as many as without the attacker, and the RADIO_STATUS
        assert hit["frames"] - quiet["frames"] == sent["radio_status"]
        assert hit["lost"] == quiet["lost"]
        assert hit["bytes_in"] - quiet["bytes_in"] == attacker.bytes_sent
    for follower in base.result["followers"]:
        quiet, hit = base.radio["robots"][follower["name"]], attacked.radio["robots"][follower["name"]]
        assert (hit["leader_states_received"], hit["leader_states_rejected"]) == \
            (quiet["leader_states_received"], quiet["leader_states_rejected"])


def test_the_loops_are_not_starved(runs):
    """Each robot's sensor task (the radio's reading and decoding) and control task, each at
    its 99th percentile of CPU time within STARVATION_FACTOR of the run without the attacker
    (see the module docstring)."""
    base, quiet, attacked, attacker = runs
    for name in base.result["robots"]:
        for task in LOOP_TASKS:
            assert p99(attacker.task_cpu_ns[name][task]) <= STARVATION_FACTOR * p99(quiet.task_cpu_ns[name][task]), \
                (name, task)


def test_the_bound_is_broken_by_a_flood_the_loop_cannot_afford(runs):
    """The same attacker STARVE_RATE times faster than the modem (what a decoder STARVE_RATE
    times as slow per byte would cost): every robot's sensor task, which decodes it, past the
    bound."""
    _, quiet, _, _ = runs
    scenario = fleet(STARVE_RUN_S)
    starving = RadioAttacker(scenario, bytes_per_s=STARVE_RATE * MODEM_BYTES_PER_S)
    sim.run(scenario, inject=starving)
    for name in quiet.task_cpu_ns:
        assert p99(starving.task_cpu_ns[name]["sensors"]) > STARVATION_FACTOR * p99(quiet.task_cpu_ns[name]["sensors"])


def test_decoding_the_flood_costs_what_the_loop_shows(runs):
    """One tick of the flood through a follower's decoder on its own: its CPU time per tick is
    what the attack added to the robots' receive in the run, per tick of the flood (the robots
    read their radios several times a tick; 0.5 to 3 times: in the run the rest of the stack
    shares the caches), and k ticks of it at once
    cost k times one (within 1.5): nothing grows with what came before."""
    base, quiet, attacked, attacker = runs
    key = sim.fleet_key(attacked.scenario)

    def cost_ns(chunks: list[tuple[int, bytes]]) -> np.ndarray:
        decoder, out = MavCodec(2, key=key), []
        for t_us, data in chunks:
            decoder.set_time(SIM_EPOCH_UNIX_US + t_us)
            t0 = time.thread_time_ns()
            decoder.feed(data, t_us)
            out.append(time.thread_time_ns() - t0)
        return np.asarray(out, float)

    per_tick = cost_ns(attacker.blobs).mean()
    k = 25
    grouped = [(attacker.blobs[i + k - 1][0], b"".join(b for _, b in attacker.blobs[i:i + k]))
               for i in range(0, len(attacker.blobs) - k + 1, k)]
    assert cost_ns(grouped).mean() / k == pytest.approx(per_tick, rel=0.5)
    from_us = int((ATTACK_START_S + 1.0) * 1e6)            # the robots' calls under attack
    ticks = sum(1 for t_us, _ in attacker.blobs if t_us >= from_us)

    def spent_ns(run, name: str) -> float:
        return sum(c for c, t in zip(run.receive_cpu_ns[name], run.receive_at_us[name]) if t >= from_us)
    added = np.mean([(spent_ns(attacker, n) - spent_ns(quiet, n)) / ticks for n in quiet.receive_cpu_ns])
    assert 0.5 * per_tick <= added <= 3.0 * per_tick, (added, per_tick)


def test_a_robot_refuses_its_own_frames_sent_back_to_it():
    """A signed frame of this codec's own system and component is one of its own, sent back: a
    replay, whatever its timestamp (as a new stream it would pass: it is within the minute)."""
    key, now_us = bytes(range(32)), SIM_EPOCH_UNIX_US
    leader, follower = MavCodec(1, key=key), MavCodec(2, key=key)
    own = MavCodec(1, key=key)                              # the leader's decoder
    for codec in (leader, follower, own):
        codec.set_time(now_us)
    frame = leader.encode(MAV.MAVLink_heartbeat_message(MAV.MAV_TYPE_GROUND_ROVER, MAV.MAV_AUTOPILOT_GENERIC,
                                                        0, 0, 0, 3))
    assert len(follower.feed(frame)) == 1                   # to another system: genuine
    assert own.feed(frame) == [] and own.counters.replayed == 1 and own.counters.frames == 0
    other = MavCodec(1, component_id=2, key=key)            # another component of the same system
    other.set_time(now_us)
    assert len(other.feed(frame)) == 1


def test_a_frame_taken_unsigned_does_not_count_in_the_signed_streams_loss():
    """RADIO_STATUS passes unsigned (a modem injects it), so anyone can send it with the
    leader's system id and any sequence number: it must not make the leader's link look lossy
    (its loss goes to the base station as LDR_LINK and SYS_STATUS)."""
    key, now_us = bytes(range(32)), SIM_EPOCH_UNIX_US
    leader, follower, impostor = MavCodec(1, key=key), MavCodec(2, key=key), MavCodec(1)
    for codec in (leader, follower):
        codec.set_time(now_us)
    hb = MAV.MAVLink_heartbeat_message(MAV.MAV_TYPE_GROUND_ROVER, MAV.MAV_AUTOPILOT_GENERIC, 0, 0, 0, 3)
    status = MAV.MAVLink_radio_status_message(10, 10, 0, 0, 0, 65535, 65535)
    impostor._mav.seq = 128                                 # half the sequence away
    stream = leader.encode(hb) + impostor.encode(status) + leader.encode(hb) + impostor.encode(status) \
        + leader.encode(hb)
    assert [m.get_type() for m in follower.feed(stream)] == ["HEARTBEAT", "RADIO_STATUS"] * 2 + ["HEARTBEAT"]
    assert follower.counters.lost == 0 and follower.streams[(1, 1)].received == 3


def test_without_signing_the_same_attack_takes_the_fleet():
    """The attacker's frames are ones a robot acts on: on an unsigned link they disarm it,
    change its mode and its parameters (so the signed run's checks are not passed by frames
    a robot would have ignored anyway)."""
    scenario = fleet(STARVE_RUN_S, signing=False)
    attacker = RadioAttacker(scenario)
    run = sim.run(scenario, inject=attacker)
    for name, robot in run.result["robots"].items():
        changed = set(robot["params_changed"])
        # FOLL_SYSID = 3 for everyone: f2 (system 3) refuses to follow itself, whoever asks
        assert ({"FORM_SEP_M", "FOLL_SYSID"} if name != "f2" else {"FORM_SEP_M"}) <= changed, (name, changed)
        assert name != "f2" or "FOLL_SYSID" not in changed, (name, changed)
        assert not robot["armed"] or robot["mode"] in ("stop", "manual"), (name, robot["mode"], robot["armed"])
    assert "BCAST_RATE_HZ" in run.result["robots"]["leader"]["params_changed"]     # the followers' is 0 already
    assert attacker.gain[0] in run.result["robots"]["f1"]["params_changed"]
    assert decoder_counts(run, "f1")["unsigned_rejected"] == 0
