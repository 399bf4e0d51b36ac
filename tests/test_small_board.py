"""The small-board study's pieces that run anywhere: the shell that puts a robot's process in
its cgroups before it execs, and the ``launch`` option's refusals. (Making real cgroups needs
root and a cgroup mount: ``python -m firmware_py.hil.studies.small_board`` is run by hand.)"""

import subprocess
import sys

import pytest

from firmware_py.hil import scenario
from firmware_py.hil.run import sim
from firmware_py.hil.studies import small_board
from firmware_py.hil.studies.bench import REALTIME_SCENARIO


def test_the_launcher_writes_the_process_own_pid_into_every_group_then_becomes_the_command(tmp_path):
    groups = [tmp_path / "cpu", tmp_path / "memory"]
    for g in groups:
        g.mkdir()
    board = small_board.Board.__new__(small_board.Board)     # the groups without the kernel's files
    board.groups = groups
    out = subprocess.run([*board.launch(), sys.executable, "-c", "import os, sys; print(os.getpid(), sys.argv[1:])",
                          "a b", "--", "c"], capture_output=True, text=True, check=True).stdout.split(maxsplit=1)
    for g in groups:                      # exec kept the shell's PID: the robot's process is the one confined
        assert (g / "cgroup.procs").read_text().strip() == out[0]
    assert out[1].strip() == "['a b', '--', 'c']"      # its own arguments untouched, a later -- included


def test_launch_is_refused_where_no_robot_process_is_started_or_for_an_unknown_robot():
    sc = scenario.load(REALTIME_SCENARIO)
    with pytest.raises(ValueError, match="only in real time"):
        sim.run(sc, launch={"f1": ["true"]})
    with pytest.raises(ValueError, match="no robot f9"):
        sim.run(sc, realtime=True, launch={"f9": ["true"]})
