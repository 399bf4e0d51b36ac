"""The recorder's cost per record of each kind (a script, not part of CI):

    python tests/bench_recorder.py [--records 200000]

Each kind is recorded ``--records`` times, 10 records a 20 ms tick with a ``poll`` after
each tick (so flushed every 10 records, as at 50 Hz), no periodic fsync, into a temporary
directory; prints microseconds per record, the flushes included.
"""

from __future__ import annotations

import argparse
import tempfile
import time

from firmware_py.kernel.messages import ImuSample, VehicleState
from firmware_py.onboard.recorder.writer import Recorder


def bench(n: int = 200_000) -> dict[str, float]:
    """Microseconds per record of each kind (records flushed every 10, as at 50 Hz)."""
    imu = ImuSample(1, *(0.1 * i + 1e-3 for i in range(14)))
    state = VehicleState(1, 12.345678, -3.21, 0.7, 4.99, 0.02, 0.01)
    raw = bytes(range(64))
    cases = {
        "raw_in 64 B": lambda r, t: r.raw_in(t, "mnav", raw),
        "event 3 fields": lambda r, t: r.event(t, "mode", old="auto", new="hold", reason=3),
        "topic VehicleState": lambda r, t: r.topic(t, state),
        "topic ImuSample": lambda r, t: r.topic(t, imu),
    }
    out = {}
    with tempfile.TemporaryDirectory() as d:
        for label, call in cases.items():
            with Recorder(d, "bench", flush_interval_s=0.02, fsync_interval_s=None) as rec:
                t0 = time.perf_counter()
                for i in range(n):                  # 10 records per 20 ms tick
                    t_us = i // 10 * 20_000
                    call(rec, t_us)
                    if i % 10 == 9:
                        rec.poll(t_us)
                out[label] = (time.perf_counter() - t0) / n * 1e6
    return out


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--records", type=int, default=200_000)
    args = parser.parse_args()
    for label, us in bench(args.records).items():
        print(f"{label:20s} {us:6.2f} us/record")


if __name__ == "__main__":
    main()
