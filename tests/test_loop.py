"""The loop's task table and its statistics."""

import numpy as np
import pytest

from firmware_py.onboard.loop import Loop, Samples, Task, percentile


def test_samples_keep_the_newest_oldest_first():
    s = Samples(5)
    assert len(s) == 0 and s.last(3).size == 0
    for v in range(3):
        s.append(v)
    assert s.last(2).tolist() == [1, 2] and np.asarray(s).tolist() == [0, 1, 2] and s[-1] == 2
    for v in range(3, 12):
        s.append(v)
    assert len(s) == 5 and np.asarray(s).tolist() == [7, 8, 9, 10, 11]
    assert s.last(2).tolist() == [10, 11] and s.last(9).tolist() == [7, 8, 9, 10, 11] and s.last(0).size == 0


def test_run_times_are_measured_by_the_injected_clock_and_periods_missed_are_skipped():
    now = [0]
    ran = []

    def task(t_us):
        ran.append(t_us)
        now[0] += 2_500            # the task takes 2.5 us on the injected clock

    loop = Loop([Task("t", 100.0, 2.0, task)], cost_ns=lambda: now[0])
    for t_us in (0, 10_000, 40_000):
        loop.run_due(t_us)
    st = loop.stats["t"]
    assert ran == [0, 10_000, 40_000] and st.runs == 3
    assert np.asarray(st.run_us).tolist() == pytest.approx([2.5, 2.5, 2.5])
    assert st.overruns == 3                       # a 2 us budget
    assert st.skipped == 2 and np.asarray(st.late_us).tolist() == [0, 0, 20_000]


def test_the_hil_charges_its_in_process_devices_to_the_world():
    """A sim:// device's work (an emulator parsing a command) is the device's, not the robot's:
    the one-process HIL measures the runtimes by a clock that leaves it out."""
    import time
    from firmware_py.hil.run.fullstack import DevicesTime, TimedDevice

    class SlowDevice:
        connected = True

        def device_input(self, data):
            t_end = time.perf_counter_ns() + 2_000_000
            while time.perf_counter_ns() < t_end:
                pass

        def device_output(self):
            return b"x"

    spent = DevicesTime()
    device = TimedDevice(SlowDevice(), spent)
    r0 = spent.robot_ns()
    device.device_input(b"cmd")
    assert device.device_output() == b"x" and device.connected
    assert spent.ns >= 2_000_000 and spent.robot_ns() - r0 < 1_000_000


def test_percentile_is_numpys():
    rng = np.random.default_rng(3)
    for n in (1, 2, 7, 100, 6000):
        a = rng.normal(size=n)
        for q in (0, 1, 50, 99, 100):
            assert percentile(a, q) == pytest.approx(float(np.percentile(a, q)), rel=1e-12, abs=1e-12)
    assert percentile(np.empty(0), 50) is None
