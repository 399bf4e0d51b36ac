"""``python -m firmware_py dump FILE --device ...``: one JSON object per frame, then counters."""

import json

import pytest

from firmware_py.tools.cli import main


def captures(tmp_path):
    from firmware_py.drivers.encoder.evdev import encode_events, step_events
    from firmware_py.drivers.mnav import codec
    from firmware_py.drivers.pwm import maestro, mnav_ss, ssc32
    gps = codec.GpsFields(1, 2, 3, -917713000, 379514000, 300000, 77)
    return {
        "mnav": (codec.encode_frame("N", tuple(range(14)), (32768,) * 8, 0, gps) * 3 + b"junk", "GpsFix", 3),
        "maestro": (maestro.encode_set_target(0, 6000) + b"\x01" + maestro.encode_get_position(3), "SetTarget", 2),
        "encoder": (encode_events(step_events(1_000_000, 1) + step_events(2_000_000, -1)), "WheelTicks", 4),
        "mnav-ss": (mnav_ss.encode_counts([32768] * 9) * 2, "SsPacket", 2),
        "ssc32": (ssc32.encode_group_move([ssc32.Ssc32Move(0, 1500), ssc32.Ssc32Move(1, 1600)], 20)
                  + ssc32.QUERY_MOVEMENT, "Ssc32GroupMove", 2),
        "ssc32-replies": (b".+x.", "MovementStatus", 3),
    }


@pytest.mark.parametrize("device", ["mnav", "maestro", "encoder", "mnav-ss", "ssc32", "ssc32-replies"])
def test_dump_prints_frames_and_counters(device, tmp_path, capsys):
    data, first_type, frames = captures(tmp_path)[device]
    path = tmp_path / f"{device}.bin"
    path.write_bytes(data)
    assert main(["dump", str(path), "--device", device, "--chunk", "7"]) == 0
    lines = [json.loads(line) for line in capsys.readouterr().out.splitlines()]
    assert any(rec["type"] == first_type for rec in lines)
    assert lines[-1]["type"] == "counters" and lines[-1]["frames"] == frames
    assert lines[-1]["bytes_in"] == len(data)


def test_dump_errors(tmp_path, capsys):
    assert main(["dump", str(tmp_path / "none.bin"), "--device", "mnav"]) == 2
    (tmp_path / "x.bin").write_bytes(b"x")
    assert main(["dump", str(tmp_path / "x.bin"), "--device", "gps"]) == 2
    assert "unknown device" in capsys.readouterr().err
