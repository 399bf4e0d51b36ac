"""The shipped parameter reference and defaults file are the code's: regenerated from
deploy/robot.toml they are byte for byte what is in the repository (rerun
``python -m firmware_py params --markdown docs/parameters.md --parm deploy/robot.parm``
after changing a parameter), and they hold every parameter the robot lists."""

import struct
from pathlib import Path

from firmware_py.tools import paramdoc
from firmware_py.tools.cli import main

ROOT = Path(__file__).resolve().parents[1]


def test_the_shipped_reference_and_parm_are_regenerated_from_the_code(tmp_path):
    assert main(["params", "--markdown", str(tmp_path / "p.md"), "--parm", str(tmp_path / "p.parm")]) == 0
    assert (tmp_path / "p.md").read_text() == (ROOT / "docs" / "parameters.md").read_text()
    assert (tmp_path / "p.parm").read_text() == (ROOT / "deploy" / "robot.parm").read_text()


def test_the_shipped_format_references_are_regenerated_from_the_code(tmp_path):
    from firmware_py.hil.scenario import TABLES as SCENARIO_TABLES
    from firmware_py.onboard.config import TABLES as CONFIG_TABLES
    assert main(["reference", "--out", str(tmp_path)]) == 0
    for name in ("robot-config.md", "scenario-format.md"):
        assert (tmp_path / name).read_text() == (ROOT / "docs" / name).read_text(), name
    # every table's every key is listed
    text = (ROOT / "docs" / "robot-config.md").read_text() + (ROOT / "docs" / "scenario-format.md").read_text()
    import dataclasses
    for cls in (*CONFIG_TABLES.values(), *SCENARIO_TABLES.values()):
        for f in dataclasses.fields(cls):
            if f.init:
                assert f"| `{f.name}` |" in text, (cls.__name__, f.name)


def test_every_parameter_is_in_both_at_its_default_as_the_robot_sends_it():
    registry = paramdoc.registry_of(paramdoc.DEFAULT_CONFIG)
    parm = [line.split(",") for line in (ROOT / "deploy" / "robot.parm").read_text().splitlines()
            if line and not line.startswith("#")]
    assert [name for name, _ in parm] == list(registry.names())          # PARAM_VALUE's order
    f32 = (lambda v: struct.unpack("<f", struct.pack("<f", v))[0])
    for name, value in parm:
        assert f32(float(value)) == f32(registry.get(name)), name
    reference = (ROOT / "docs" / "parameters.md").read_text()
    for name in registry.names():
        spec = registry.spec(name)
        assert f"| `{name}` |" in reference and spec.description in reference, name
