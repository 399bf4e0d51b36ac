"""sim --live: the fleet served over the Foxglove WebSocket protocol, received by a client."""

from __future__ import annotations

import dataclasses
import json
import struct
import threading
import time

import pytest

from firmware_py.hil import scenario
from firmware_py.hil.run import sim
from firmware_py.hil.run.live import LiveView

websockets_sync = pytest.importorskip("websockets.sync.client")


def test_a_foxglove_client_receives_the_fleets_channels():
    sc = dataclasses.replace(scenario.load(scenario.resolve("thesis-fullstack")), duration_s=3.0)
    robots = ["leader", *(f.name for f in sc.followers)]
    live = LiveView(robots, [f.name for f in sc.followers], port=0, speed=0.0)
    try:
        with websockets_sync.connect(f"ws://127.0.0.1:{live.port}", subprotocols=["foxglove.sdk.v1"],
                                     open_timeout=10) as ws:
            channels = {}
            deadline = time.monotonic() + 10
            while len(channels) < 2 * len(robots) + len(sc.followers) and time.monotonic() < deadline:
                msg = json.loads(ws.recv(timeout=5))
                if msg.get("op") == "advertise":
                    channels.update({c["topic"]: c for c in msg["channels"]})
            expected = {*(f"/{n}/truth" for n in robots), *(f"/{n}/estimate" for n in robots),
                        *(f"/{f.name}/formation" for f in sc.followers)}
            assert set(channels) == expected
            assert channels["/f1/truth"]["schemaName"] == "foxglove.PoseInFrame"
            assert channels["/f1/formation"]["encoding"] == "json"
            subs = {i: topic for i, topic in enumerate(sorted(channels), start=1)}
            ws.send(json.dumps({"op": "subscribe", "subscriptions": [
                {"id": i, "channelId": channels[t]["id"]} for i, t in subs.items()]}))
            time.sleep(0.2)                        # the subscription reaches the server first
            runner = threading.Thread(target=sim.run, args=(sc,), kwargs={"live": live}, daemon=True)
            runner.start()
            got: dict[str, list[bytes]] = {}
            deadline = time.monotonic() + 60
            while time.monotonic() < deadline and not (len(got) == len(subs) and all(len(v) > 5 for v in got.values())):
                try:
                    frame = ws.recv(timeout=5)
                except TimeoutError:
                    break
                if isinstance(frame, bytes) and frame[0] == 0x01:     # message data
                    sub_id, _log_ns = struct.unpack_from("<IQ", frame, 1)
                    got.setdefault(subs[sub_id], []).append(frame[13:])
            runner.join(timeout=60)
    finally:
        live.close()
    assert set(got) == expected
    row = json.loads(got["/f1/formation"][-1])
    assert set(row) == {"separation_error_m", "bearing_error_deg", "tau_n_m", "steer_cmd_rad", "speed_mps"}
    assert abs(row["separation_error_m"]) < 1.0


def test_live_refuses_a_taken_port():
    first = LiveView(["leader"], [], port=0, speed=0.0)
    try:
        with pytest.raises(ValueError, match="cannot serve"):
            LiveView(["leader"], [], port=first.port, speed=0.0)
    finally:
        first.close()


def test_the_shipped_foxglove_layout_names_only_channels_that_exist(tmp_path):
    """docs/foxglove/firmware_py.json: every topic and field it shows is one the live view
    serves or the recorder writes (a recorded demo log, its truth logs included)."""
    from pathlib import Path
    from mcap.reader import make_reader
    from firmware_py.hil.run.live import FORMATION_SCHEMA
    layout = json.loads((Path(__file__).resolve().parents[1] / "docs/foxglove/firmware_py.json").read_text())
    sc = dataclasses.replace(scenario.load(scenario.resolve("thesis-fullstack")), duration_s=2.0)
    sim.run(sc, record_dir=tmp_path / "log")
    fields: dict[str, set[str]] = {}
    for path in (tmp_path / "log").glob("*.mcap"):
        with open(path, "rb") as f:
            reader = make_reader(f)
            for schema, channel, _ in reader.iter_messages():
                if schema is not None and channel.topic not in fields:
                    fields[channel.topic] = set(json.loads(schema.data).get("properties", {}))
    robots = ["leader", *(f.name for f in sc.followers)]
    for n in robots:
        fields[f"/{n}/truth"] = fields[f"/{n}/estimate"] = {"pose", "timestamp", "frame_id"}
    for f in sc.followers:
        fields[f"/{f.name}/formation"] = set(FORMATION_SCHEMA["properties"])
    named = 0
    for panel, config in layout["configById"].items():
        for topic in config.get("topics", {}):
            assert topic in fields, (panel, topic)
            named += 1
        for p in config.get("paths", []):
            topic, _, field = p["value"].rpartition(".")
            assert topic in fields and field in fields[topic], (panel, p["value"])
            named += 1
        if "topicToRender" in config:
            assert config["topicToRender"] in fields, (panel, config["topicToRender"])
    assert named > 20
