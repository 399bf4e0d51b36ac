"""Ordinary mistakes on the command line: each is one line naming the file (and table and key)
with exit status 2, never a traceback; and what a user may leave out or shorten."""

import os
import subprocess
import sys
from pathlib import Path

import pytest

from firmware_py.hil.data import datasets
from firmware_py.tools.cli import main

COMMA = datasets.DATA / "comma2k19-example"


def test_a_binary_file_as_a_scenario_names_the_file(tmp_path, capsys):
    binary = tmp_path / "robot.bin"
    binary.write_bytes(bytes(range(256)))
    assert main(["sim", str(binary)]) == 2
    assert f"{binary}: not a scenario file (not UTF-8 text" in capsys.readouterr().err


def test_an_unreadable_scenario_names_the_file(capsys):
    """A file that opens but cannot be read (even by root, as CI runs): its name and why."""
    assert main(["sim", "/proc/self/mem"]) == 2
    assert "/proc/self/mem: cannot read the scenario file: Input/output error" in capsys.readouterr().err


@pytest.mark.parametrize("argv, words", [
    (["estimate", str(COMMA), "--format", "f1tenth", "--result", "{tmp}/r.json"], [str(COMMA), "No such file"]),
    (["import", "f1tenth", "{tmp}/out", "--dataset", "DS9"], ["DS9", "No such file"]),
    (["import", "comma2k19", "{tmp}/out", "--path", "{tmp}/none"], ["none", "No such file"]),
    (["estimate", "{tmp}/none", "--format", "comma2k19", "--result", "{tmp}/r.json"], ["none"]),
])
def test_a_wrong_folder_names_it(tmp_path, capsys, argv, words):
    argv = [a.replace("{tmp}", str(tmp_path)) for a in argv]
    assert main(argv) == 2
    err = capsys.readouterr().err
    assert err.startswith("firmware_py: error: ") and err.count("\n") == 1, err
    for word in words:
        assert word.replace("{tmp}", str(tmp_path)) in err


def test_dump_chunk_must_be_positive(tmp_path, capsys):
    (tmp_path / "x.bin").write_bytes(b"x")
    with pytest.raises(SystemExit) as exc:
        main(["dump", str(tmp_path / "x.bin"), "--device", "mnav", "--chunk", "0"])
    assert exc.value.code == 2
    assert "--chunk: expected an integer >= 1, got 0" in capsys.readouterr().err


def test_dump_into_a_closed_pipe_is_quiet(tmp_path):
    """``dump ... | head -1``: the reader stops early; no BrokenPipeError reaches the user."""
    from firmware_py.drivers.mnav import codec
    gps = codec.GpsFields(1, 2, 3, -917713000, 379514000, 300000, 77)
    capture = tmp_path / "mnav.bin"
    capture.write_bytes(codec.encode_frame("N", tuple(range(14)), (32768,) * 8, 0, gps) * 20_000)   # > a pipe's 64 kB
    dump = subprocess.Popen([sys.executable, "-m", "firmware_py", "dump", str(capture), "--device", "mnav"], stdout=subprocess.PIPE, stderr=subprocess.PIPE)
    dump.stdout.readline()
    dump.stdout.close()                               # what head does after its line
    _, err = dump.communicate(timeout=120)
    assert dump.returncode == 0 and b"Traceback" not in err, err.decode()


def test_sim_without_an_output_prints_the_summary_and_takes_a_shipped_name(tmp_path, capsys, monkeypatch):
    monkeypatch.chdir(tmp_path)                       # no file of that name here: the shipped one
    assert main(["sim", "thesis-sec5", "--no-progress"]) == 0
    out = capsys.readouterr().out
    assert out.startswith("thesis-sec5: 120 s simulated") and "| f1 | backstepping_nn |" in out
    assert list(Path(tmp_path).iterdir()) == []       # nothing written
    assert main(["sim", "thesis-sec55"]) == 2
    assert "shipped: figure8," in capsys.readouterr().err


def test_a_follower_at_180_deg_is_drawn_about_its_setpoint():
    """The bearing panel: a follower behind its leader (180 deg) whose bearing crosses +-180."""
    import numpy as np
    from firmware_py.hil.run.plots import bearing_about
    crossing = np.radians([179.0, 179.9, -179.9, -179.0, 179.5])
    drawn = np.degrees(bearing_about(crossing, np.pi))
    assert np.max(np.abs(np.diff(drawn))) < 2.0 and np.allclose(drawn, [179.0, 179.9, 180.1, 181.0, 179.5])


def test_one_error_prefix_version_and_the_same_verbs_both_ways(capsys):
    from firmware_py import ERROR_PREFIX, __version__
    with pytest.raises(SystemExit) as exc:
        main(["sim"])                                          # argparse's own refusal
    assert exc.value.code == 2 and f"{ERROR_PREFIX} python -m firmware_py sim: " in capsys.readouterr().err
    assert main(["sim", "no-such-scenario"]) == 2
    assert capsys.readouterr().err.startswith(f"{ERROR_PREFIX} no-such-scenario: ")
    with pytest.raises(SystemExit) as exc:
        main(["--version"])
    assert exc.value.code == 0 and capsys.readouterr().out.strip() == f"firmware_py {__version__}"
    # the installed command and the module list the same verbs, the base station's among them
    script = Path(sys.executable).parent / "firmware-py"
    helps = [subprocess.run(cmd + ["--help"], capture_output=True, text=True, timeout=60, check=True).stdout
             for cmd in ([sys.executable, "-m", "firmware_py"], [str(script)])]
    verbs = [h.split("{", 1)[1].split("}", 1)[0].split(",") for h in helps]
    assert verbs[0] == verbs[1] and {"gcs", "sim", "run", "log", "params"} <= set(verbs[0])


def test_a_report_is_readable_by_the_group_as_the_umask_allows(tmp_path):
    """Result files are written crash-safely through a temporary file; they get the
    permissions an ordinary open would (0666 less the umask), not mkstemp's 0600."""
    from firmware_py.kernel.files import write_atomic
    old = os.umask(0o027)                           # the unit's UMask=
    try:
        write_atomic(tmp_path / "result.json", "{}\n")
    finally:
        os.umask(old)
    assert (tmp_path / "result.json").stat().st_mode & 0o777 == 0o640
    write_atomic(tmp_path / "other.json", "{}\n")
    assert (tmp_path / "other.json").stat().st_mode & 0o777 == 0o666 & ~old


def test_every_verbs_help_shows_an_example(capsys):
    from firmware_py.tools.cli import build_parser
    sub = next(a for a in build_parser()._actions if a.dest == "command")
    for verb, parser in sub.choices.items():
        if verb == "gcs":
            continue                                   # its own parser: python -m firmware_py gcs -h
        assert "python -m firmware_py " + verb in parser.format_help(), verb
        for action in parser._actions:                 # every argument says what it is
            assert action.help, (verb, action.option_strings or action.dest)
        assert "``" not in parser.format_help(), verb    # no reST markup in what users read
    assert "``" not in build_parser().format_help()


def _robot_toml(tmp_path, **tables) -> Path:
    import tomli_w
    raw = {"robot": {"name": "r1", "system_id": 2},
           "devices": {k: "sim://x" for k in ("mnav", "encoder", "pwm", "radio")},
           "params": {"file": ""}, "recorder": {"enabled": False}, **tables}
    path = tmp_path / "robot.toml"
    path.write_text(tomli_w.dumps(raw))
    return path


@pytest.mark.parametrize("argv, words", [
    (["run", "--config", "{cfg}", "--duration", "-1"], ["--duration", "above 0"]),
    (["run", "--config", "{cfg}", "--duration", "nan"], ["--duration", "above 0"]),
    (["run", "--config", "{cfg}", "--duration", "1", "--summary", "{tmp}/no/such/s.json"], ["--summary", "no such directory"]),
    (["commission", "--config", "{cfg}", "--radius", "40", "--speed", "3", "--duration", "0"], ["--duration", "above 0"]),
])
def test_a_run_refuses_what_it_cannot_do_before_it_starts(tmp_path, argv, words):
    """Exit 2 naming the option at once: a run that would do nothing, or whose summary could be
    written nowhere, does not run first."""
    cfg = _robot_toml(tmp_path)
    argv = [a.replace("{cfg}", str(cfg)).replace("{tmp}", str(tmp_path)) for a in argv]
    proc = subprocess.run([sys.executable, "-m", "firmware_py", *argv], capture_output=True, text=True, timeout=60)
    assert proc.returncode == 2 and all(w in proc.stderr for w in words) and "Traceback" not in proc.stderr, proc.stderr


def test_cpus_the_machine_does_not_have_are_refused_at_start(tmp_path):
    cfg = _robot_toml(tmp_path, loop={"cpus": [4096]})
    proc = subprocess.run([sys.executable, "-m", "firmware_py", "run", "--config", str(cfg), "--duration", "1"],
                          capture_output=True, text=True, timeout=60)
    assert proc.returncode == 2 and "[loop] cpus = [4096]: this machine has no CPU 4096" in proc.stderr, proc.stderr


@pytest.mark.parametrize("name", ["../evil", "a b", ".hidden", "x" * 65, "f1/f2"])
def test_a_name_that_is_no_file_name_is_refused_naming_the_key(tmp_path, capsys, name):
    import tomli_w
    path = tmp_path / "s.toml"
    path.write_text(tomli_w.dumps({"name": "x", "followers": [{"name": name}]}))
    assert main(["sim", str(path)]) == 2
    err = capsys.readouterr().err
    assert "[[followers]] #1 name" in err and "a name is" in err, err
    cfg = _robot_toml(tmp_path, robot={"name": name, "system_id": 2})
    proc = subprocess.run([sys.executable, "-m", "firmware_py", "run", "--config", str(cfg), "--duration", "1"],
                          capture_output=True, text=True, timeout=60)
    assert proc.returncode == 2 and "[robot] name" in proc.stderr, proc.stderr
