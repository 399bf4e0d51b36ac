"""Durability of the recorder under kill -9 (a script, not CI):

    python tests/durability.py [--kills 100] [--out out/durability.json]

Each round starts the robot process (``python -m firmware_py run``, the systemd unit's
command) on pseudo-terminal devices with the recorder flushing every 0.1 s, waits for its
READY, lets it run a random 0.2-2.0 s and kills it with SIGKILL. Then every segment of its log
is read: nothing may be corrupt (a torn tail is allowed and must be detected), and the newest
readable record must be no older than the flush interval (plus scheduling slack) before the
kill -- every record before the last flush is on disk. Both times are CLOCK_MONOTONIC.
"""

from __future__ import annotations

import argparse
import json
import os
import random
import signal
import socket
import subprocess
import sys
import tempfile
import time
import tomllib
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

import tomli_w  # noqa: E402

from firmware_py.drivers.transport import PtyTransport
from firmware_py.onboard.recorder.format import HEADER
from firmware_py.onboard.recorder.reader import ReadStats, read_log

FLUSH_S = 0.1
SLACK_S = 0.35          # the loop's own wake-up lateness on this machine, and the kill's


def one_round(work: Path, rng: random.Random) -> dict:
    ptys = {k: PtyTransport(f"pty://{k}") for k in ("mnav", "encoder", "pwm", "radio")}
    raw = tomllib.loads((ROOT / "deploy" / "robot.toml").read_text())
    raw["devices"].update({k: f"serial://{p.slave_path}?baud=115200" for k, p in ptys.items()})
    raw["link"]["signing_key_file"] = ""
    raw["loop"].update(realtime_priority=0, lock_memory=False)
    raw["recorder"].update(directory=str(work / "log"), flush_interval_s=FLUSH_S, fsync_interval_s=1.0)
    raw["params"]["file"] = str(work / "params.toml")
    cfg = work / "robot.toml"
    cfg.write_text(tomli_w.dumps(raw))
    sock_path = work / "notify"
    sock = socket.socket(socket.AF_UNIX, socket.SOCK_DGRAM)
    sock.bind(str(sock_path))
    sock.settimeout(60.0)
    proc = subprocess.Popen([sys.executable, "-m", "firmware_py", "run", "--config", str(cfg)], cwd=ROOT,
                            env={**os.environ, "NOTIFY_SOCKET": str(sock_path)},
                            stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
    try:
        while b"READY=1" not in sock.recv(4096):
            pass
        alive = rng.uniform(0.2, 2.0)
        end = time.monotonic() + alive
        while time.monotonic() < end:
            for p in ptys.values():
                p.read()                             # keep the ptys drained, as devices would
            time.sleep(0.01)
        killed_us = time.monotonic_ns() // 1000
        proc.send_signal(signal.SIGKILL)
        proc.wait()
    finally:
        if proc.poll() is None:
            proc.kill()
        sock.close()
        for p in ptys.values():
            p.close()
    stats = ReadStats()
    last_us, records, commands = None, 0, 0
    for rec in read_log(work / "log", "f1", stats):
        records += 1
        commands += rec.name == "DriveCommand"
        if rec.kind != HEADER:
            last_us = rec.t_us if last_us is None else max(last_us, rec.t_us)
    gap_s = None if last_us is None else (killed_us - last_us) * 1e-6
    ok = stats.corrupt_records == 0 and last_us is not None and gap_s <= FLUSH_S + SLACK_S
    return {"alive_s": alive, "records": records, "commands": commands, "corrupt": stats.corrupt_records,
            "torn_tail": stats.torn_tail, "skipped_bytes": stats.skipped_bytes, "newest_record_age_s": gap_s,
            "ok": ok}


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--kills", type=int, default=100)
    ap.add_argument("--seed", type=int, default=1)
    ap.add_argument("--out", default="out/durability.json")
    args = ap.parse_args()
    rng = random.Random(args.seed)
    rounds = []
    for i in range(args.kills):
        with tempfile.TemporaryDirectory(prefix="firmware-py-kill-") as tmp:
            r = one_round(Path(tmp), rng)
        rounds.append(r)
        print(f"{i + 1:3d}: alive {r['alive_s']:.2f} s, {r['records']} records, torn tail {r['torn_tail']}, "
              f"newest {r['newest_record_age_s']:.3f} s before the kill, {'ok' if r['ok'] else 'FAILED'}", flush=True)
    ok = sum(r["ok"] for r in rounds)
    summary = {"kills": len(rounds), "ok": ok, "torn_tails": sum(r["torn_tail"] for r in rounds),
               "corrupt_records": sum(r["corrupt"] for r in rounds),
               "newest_record_age_s_max": max(r["newest_record_age_s"] or 0.0 for r in rounds),
               "flush_interval_s": FLUSH_S, "rounds": rounds}
    Path(args.out).parent.mkdir(parents=True, exist_ok=True)
    Path(args.out).write_text(json.dumps(summary, indent=1) + "\n")
    print(f"{ok}/{len(rounds)} kills left readable logs; {summary['torn_tails']} torn tails detected; "
          f"{summary['corrupt_records']} corrupt records; newest record at most "
          f"{summary['newest_record_age_s_max']:.3f} s before the kill (flush interval {FLUSH_S} s)")
    return 0 if ok == len(rounds) else 1


if __name__ == "__main__":
    from firmware_py.kernel.process import limit_blas_threads
    limit_blas_threads()
    sys.exit(main())
