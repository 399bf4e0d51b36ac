"""Mutation fuzzing of every parser that takes outside input (a script; ``tests/test_fuzz_smoke.py``
runs each codec for a few hundred inputs in CI):

    python tests/fuzz_codecs.py [--inputs 1000000] [--structured-inputs N] [--codec mnav ...] [--seed 1]
                                [--json out/fuzz.json] [--artifacts DIR]

Each codec says which side runs it (``SIDES``):

* robot -- the robot process parses it: ``mnav`` (the MNAV100CA's frames), ``encoder`` (the
  wheel encoder's evdev records), ``radio`` (the MAVLink 2 stream decoder), ``robot`` (the
  robot core's whole MAVLink handling: frames in on its radio port, its dispatch -- leader
  states, parameters, commands -- its control tick and telemetry), ``config`` (a robot's TOML
  tables).
* host -- the host side of a device protocol the robot's drivers speak: ``maestro-replies``
  (the Pololu Maestro's answers to Get Position / Get Moving State / Get Errors, matched to
  the questions asked; the runtime writes the PWM port and does not read it).
* hil -- the HIL world's device emulators parse it, never the robot: ``maestro-commands``
  (the Maestro emulator's command decoder), ``mnav-ss`` (the MNAV emulator's servo-packet
  decoder), ``scenario`` (a scenario's TOML).
* tool -- the log tools: ``recorder`` (a log segment's reader; crashes and hangs only: an MCAP
  stream has no sync marker to find after damage).

Each byte input is a stream of valid frames mutated by random bit flips, byte replacements,
insertions, deletions, truncations, duplications and splices of random bytes, fed to a fresh
decoder in random pieces. The evdev stream has no framing and a character device only ever
delivers whole 24-byte records, so it is mutated in whole records (content damaged, records
inserted and dropped) and then read in arbitrary pieces. Checked for every input:

* crash: an exception escapes ``feed``;
* hang: the input takes longer than ``--max-ms`` (a slow one is re-timed three times and is a
  hang only if it stays slow, since the machine may be busy);
* sync failure: two valid frames appended after the input do not both come out (the first
  may wait for the second). For ``robot`` they are leader states, which the core must take
  (its count of leader states heard moves by two); for ``maestro-replies`` they are answers
  asked for after a silence longer than the decoder's timeout;
* miscount (the MAVLink decoders, ``radio`` and the robot's own): a byte fed is neither in
  a frame returned, nor counted in ``garbage_bytes``, nor waiting in the buffer -- the
  counters telemetry reports would hide damage.

Structured inputs (``config``, ``scenario``) are mutated by changing values' types and
magnitudes, deleting and adding keys; the parser must accept the input or refuse it with its
own error naming the file, never raise anything else (a crash), within ``--max-ms``.

Prints one row per codec; ``--json OUT`` also writes them (per codec: side, inputs, crashes,
hangs, sync failures, miscounts, CRC collisions, worst ms, inputs/s, seed). Exit code 1 on
any failure; a failing input is written to ``ARTIFACTS/fuzz-{crash,hang,desync,miscount}-<codec>-<n>.bin``.
"""

from __future__ import annotations

import argparse
import json
import random
import sys
import time
import traceback
from pathlib import Path
from typing import Any, Callable

ROOT = Path(__file__).resolve().parents[1]

WALL0_US = 1_767_225_600_000_000       # the robot harness's wall clock at its t = 0
TICK_US = 20_000                       # one control tick per read (50 Hz)


# -- corpora: valid frames, and how many check frames a decoded list holds ------------------


def mnav_corpus() -> tuple[list[bytes], Callable[[list], int]]:
    from firmware_py.drivers.mnav import codec
    from firmware_py.kernel.messages import RcInput
    imu = tuple(range(-7, 7))
    gps = codec.GpsFields(1, 2, 3, -917713000, 379514000, 300000, 77)
    ch = (32768,) * 8
    frames = [codec.encode_frame("S", imu, ch), codec.encode_frame("N", imu, ch, 1, gps),
              codec.encode_frame("I", imu, ch, 2, gps, (1, 2, 3)), codec.encode_frame("n", imu, ch, 0, gps)]
    return frames, lambda msgs: sum(isinstance(m, RcInput) for m in msgs)


def maestro_commands_corpus() -> tuple[list[bytes], Callable[[list], int]]:
    from firmware_py.drivers.pwm import maestro as m
    frames = [m.encode_set_target(0, 6000), m.encode_set_target(5, 4000, device=12),
              m.encode_set_multiple_targets(0, (6000, 6100, 6200)), m.encode_set_speed(1, 140),
              m.encode_set_acceleration(1, 4, device=12), m.encode_get_position(3), m.encode_get_errors(),
              m.encode_get_moving_state(device=12), m.encode_go_home()]
    return frames, len


CHECK_POSITION_QUS = 6000              # the check answers: channel 0 at 1500 us, no errors


def maestro_replies_corpus() -> tuple[list[bytes], Callable[[list], int]]:
    from firmware_py.drivers.pwm import maestro as m
    frames = [m.encode_position_reply(CHECK_POSITION_QUS), m.encode_moving_state_reply(True),
              m.encode_moving_state_reply(False), m.encode_position_reply(7000),
              m.encode_errors_reply(m.ERROR_SERIAL_PROTOCOL), m.encode_errors_reply(0)]

    def check_answers(msgs: list) -> int:
        return sum((isinstance(r, m.PositionReply) and r.channel == 0 and r.position_qus == CHECK_POSITION_QUS)
                   or (isinstance(r, m.ErrorsReply) and r.error_bits == 0) for r in msgs)
    return frames, check_answers


def evdev_corpus() -> tuple[list[bytes], Callable[[list], int]]:
    from firmware_py.drivers.encoder.evdev import encode_events, step_events
    frames = [encode_events(step_events(1_700_000_000_000_000 + 1000 * k, (-1) ** k)) for k in range(4)]
    return frames, len


def mnav_ss_corpus() -> tuple[list[bytes], Callable[[list], int]]:
    from firmware_py.drivers.pwm.mnav_ss import encode_counts
    frames = [encode_counts([32768] * 9), encode_counts([1, 65535, 32768, 1000, 2000, 3000, 4000, 5000, 6000])]
    return frames, len


def radio_frames() -> list[bytes]:
    from firmware_py.onboard.link import leader as leader_msgs
    from firmware_py.onboard.link import telemetry as tm
    from firmware_py.drivers.radio.mavlink import MAV, MavCodec
    from firmware_py.kernel.messages import LeaderState
    enc = MavCodec(1)
    state = LeaderState(1_000_000, 10.0, -5.0, 0.3, 5.0, 0.05, 0.1)
    msgs = [leader_msgs.follow_target(state, (37.9514, -91.7713, 300.0), 0.395),
            MAV.MAVLink_param_set_message(2, 1, b"FORM_SEP_M", 4.5, 9),
            MAV.MAVLink_param_request_list_message(2, 1),
            MAV.MAVLink_command_long_message(2, 1, 176, 0, 1, 0, 0, 0, 0, 0, 0),
            MAV.MAVLink_heartbeat_message(6, 8, 0, 0, 4, 3), tm.statustext("fuzz", 6)]
    return [enc.encode(m) for m in msgs]


def radio_corpus() -> tuple[list[bytes], Callable[[list], int]]:
    return radio_frames(), len


def robot_corpus() -> tuple[list[bytes], Callable[[list], int]]:
    frames = radio_frames()
    return [frames[0], frames[1], frames[3], frames[0]], len      # the check frames: two leader states


def recorder_frames() -> list[bytes]:
    """A recorder segment (MCAP) cut at its top-level records: the magic, the header and
    metadata, the definitions, three chunks (raw bytes, a topic, an event), the end."""
    import tempfile
    from firmware_py.kernel.messages import DriveCommand
    from firmware_py.onboard.recorder.writer import Recorder
    with tempfile.TemporaryDirectory() as d:
        with Recorder(d, "fuzz", flush_interval_s=0.0, fsync_interval_s=None) as rec:
            rec.raw_in(1000, "mnav", bytes(range(40)))
            rec.poll(1000)
            rec.topic(2000, DriveCommand(2000, 1.5, 0.1))
            rec.poll(2000)
            rec.event(3000, "event", severity=4, text="x")
        data = rec.paths[0].read_bytes()
    frames, p = [data[:8]], 8
    while p + 9 <= len(data):
        end = p + 9 + int.from_bytes(data[p + 1:p + 9], "little")
        frames.append(data[p:end])
        p = end
    frames.append(data[p:])
    return frames


def recorder_corpus() -> tuple[list[bytes], Callable[[list], int]]:
    # no sync check (the count is 0 whatever is read): MCAP has no sync marker, so a damaged
    # length ends a segment, the reader's documented limit; crashes and hangs are checked
    return recorder_frames(), lambda records: 0


# -- harnesses: a decoder's ``feed`` with what the check needs around it ----------------------
# Optional methods the fuzz loop calls: ``before_check()`` just before the check frames are
# fed, ``miscount()`` after them (a description of bytes the counters lost, or None).


def accounted_mav_codec():
    """``MavCodec`` that also adds up the bytes of the frames it returns (``framed_bytes``)."""
    from firmware_py.drivers.radio.mavlink import MavCodec

    class AccountedMavCodec(MavCodec):
        def __init__(self, *args, **kwargs) -> None:
            super().__init__(*args, **kwargs)
            self.framed_bytes = 0

        def feed(self, data: bytes, t_us: int = 0) -> list:
            out = super().feed(data, t_us)
            self.framed_bytes += sum(len(m.get_msgbuf()) for m in out)
            return out
    return AccountedMavCodec


def mavlink_miscount(codec) -> str | None:
    """Every byte a MAVLink decoder (without a signing key) took is in a frame it returned,
    counted as garbage, or in its buffer waiting for the rest of a frame."""
    c = codec.counters
    lost = c.bytes_in - codec.framed_bytes - c.garbage_bytes - len(codec._buf)
    if lost:
        return (f"{lost} of {c.bytes_in} bytes neither framed ({codec.framed_bytes}), nor garbage "
                f"({c.garbage_bytes}), nor buffered ({len(codec._buf)})")
    return None


class _RadioDecoder:
    """The MAVLink stream decoder a robot runs on its radio port (no signing key)."""

    def __init__(self, codec_class: type | None = None) -> None:
        self.codec = (codec_class or accounted_mav_codec())(2)

    def feed(self, data: bytes, t_us: int) -> list:
        return self.codec.feed(data, t_us)

    def miscount(self) -> str | None:
        return mavlink_miscount(self.codec)


class _MaestroReplyHost:
    """A host polling a Maestro: before each read it asks the next question of its cycle
    (channel 0's position, the moving state, the error register) unless one is still
    unanswered; the fuzzed bytes are the board's answers, read one control tick apart. The
    check answers are asked for after a silence longer than the decoder's timeout: what brings
    a host back in step with a board whose answers were lost, damaged or doubled."""

    def __init__(self) -> None:
        from firmware_py.drivers.pwm.maestro import MaestroReplyDecoder
        self.decoder = MaestroReplyDecoder()
        self.counters = self.decoder.counters
        self.t = 0
        self.k = 0
        self.checking = False

    def feed(self, data: bytes, t_us: int) -> list:
        self.t += TICK_US
        if not self.checking and self.decoder.pending == 0:
            kind = self.k % 3
            self.k += 1
            if kind == 0:
                self.decoder.expect_position(0, self.t)
            elif kind == 1:
                self.decoder.expect_moving_state(self.t)
            else:
                self.decoder.expect_errors(self.t)
        return self.decoder.feed(data, self.t)

    def before_check(self) -> None:
        self.t += self.decoder.timeout_us + TICK_US
        self.decoder.expire(self.t)
        self.checking = True
        self.decoder.expect_position(0, self.t)
        self.decoder.expect_errors(self.t)


class _RobotPort:
    def __init__(self) -> None:
        self.inbox = b""
        self.connected = True
        self.url = "fuzz://radio"

    def read(self) -> bytes:
        data, self.inbox = self.inbox, b""
        return data

    def write(self, data: bytes) -> bool:
        return True

    def close(self) -> None:
        return None


class _RobotHarness:
    """The robot core (an armed follower) fed the bytes on its radio port, one control tick
    per read: receive and dispatch, the control tick, and telemetry every 10 ticks. The
    frames it "returns" are the leader states it took (its ``link.received`` moving); its
    radio decoder's counters must account for every byte (``miscount``).

    One robot serves a whole run (building one takes milliseconds): each input gets a fresh
    radio decoder (``fresh``), while the robot's state (parameters, leader predictor,
    supervisor) carries over, as on the road. ``codec_class`` replaces the radio decoder."""

    def __init__(self, codec_class: type | None = None) -> None:
        import tomllib
        from firmware_py.kernel.messages import VehicleState
        from firmware_py.onboard import config as config_mod
        from firmware_py.onboard.robot import Robot
        raw = tomllib.loads((ROOT / "deploy" / "robot.toml").read_text())
        raw["link"]["signing_key_file"] = ""
        raw["params"]["file"] = ""
        raw["robot"]["start_armed"] = True
        raw["controller"] = {"name": "offset_p", "follows_system_id": 1}   # the handling, not the law's cost
        self.codec_class = codec_class or accounted_mav_codec()
        self.port = _RobotPort()
        self.robot = Robot(config_mod.from_dict(raw).robot_spec(), {"radio": self.port}, None)
        self.robot.observe(VehicleState(0, 0.0, -4.0, 0.0, 5.0, 0.0, 0.0))
        self.t = 0

    def fresh(self) -> _RobotHarness:
        spec = self.robot.spec
        self.robot.session.decoders = {"radio": self.codec_class(spec.system_id, key=spec.signing_key)}
        self.port.inbox = b""
        return self

    def feed(self, data: bytes, t_us: int) -> list:
        before = self.robot.link.received
        self.port.inbox += data
        self.t += TICK_US
        self.robot.receive(self.t, WALL0_US + self.t)
        self.robot.control(self.t)
        if self.t % (10 * TICK_US) == 0:
            self.robot.report(self.t, WALL0_US + self.t)
        return [None] * (self.robot.link.received - before)

    def miscount(self) -> str | None:
        return mavlink_miscount(self.robot.session.decoders["radio"])


class _RecorderReader:
    """A segment's bytes through the recorder's reader: whole records after damage."""

    def __init__(self) -> None:
        self.buf = bytearray()

    def feed(self, data: bytes, t_us: int) -> list:
        from firmware_py.onboard.recorder.reader import ReadStats, parse_segment
        self.buf += data
        stats = ReadStats()
        return list(parse_segment(bytes(self.buf), "<fuzz>", stats))


def _registry(device: str) -> Callable[[], Any]:
    def make() -> Any:
        from firmware_py.drivers.registry import decoder
        return decoder(device)
    return make


def factory(name: str) -> Callable[[], Any]:
    """A maker of fresh decoders for one run of ``name`` (the robot's: one robot, a fresh
    radio decoder each time)."""
    if name == "robot":
        harness = _RobotHarness()
        return harness.fresh
    return {"mnav": _registry("mnav"), "maestro-commands": _registry("maestro"), "encoder": _registry("encoder"),
            "mnav-ss": _registry("mnav-ss"), "maestro-replies": _MaestroReplyHost, "radio": _RadioDecoder,
            "recorder": _RecorderReader}[name]


CORPORA: dict[str, Callable[[], tuple[list[bytes], Callable[[list], int]]]] = {
    "mnav": mnav_corpus,
    "encoder": evdev_corpus,
    "radio": radio_corpus,
    "robot": robot_corpus,
    "maestro-replies": maestro_replies_corpus,
    "maestro-commands": maestro_commands_corpus,
    "mnav-ss": mnav_ss_corpus,
    "recorder": recorder_corpus,
}
STRUCTURED = ("config", "scenario")
CODECS = tuple(CORPORA) + STRUCTURED
SIDES = {"mnav": "robot", "encoder": "robot", "radio": "robot", "robot": "robot", "config": "robot",
         "maestro-replies": "host", "maestro-commands": "hil", "mnav-ss": "hil", "scenario": "hil",
         "recorder": "tool"}
RECORD_STREAMS = {"encoder"}     # mutated in whole records (see mutate_records)
MAVLINK_STREAMS = ("radio", "robot")


# -- mutations ------------------------------------------------------------------------------


def mutate_records(rng: random.Random, frames: list[bytes], size: int = 24) -> bytes:
    """For a stream a character device delivers in whole records (evdev): damage the content,
    insert and drop whole records, never break the alignment the kernel guarantees."""
    records = [f[i:i + size] for f in (rng.choice(frames) for _ in range(rng.randint(1, 4)))
               for i in range(0, len(f), size)]
    for _ in range(rng.randint(1, 6)):
        op = rng.randrange(4)
        i = rng.randrange(len(records)) if records else 0
        if op == 0 and records:
            r = bytearray(records[i])
            r[rng.randrange(size)] ^= 1 << rng.randrange(8)
            records[i] = bytes(r)
        elif op == 1 and records:
            r = bytearray(records[i])
            r[rng.randrange(size)] = rng.randrange(256)
            records[i] = bytes(r)
        elif op == 2:
            records.insert(i, bytes(rng.randrange(256) for _ in range(size)))
        elif records:
            del records[i]
    return b"".join(records)


def mutate(rng: random.Random, frames: list[bytes]) -> bytes:
    data = bytearray(b"".join(rng.choice(frames) for _ in range(rng.randint(1, 4))))
    for _ in range(rng.randint(1, 6)):
        op = rng.randrange(7)
        if not data:
            data += bytes(rng.randrange(256) for _ in range(rng.randint(1, 8)))
            continue
        i = rng.randrange(len(data))
        if op == 0:
            data[i] ^= 1 << rng.randrange(8)
        elif op == 1:
            data[i] = rng.randrange(256)
        elif op == 2:
            data[i:i] = bytes(rng.randrange(256) for _ in range(rng.randint(1, 16)))
        elif op == 3:
            del data[i:i + rng.randint(1, 16)]
        elif op == 4:
            del data[i:]
        elif op == 5:
            j = rng.randrange(len(data))
            data[i:i] = data[j:j + rng.randint(1, 32)]
        else:
            data[i:i] = rng.choice(frames)[: rng.randint(1, 40)]
    return bytes(data)


# -- the byte fuzzer --------------------------------------------------------------------------


def _check(dec, tail: bytes, t_us: int) -> list:
    if hasattr(dec, "before_check"):
        dec.before_check()
    return dec.feed(tail, t_us)


def fuzz(name: str, frames: list[bytes], count_frames: Callable[[list], int], inputs: int, seed: int,
         max_ms: float, make: Callable[[], Any] | None = None, artifacts: Path = Path(".")) -> dict:
    """``inputs`` mutated streams through fresh decoders from ``make`` (default: ``factory(name)``);
    the counts of each failure (see the module docstring)."""
    make = make or factory(name)
    artifacts = Path(artifacts)
    rng = random.Random(seed)
    crashes = hangs = desync = miscounts = collisions = 0
    worst = 0.0
    t_start = time.perf_counter()
    tail = frames[0] + frames[-1]
    expected_tail = count_frames(_check(make(), tail, 0))

    def keep(kind: str, n: int, data: bytes, count: int) -> None:
        if count <= 3:
            artifacts.mkdir(parents=True, exist_ok=True)
            (artifacts / f"fuzz-{kind}-{name}-{n}.bin").write_bytes(data)

    for n in range(inputs):
        data = mutate_records(rng, frames) if name in RECORD_STREAMS else mutate(rng, frames)
        dec = make()
        t0 = time.perf_counter()
        try:
            pos = 0
            while pos < len(data):
                step = rng.randint(1, 64)        # arbitrary read sizes, records split anywhere
                dec.feed(data[pos:pos + step], pos)
                pos += step
            got = count_frames(_check(dec, tail, len(data)))
            lost = dec.miscount() if hasattr(dec, "miscount") else None
        except Exception:  # noqa: BLE001 - the point is to catch anything escaping
            crashes += 1
            keep("crash", n, data, crashes)
            if crashes <= 3:
                traceback.print_exc()
            continue
        elapsed = (time.perf_counter() - t0) * 1000.0
        if elapsed > max_ms:
            # a slow input is a hang only if it stays slow: re-time it (the machine may be busy)
            again = []
            for _ in range(3):
                dec2 = make()
                t1 = time.perf_counter()
                dec2.feed(data, 0)
                _check(dec2, tail, len(data))
                again.append((time.perf_counter() - t1) * 1000.0)
            elapsed = min(again)
            if elapsed > max_ms:
                hangs += 1
                keep("hang", n, data, hangs)
        worst = max(worst, elapsed)
        if lost is not None:
            miscounts += 1
            keep("miscount", n, data, miscounts)
            if miscounts <= 3:
                print(f"{name}: input {n}: {lost}", file=sys.stderr)
        if got < expected_tail:
            if name in MAVLINK_STREAMS and forged_frame(data + tail, frames):
                collisions += 1                  # a CRC-16 false accept, not a lost sync
                continue
            desync += 1
            keep("desync", n, data, desync)
    wall = time.perf_counter() - t_start
    out: dict[str, Any] = {"codec": name, "side": SIDES.get(name, "?"), "inputs": inputs, "crashes": crashes,
                           "hangs": hangs, "sync_failures": desync}
    if name in MAVLINK_STREAMS:
        out.update(miscounts=miscounts, crc_collisions=collisions)
    return {**out, "worst_ms": worst, "inputs_per_s": inputs / wall, "seed": seed}


def forged_frame(stream: bytes, frames: list[bytes]) -> bool:
    """Whether the MAVLink decoder takes from ``stream`` a frame with a valid CRC that is none
    of the corpus frames: damaged bytes spliced with the appended check frames whose 16-bit
    CRC matched by chance (about one candidate in 65536). Such a frame swallows the check
    frame it overlaps, so the tail comes out one short although the decoder is in sync; the
    robot's plausibility checks refuse its content (counted in ``link.rejected``), and a
    signing fleet refuses it for its missing signature."""
    from firmware_py.drivers.radio.mavlink import MavCodec
    known = set(frames)
    return any(bytes(m.get_msgbuf()) not in known for m in MavCodec(250).feed(stream, 0))


# -- the structured fuzzer --------------------------------------------------------------------


def _mutate_value(rng: random.Random, v):
    choices = [lambda: rng.choice([0, -1, 1, 2 ** 31, -2 ** 63, 10 ** 30]),
               lambda: rng.choice([0.0, -0.0, 1e-300, -1e9, 1e308, float("inf"), float("nan")]),
               lambda: rng.choice(["", "x", "serial://", "pty://?baud=x", "sim://", "\x00", "é" * 3]),
               lambda: rng.choice([True, False]), lambda: [], lambda: [1, "a", 2.5], lambda: {"k": 1},
               lambda: v * rng.choice([-1, 0, 2, 1e6]) if isinstance(v, (int, float)) and not isinstance(v, bool) else v]
    return rng.choice(choices)()


def mutate_table(rng: random.Random, raw: dict) -> dict:
    import copy
    out = copy.deepcopy(raw)
    paths = []

    def walk(d, prefix):
        for k, v in list(d.items()):
            paths.append((d, k))
            if isinstance(v, dict):
                walk(v, prefix + (k,))
            elif isinstance(v, list):
                for item in v:
                    if isinstance(item, dict):
                        walk(item, prefix + (k,))
    walk(out, ())
    for _ in range(rng.randint(1, 4)):
        d, k = rng.choice(paths)
        op = rng.randrange(4)
        if op == 0:
            d[k] = _mutate_value(rng, d.get(k))
        elif op == 1:
            d.pop(k, None)
        elif op == 2:
            d[rng.choice(["extra", k + "_", "Name", "gains", "faults"])] = _mutate_value(rng, 1)
        else:
            d[k] = rng.choice([{}, [], {"x": {"y": 1}}, [{}], None]) if rng.random() < 0.5 else d.get(k)
        if d.get(k, 0) is None:
            d.pop(k, None)
    return out


def fuzz_structured(name: str, inputs: int, seed: int, max_ms: float = 50.0, artifacts: Path = Path(".")) -> dict:
    import tomllib
    artifacts = Path(artifacts)
    if name == "config":
        from firmware_py.onboard import config as mod
        base = tomllib.loads((ROOT / "deploy" / "robot.toml").read_text())
        base["link"]["signing_key_file"] = ""
        ok_errors: tuple = (mod.ConfigError,)
        parse = mod.from_dict
    else:
        from firmware_py.hil import scenario as mod
        base = tomllib.loads((ROOT / "hil" / "scenarios" / "thesis-fullstack.toml").read_text())
        base["faults"] = [{"kind": "gps_loss", "start_s": 5.0, "duration_s": 2.0}]
        ok_errors = (mod.ScenarioError,)
        parse = mod.from_dict

    def attempt(raw: dict) -> tuple[bool, str | None]:
        """(accepted, what went wrong: None when accepted or refused properly)."""
        try:
            parse(raw, "fuzz.toml")
            return True, None
        except ok_errors as exc:
            return False, None if "fuzz.toml" in str(exc) else f"{name}: error without the file name: {exc}"

    rng = random.Random(seed)
    crashes = accepted = hangs = 0
    worst = 0.0
    t_start = time.perf_counter()
    for n in range(inputs):
        raw = mutate_table(rng, base)
        t0 = time.perf_counter()
        try:
            ok, problem = attempt(raw)
        except Exception:  # noqa: BLE001
            crashes += 1
            if crashes <= 3:
                traceback.print_exc()
                artifacts.mkdir(parents=True, exist_ok=True)
                (artifacts / f"fuzz-crash-{name}-{n}.txt").write_text(repr(raw))
            continue
        elapsed = (time.perf_counter() - t0) * 1000.0
        if elapsed > max_ms:
            again = []
            for _ in range(3):
                t1 = time.perf_counter()
                attempt(raw)
                again.append((time.perf_counter() - t1) * 1000.0)
            elapsed = min(again)
            hangs += elapsed > max_ms
        worst = max(worst, elapsed)
        accepted += ok
        if problem is not None:
            crashes += 1                         # an error that does not say where
            if crashes <= 3:
                print(problem, file=sys.stderr)
    wall = time.perf_counter() - t_start
    return {"codec": name, "side": SIDES[name], "inputs": inputs, "crashes": crashes, "hangs": hangs,
            "sync_failures": 0, "accepted": accepted, "worst_ms": worst, "inputs_per_s": inputs / wall, "seed": seed}


# -- running ----------------------------------------------------------------------------------


def run_codec(name: str, inputs: int, seed: int, max_ms: float, artifacts: Path = Path(".")) -> dict:
    if name in STRUCTURED:
        return fuzz_structured(name, inputs, seed, max_ms, artifacts)
    frames, counter = CORPORA[name]()
    return fuzz(name, frames, counter, inputs, seed, max_ms, artifacts=artifacts)


def failed(res: dict) -> bool:
    return bool(res["crashes"] or res["hangs"] or res["sync_failures"] or res.get("miscounts"))


COLUMNS = ("codec", "side", "inputs", "crashes", "hangs", "sync_failures", "miscounts", "crc_collisions",
           "accepted", "worst_ms", "inputs_per_s")


def row(res: dict) -> str:
    cells = []
    for k in COLUMNS:
        v = res.get(k, "-")
        cells.append(f"{v:.3g}" if isinstance(v, float) else str(v))
    return " | ".join(cells)


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--inputs", type=int, default=1_000_000)
    ap.add_argument("--structured-inputs", type=int, help="inputs for config and scenario, whose parsers are "
                    "some 20-50 times slower per input than the byte decoders (default: --inputs)")
    ap.add_argument("--codec", action="append", choices=CODECS)
    ap.add_argument("--seed", type=int, default=1)
    ap.add_argument("--max-ms", type=float, default=50.0)
    ap.add_argument("--json", type=Path, help="write the summary here (per codec: its row and its seed)")
    ap.add_argument("--artifacts", type=Path, default=Path("."), help="where failing inputs are written")
    args = ap.parse_args(argv)
    results = []
    print(" | ".join(COLUMNS), flush=True)
    for name in args.codec or CODECS:
        inputs = args.structured_inputs if name in STRUCTURED and args.structured_inputs else args.inputs
        res = run_codec(name, inputs, args.seed, args.max_ms, args.artifacts)
        results.append(res)
        print(row(res), flush=True)
        if args.json:                            # after every codec: a long run's rows survive an interrupt
            write_summary(args.json, results, args)
    return 1 if any(failed(r) for r in results) else 0


def write_summary(path: Path, results: list[dict], args: argparse.Namespace) -> None:
    summary = {"command": "tests/fuzz_codecs.py", "inputs": args.inputs, "structured_inputs": args.structured_inputs,
               "seed": args.seed, "max_ms": args.max_ms, "failed": any(failed(r) for r in results),
               "codecs": {r["codec"]: r for r in results}}
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_name(path.name + ".tmp")
    tmp.write_text(json.dumps(summary, indent=2) + "\n")
    tmp.replace(path)


if __name__ == "__main__":
    from firmware_py.kernel.process import limit_blas_threads
    limit_blas_threads()
    sys.exit(main())
