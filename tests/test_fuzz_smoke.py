"""A short run of ``tests/fuzz_codecs.py`` over every codec it knows, and its checks shown to
catch deliberately broken decoders (a crash, a hang, a lost sync, bytes the counters lost)."""

from __future__ import annotations

import importlib.util
import json
import time
from pathlib import Path

import pytest

_SPEC = importlib.util.spec_from_file_location("fuzz_codecs", Path(__file__).with_name("fuzz_codecs.py"))
fuzz_codecs = importlib.util.module_from_spec(_SPEC)
_SPEC.loader.exec_module(fuzz_codecs)

SEED = 7
# inputs per codec: a few hundred to a couple of thousand, the whole file in about 10 s
SMOKE_INPUTS = {"mnav": 2000, "encoder": 2000, "radio": 2000, "robot": 1000, "maestro-replies": 2000,
                "maestro-commands": 2000, "mnav-ss": 2000, "recorder": 2000, "config": 500, "scenario": 300}


def test_every_codec_has_a_side_and_a_smoke_size():
    assert set(fuzz_codecs.SIDES) == set(fuzz_codecs.CODECS) == set(SMOKE_INPUTS)
    assert fuzz_codecs.SIDES["maestro-replies"] == "host" and fuzz_codecs.SIDES["maestro-commands"] == "hil"
    from firmware_py.drivers.pwm.maestro import MaestroReplyDecoder
    assert isinstance(fuzz_codecs.factory("maestro-replies")().decoder, MaestroReplyDecoder)


@pytest.mark.parametrize("codec", fuzz_codecs.CODECS)
def test_a_smoke_run_finds_nothing_and_writes_its_summary(codec, tmp_path):
    n = SMOKE_INPUTS[codec]
    out = tmp_path / "out" / "fuzz.json"
    rc = fuzz_codecs.main(["--codec", codec, "--inputs", str(n), "--seed", str(SEED), "--json", str(out),
                           "--artifacts", str(tmp_path / "failing")])
    summary = json.loads(out.read_text())
    res = summary["codecs"][codec]
    assert res["inputs"] == n and res["seed"] == SEED and res["side"] == fuzz_codecs.SIDES[codec]
    assert (res["crashes"], res["hangs"], res["sync_failures"], res.get("miscounts", 0)) == (0, 0, 0, 0), res
    assert res["inputs_per_s"] > 0 and res["worst_ms"] >= 0
    assert rc == 0 and summary["failed"] is False
    assert not (tmp_path / "failing").exists()


# -- the checks fail on broken decoders -------------------------------------------------------

def _robot_run(codec_class, tmp_path, inputs=150, max_ms=50.0) -> dict:
    frames, count = fuzz_codecs.robot_corpus()
    harness = fuzz_codecs._RobotHarness(codec_class)
    return fuzz_codecs.fuzz("robot", frames, count, inputs, SEED, max_ms, make=harness.fresh, artifacts=tmp_path)


def test_a_robot_whose_decoder_raises_on_garbage_is_a_crash(tmp_path):
    base = fuzz_codecs.accounted_mav_codec()

    class Raising(base):
        def feed(self, data, t_us=0):
            out = super().feed(data, t_us)
            if self.counters.garbage_bytes:
                raise ValueError("garbage")
            return out
    res = _robot_run(Raising, tmp_path)
    assert res["crashes"] > 50 and list(tmp_path.glob("fuzz-crash-robot-*.bin"))
    assert fuzz_codecs.failed(res)


def test_a_robot_whose_decoder_hides_garbage_is_a_miscount(tmp_path):
    base = fuzz_codecs.accounted_mav_codec()

    class Hiding(base):
        def feed(self, data, t_us=0):
            out = super().feed(data, t_us)
            self.counters.garbage_bytes = 0
            return out
    res = _robot_run(Hiding, tmp_path)
    assert res["miscounts"] > 50 and res["crashes"] == res["sync_failures"] == 0
    ok = _robot_run(base, tmp_path)
    assert ok["miscounts"] == 0


def test_a_robot_whose_decoder_stays_lost_after_garbage_is_a_sync_failure(tmp_path):
    base = fuzz_codecs.accounted_mav_codec()

    class Lost(base):
        def feed(self, data, t_us=0):
            out = super().feed(data, t_us)
            return [] if self.counters.garbage_bytes else out
    res = _robot_run(Lost, tmp_path)
    assert res["sync_failures"] > 50 and res["crashes"] == res["miscounts"] == 0


def test_a_decoder_slow_in_its_input_length_is_a_hang(tmp_path):
    base = fuzz_codecs.accounted_mav_codec()

    class Slow(base):
        def feed(self, data, t_us=0):
            time.sleep(len(data) * 1e-4)         # 0.1 ms a byte: the two check frames alone take 14 ms
            return super().feed(data, t_us)
    res = _robot_run(Slow, tmp_path, inputs=5, max_ms=10.0)
    assert res["hangs"] == 5 and res["worst_ms"] > 10.0


def test_a_maestro_host_without_reply_timeouts_is_a_sync_failure(tmp_path):
    frames, count = fuzz_codecs.maestro_replies_corpus()

    def no_timeouts():
        host = fuzz_codecs._MaestroReplyHost()
        host.decoder.expire = lambda t_us: None    # stale questions are never dropped
        return host
    res = fuzz_codecs.fuzz("maestro-replies", frames, count, 300, SEED, 50.0, make=no_timeouts, artifacts=tmp_path)
    assert res["sync_failures"] > 10
    ok = fuzz_codecs.fuzz("maestro-replies", frames, count, 300, SEED, 50.0, artifacts=tmp_path)
    assert ok["sync_failures"] == 0


def test_a_config_parser_raising_a_bare_error_is_a_crash(tmp_path, monkeypatch):
    from firmware_py.onboard import config
    real = config.from_dict

    def broken(raw, source="<memory>"):
        if "'extra'" in repr(raw):               # a key the mutation added
            raise ValueError("bare")
        return real(raw, source)
    monkeypatch.setattr(config, "from_dict", broken)
    res = fuzz_codecs.fuzz_structured("config", 300, SEED, artifacts=tmp_path)
    assert res["crashes"] > 0
