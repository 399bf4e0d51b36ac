"""Every controller holds a follower behind and one ahead of the leader on a tight figure
eight through the virtual leader, with no error floor: the thesis's definition has one there."""

import tomllib
from pathlib import Path

import pytest

from firmware_py.controllers import CONTROLLER_NAMES
from firmware_py.hil import scenario
from firmware_py.hil.run import sim

SCENARIO = Path(__file__).resolve().parents[1] / "hil" / "scenarios" / "figure8-tight.toml"
THESIS_LAWS = [c for c in CONTROLLER_NAMES if c != "offset_p"]


def run(controller: str, formation: str, duration_s: float = 80.0) -> dict[str, dict]:
    """figure8-tight cut to ``duration_s`` (its last quarter holds a change of lobe, the
    curvature's jump from +1/30 to -1/30 per metre)."""
    raw = tomllib.loads(SCENARIO.read_text())
    raw["duration_s"] = duration_s
    for f in raw["followers"]:
        f["controller"], f["formation"] = controller, formation
    return {f["name"]: f for f in sim.run(scenario.from_dict(raw)).result["followers"]}


@pytest.mark.parametrize("controller", THESIS_LAWS)
def test_behind_and_ahead_without_an_error_floor(controller):
    """RMS over the last quarter, which holds a change of lobe: there the leader's curvature
    jumps and a follower 3 m before or behind it must turn by about 0.24 rad within the
    leader's steering lag (a transient of up to 1 deg for the laws without a steering-rate
    feed-forward); between the changes every law is within a millimetre."""
    for name, f in run(controller, "virtual_leader").items():
        assert f["nonfinite_commands"] == 0, (name, f)
        assert f["separation_error_rms_last_quarter_m"] < 0.01, (name, f)
        assert f["bearing_error_rms_last_quarter_deg"] < 0.15, (name, f)
        assert f["separation_error_max_last_quarter_m"] < 0.05, (name, f)


def test_the_thesis_definition_has_the_floor_there():
    for name, f in run("sdre", "thesis").items():
        assert f["separation_error_rms_last_quarter_m"] > 0.03, (name, f)
