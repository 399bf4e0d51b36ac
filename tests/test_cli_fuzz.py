"""A fuzz of the command line's arguments: any mix of a verb's own options and of values that
are wrong in the ways users get them wrong (missing, a folder, binary, empty, garbage TOML, a
file that cannot be read, negative, NaN, empty) ends with an exit status and a message, never
a traceback. Verbs that start long jobs on valid input are fuzzed with invalid input only
(no shipped scenario, dataset or log is in the vocabulary); ``run`` and ``gcs`` wait for
devices and peers, ``faults`` and ``bench`` take no file (valid as typed, they run for minutes):
those are covered by their own tests."""

import argparse

import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from firmware_py.tools.cli import build_parser, main

VERBS = ("sim", "replay", "log", "import", "compare", "estimate", "dump", "params", "reference", "tune",
         "campaign")


def _options(verb: str) -> list[str]:
    sub = next(a for a in build_parser()._actions if isinstance(a, argparse._SubParsersAction))
    return [opt for action in sub.choices[verb]._actions for opt in action.option_strings
            if opt not in ("-h", "--help")]


@pytest.fixture(scope="module")
def values(tmp_path_factory):
    d = tmp_path_factory.mktemp("fuzz")
    (d / "folder").mkdir()
    (d / "binary.bin").write_bytes(bytes(range(256)) * 4)
    (d / "empty.toml").write_text("")
    (d / "garbage.toml").write_text("[[[ not toml = \n")
    (d / "wrong.toml").write_text('name = 3\nduration_s = "long"\n[plant]\nmass_kg = -1\n')
    return [str(d / "missing"), str(d / "folder"), str(d / "binary.bin"), str(d / "empty.toml"),
            str(d / "garbage.toml"), str(d / "wrong.toml"), "/proc/self/mem", "", "-1", "0", "nan", "1e999",
            "x=y", "=", "SDRE_ALPHA=", "DS9", "mnav", "csv", "tlog", "f1", "\u00e9\u00e8"], d


@settings(max_examples=150, deadline=None, suppress_health_check=[HealthCheck.function_scoped_fixture])
@given(data=st.data())
def test_no_argument_mix_ends_in_a_traceback(values, data, monkeypatch, capsys):
    vocabulary, cwd = values
    monkeypatch.chdir(cwd)
    verb = data.draw(st.sampled_from(VERBS))
    tokens = st.one_of(st.sampled_from(_options(verb)), st.sampled_from(vocabulary))
    argv = [verb] + data.draw(st.lists(tokens, max_size=6))
    try:
        status = main(argv)
    except SystemExit as exc:                 # argparse: usage errors (2) and --version/--help (0)
        status = exc.code
    assert status in (0, 1, 2, 3), argv
    err = capsys.readouterr().err
    assert "Traceback" not in err, (argv, err)
    if status == 2:
        assert "firmware_py: error:" in err, (argv, err)
