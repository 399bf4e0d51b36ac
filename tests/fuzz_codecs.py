"""Mutation fuzzing of every parser that takes outside input (a script, not part of CI):

    python tests/fuzz_codecs.py [--inputs 1000000] [--codec mnav ...] [--seed 1]

Byte decoders: ``mnav``, ``maestro`` (PWM replies and commands), ``encoder`` (evdev),
``mnav-ss``, ``radio`` (the MAVLink 2 stream decoder), ``robot`` (the robot core's whole
MAVLink handling: frames in on its radio port, its dispatch -- leader states, parameters,
commands -- and a guarded command out, which must stay finite), ``recorder`` (a log segment's
reader). Structured inputs: ``config`` (a robot's TOML tables) and ``scenario`` (a scenario's),
mutated by changing values' types and magnitudes, deleting and adding keys; the parser must
accept the input or refuse it with its own error naming the key, never raise anything else.

Each input is a stream of valid frames mutated by random bit flips, byte replacements,
insertions, deletions, truncations, duplications and splices of random bytes, fed to a fresh
decoder in random pieces. The evdev stream has no framing and a character device only ever
delivers whole 24-byte records, so it is mutated in whole records (content damaged, records
inserted and dropped) and then read in arbitrary pieces. Checked for every input: no exception escapes ``feed``; no hang
(each input decodes within ``--max-ms``; a slow one is re-timed three times and is a hang
only if it stays slow, since the machine may be busy); and the decoder is back in sync: two valid frames
appended after the input both come out (the first may wait for the second).

Prints one line per codec: inputs, crashes, hangs, sync failures, worst time, inputs/s.
Exit code 1 on any failure; a crashing input is written to ``fuzz-crash-<codec>-<n>.bin``.
"""

from __future__ import annotations

import argparse
import random
import sys
import time
import traceback
from pathlib import Path
from typing import Callable

from firmware_py.drivers.registry import decoder


def mnav_corpus() -> tuple[list[bytes], Callable[[list], int]]:
    """Valid frames, and how many frames a decoded message list holds."""
    from firmware_py.drivers.mnav import codec
    from firmware_py.kernel.messages import RcInput
    imu = tuple(range(-7, 7))
    gps = codec.GpsFields(1, 2, 3, -917713000, 379514000, 300000, 77)
    ch = (32768,) * 8
    frames = [codec.encode_frame("S", imu, ch), codec.encode_frame("N", imu, ch, 1, gps),
              codec.encode_frame("I", imu, ch, 2, gps, (1, 2, 3)), codec.encode_frame("n", imu, ch, 0, gps)]
    return frames, lambda msgs: sum(isinstance(m, RcInput) for m in msgs)


def maestro_corpus() -> tuple[list[bytes], Callable[[list], int]]:
    from firmware_py.drivers.pwm import maestro as m
    frames = [m.encode_set_target(0, 6000), m.encode_set_target(5, 4000, device=12),
              m.encode_set_multiple_targets(0, (6000, 6100, 6200)), m.encode_set_speed(1, 140),
              m.encode_set_acceleration(1, 4, device=12), m.encode_get_position(3), m.encode_get_errors(),
              m.encode_get_moving_state(device=12), m.encode_go_home()]
    return frames, len


def evdev_corpus() -> tuple[list[bytes], Callable[[list], int]]:
    from firmware_py.drivers.encoder.evdev import encode_events, step_events
    frames = [encode_events(step_events(1_700_000_000_000_000 + 1000 * k, (-1) ** k)) for k in range(4)]
    return frames, len


def mnav_ss_corpus() -> tuple[list[bytes], Callable[[list], int]]:
    from firmware_py.drivers.pwm.mnav_ss import encode_counts
    frames = [encode_counts([32768] * 9), encode_counts([1, 65535, 32768, 1000, 2000, 3000, 4000, 5000, 6000])]
    return frames, len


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


class _RadioDecoder:
    def __init__(self) -> None:
        from firmware_py.drivers.radio.mavlink import MavCodec
        self.codec = MavCodec(2)

    def feed(self, data: bytes, t_us: int) -> list:
        return self.codec.feed(data, t_us)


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
    """The robot core (a follower) fed the bytes on its radio port: it must not raise, and
    its guarded command must stay finite; "frames" are the leader states it took."""

    def __init__(self) -> None:
        import tomllib as _toml
        from firmware_py.onboard import config as config_mod
        raw = _toml.loads((Path(__file__).resolve().parents[1] / "deploy" / "robot.toml").read_text())
        raw["link"]["signing_key_file"] = ""
        raw["params"]["file"] = ""
        raw["robot"]["start_armed"] = True
        raw["controller"] = {"name": "offset_p", "follows_system_id": 1}   # the handling, not the law's cost
        from firmware_py.onboard.robot import Robot
        self.port = _RobotPort()
        self.robot = Robot(config_mod.from_dict(raw).robot_spec(), {"radio": self.port}, None)
        from firmware_py.kernel.messages import VehicleState
        self.robot.observe(VehicleState(0, 0.0, -4.0, 0.0, 5.0, 0.0, 0.0))
        self.t = 0

    def feed(self, data: bytes, t_us: int) -> list:
        import math as _m
        before = self.robot.link.received
        self.port.inbox += data
        self.t += 20_000
        self.robot.receive(self.t, 1_767_225_600_000_000 + self.t)
        out = self.robot.control(self.t)
        tau, u = out.tau_drive_n_m, out.steer_cmd_rad
        if not (_m.isfinite(tau) and _m.isfinite(u)):
            raise AssertionError(f"non-finite command {tau}, {u}")
        if self.t % 200_000 == 0:
            self.robot.report(self.t, 1_767_225_600_000_000 + self.t)
        return [None] * (self.robot.link.received - before)


def robot_corpus() -> tuple[list[bytes], Callable[[list], int]]:
    frames = radio_frames()
    return [frames[0], frames[1], frames[3], frames[0]], len


class _RecorderReader:
    """A segment's bytes through the recorder's reader: whole records after damage."""

    def __init__(self) -> None:
        self.buf = bytearray()

    def feed(self, data: bytes, t_us: int) -> list:
        from firmware_py.onboard.recorder.reader import ReadStats, parse_segment
        self.buf += data
        stats = ReadStats()
        return list(parse_segment(bytes(self.buf), "<fuzz>", stats))


def recorder_frames() -> list[bytes]:
    from firmware_py.onboard.recorder.format import EVENT, RAW_IN, TOPIC, encode_record
    return [encode_record(RAW_IN, b"mnav", 1000, bytes(range(40))),
            encode_record(TOPIC, b"DriveCommand", 2000,
                          b'{"t_us":2000,"tau_drive_n_m":1.5,"steer_cmd_rad":0.1}'),
            encode_record(EVENT, b"event", 3000, b'{"severity":4,"text":"x"}')]


def recorder_corpus() -> tuple[list[bytes], Callable[[list], int]]:
    return recorder_frames(), len


ADAPTERS = {"radio": _RadioDecoder, "robot": _RobotHarness, "recorder": _RecorderReader}


_SHARED: dict[str, _RobotHarness] = {}


def make_decoder(name: str):
    if name == "robot":
        # one robot for the run (building one is 5 ms), with a fresh stream decoder per input:
        # its state (parameters, leader predictor, supervisor) carries over, as on the road
        from firmware_py.drivers.radio.mavlink import MavCodec
        if "robot" not in _SHARED:
            _SHARED["robot"] = _RobotHarness()
        harness = _SHARED["robot"]
        spec = harness.robot.spec
        harness.robot.session.decoders = {"radio": MavCodec(spec.system_id, key=spec.signing_key)}
        return harness
    return ADAPTERS[name]() if name in ADAPTERS else decoder(name)


CORPORA: dict[str, Callable[[], tuple[list[bytes], Callable[[list], int]]]] = {
    "mnav": mnav_corpus,
    "maestro": maestro_corpus,
    "encoder": evdev_corpus,
    "mnav-ss": mnav_ss_corpus,
    "radio": radio_corpus,
    "robot": robot_corpus,
    "recorder": recorder_corpus,
}
RECORD_STREAMS = {"encoder"}     # mutated in whole records (see mutate_records)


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


def fuzz(name: str, frames: list[bytes], count_frames: Callable[[list], int], inputs: int, seed: int,
         max_ms: float) -> dict:
    rng = random.Random(seed)
    crashes = hangs = desync = collisions = 0
    worst = 0.0
    t_start = time.perf_counter()
    tail = frames[0] + frames[-1]
    expected_tail = count_frames(make_decoder(name).feed(tail, 0))
    for n in range(inputs):
        data = mutate_records(rng, frames) if name in RECORD_STREAMS else mutate(rng, frames)
        dec = make_decoder(name)
        t0 = time.perf_counter()
        try:
            pos = 0
            while pos < len(data):
                step = rng.randint(1, 64)        # arbitrary read sizes, records split anywhere
                dec.feed(data[pos:pos + step], pos)
                pos += step
            got = count_frames(dec.feed(tail, len(data)))
        except Exception:  # noqa: BLE001 - the point is to catch anything escaping
            crashes += 1
            Path(f"fuzz-crash-{name}-{n}.bin").write_bytes(data)
            if crashes <= 3:
                traceback.print_exc()
            continue
        elapsed = (time.perf_counter() - t0) * 1000.0
        if elapsed > max_ms:
            # a slow input is a hang only if it stays slow: re-time it (the machine may be busy)
            again = []
            for _ in range(3):
                dec2 = make_decoder(name)
                t1 = time.perf_counter()
                dec2.feed(data, 0)
                dec2.feed(tail, len(data))
                again.append((time.perf_counter() - t1) * 1000.0)
            elapsed = min(again)
            if elapsed > max_ms:
                hangs += 1
                Path(f"fuzz-hang-{name}-{n}.bin").write_bytes(data)
        worst = max(worst, elapsed)
        if got < expected_tail:
            if name in MAVLINK_STREAMS and forged_frame(data + tail, frames):
                collisions += 1                  # a CRC-16 false accept, not a lost sync
                continue
            desync += 1
            if desync <= 3:
                Path(f"fuzz-desync-{name}-{n}.bin").write_bytes(data)
    wall = time.perf_counter() - t_start
    out = {"codec": name, "inputs": inputs, "crashes": crashes, "hangs": hangs, "sync_failures": desync}
    if name in MAVLINK_STREAMS:
        out["crc_collisions"] = collisions
    return {**out, "worst_ms": worst, "inputs_per_s": inputs / wall}


MAVLINK_STREAMS = ("radio", "robot")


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


def fuzz_structured(name: str, inputs: int, seed: int) -> dict:
    import tomllib as _toml
    root = Path(__file__).resolve().parents[1]
    if name == "config":
        from firmware_py.onboard import config as mod
        base = _toml.loads((root / "deploy" / "robot.toml").read_text())
        base["link"]["signing_key_file"] = ""
        ok_errors: tuple = (mod.ConfigError,)
        parse = mod.from_dict
    else:
        from firmware_py.hil import scenario as mod
        base = _toml.loads((root / "hil" / "scenarios" / "thesis-fullstack.toml").read_text())
        base["faults"] = [{"kind": "gps_loss", "start_s": 5.0, "duration_s": 2.0}]
        ok_errors = (mod.ScenarioError,)
        parse = mod.from_dict
    rng = random.Random(seed)
    crashes = accepted = 0
    t_start = time.perf_counter()
    for n in range(inputs):
        raw = mutate_table(rng, base)
        try:
            parse(raw, "fuzz.toml")
            accepted += 1
        except ok_errors as exc:
            if "fuzz.toml" not in str(exc):
                crashes += 1                     # an error that does not say where
                if crashes <= 3:
                    print(f"{name}: error without the file name: {exc}")
        except Exception:  # noqa: BLE001
            crashes += 1
            if crashes <= 3:
                traceback.print_exc()
                Path(f"fuzz-crash-{name}-{n}.txt").write_text(repr(raw))
    wall = time.perf_counter() - t_start
    return {"codec": name, "inputs": inputs, "crashes": crashes, "hangs": 0, "sync_failures": 0,
            "accepted": accepted, "inputs_per_s": inputs / wall}


STRUCTURED = ("config", "scenario")


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--inputs", type=int, default=1_000_000)
    ap.add_argument("--codec", action="append")
    ap.add_argument("--seed", type=int, default=1)
    ap.add_argument("--max-ms", type=float, default=50.0)
    args = ap.parse_args()
    failed = False
    for name in args.codec or list(CORPORA) + list(STRUCTURED):
        if name in STRUCTURED:
            res = fuzz_structured(name, args.inputs, args.seed)
        else:
            frames, counter = CORPORA[name]()
            res = fuzz(name, frames, counter, args.inputs, args.seed, args.max_ms)
        print(" ".join(f"{k}={v:.3g}" if isinstance(v, float) else f"{k}={v}" for k, v in res.items()), flush=True)
        failed |= bool(res["crashes"] or res["hangs"] or res["sync_failures"])
    return 1 if failed else 0


if __name__ == "__main__":
    from firmware_py.kernel.process import limit_blas_threads
    limit_blas_threads()
    sys.exit(main())
