"""The docs' result tables are what their records say: every table is rendered again from the
record kept beside it (``docs/results/NAME.json``) and must be the file to the byte, so a hand
edit or a renderer changed without its tables fails; the quick, deterministic entries (the
one-process demo, the thesis scenarios) are re-run here and must give the kept records' tables;
every table the docs include is a generated one."""

import re
from pathlib import Path

import pytest

from firmware_py.hil.studies import results

ROOT = Path(__file__).resolve().parents[1]
DOCS = ROOT / "docs"


def _without_provenance(text: str) -> str:
    """A table less the commit and date it was produced at (a re-run is at another)."""
    return re.sub(r" Produced at commit `[^`]*` on [\d-]+\.", "", text)


@pytest.mark.parametrize("name", [e.name for e in results.ENTRIES])
def test_every_table_is_rendered_from_the_record_kept_beside_it(name):
    entry = results.BY_NAME[name]
    records = results.load_records()
    for needed in entry.uses or (name,):
        assert needed in records, f"docs/results/{needed}.json is missing: run `python -m firmware_py results {needed}`"
        assert records[needed].get("commit") and records[needed].get("date"), f"{needed}: no commit or date kept"
    shipped = (results.DOCS / f"{name}.md").read_text()
    assert results.render(entry, records) == shipped, (f"docs/results/{name}.md is not what its record renders: "
                                                       f"run `python -m firmware_py results {name} --render-only`")


def test_a_hand_edit_of_a_number_fails():
    """The check above catches an edited figure: one digit changed in a table."""
    entry = results.BY_NAME["fullstack"]
    shipped = (results.DOCS / "fullstack.md").read_text()
    edited = re.sub(r"(\d)(\.\d+ mm)", lambda m: str((int(m.group(1)) + 1) % 10) + m.group(2), shipped, count=1)
    assert edited != shipped and results.render(entry, results.load_records()) != edited


@pytest.mark.parametrize("name", [e.name for e in results.ENTRIES if e.quick])
def test_the_docs_quick_tables_are_the_current_codes(name, tmp_path):
    entry = results.BY_NAME[name]
    record = results.run_entry(entry, out=tmp_path, echo=lambda _: None)
    rendered = results.render(entry, {name: results.kept(record)})
    shipped = (results.DOCS / f"{name}.md").read_text()
    assert _without_provenance(rendered) == _without_provenance(shipped), (
        f"docs/results/{name}.md is not what the current code renders: run `python -m firmware_py results {name}`")


def test_every_table_the_docs_include_is_a_generated_entry():
    included = set()
    for page in DOCS.rglob("*.md"):
        included |= set(re.findall(r'--8<-- "results/([\w-]+)\.md"', page.read_text()))
    assert included, "the docs include no result table"
    assert included <= set(results.BY_NAME), f"not an entry: {sorted(included - set(results.BY_NAME))}"
    for path in results.DOCS.glob("*.md"):
        assert path.stem in results.BY_NAME, f"{path}: no entry renders it"
        text = path.read_text()
        assert text.startswith(results.MARK) or text.startswith("_Not rendered yet"), f"{path}: edited by hand"


def test_a_timed_table_says_the_machine_and_the_date():
    entry = results.BY_NAME["bench-replay"]
    record = {"name": entry.name, "commands": ["python -m firmware_py bench replay --json OUT.json"],
              "machine": "a CPU, 2 cores", "date": "2026-12-24",
              "data": {"bench": {"recorded_s": 60, "robots": {"f1": {
                  "controller": "sdre", "commands_identical": "3000/3000", "realtime_factor": 52.0,
                  "ratio_to_reading": 14.0}}}}}
    text = results.render(entry, {entry.name: record})
    assert "a CPU, 2 cores, 2026-12-24" in text and "| f1 | `sdre` | 3000/3000 | 52× | 14.0× |" in text


def test_an_unknown_entry_is_refused_by_name():
    with pytest.raises(ValueError, match="nope"):
        results.run(["nope"])


def test_the_mpc_comparison_names_the_laws_that_beat_it():
    from firmware_py.hil.studies import mpc_comparison

    def cell(column, sep, settle=3.0, torque=10.0, aborted=None):
        return {"scenario": "circle (thesis)", "name": "f1", "column": column, "formation": "thesis",
                "separation_error_rms_settled_m": sep, "converged": settle is not None, "settling_time_s": settle,
                "drive_torque_max_abs_n_m": torque, "aborted": aborted}
    seps = {"backstepping_nn": 0.002, "sdre": 0.0005, "sdre_nn": 0.004, "lyapunov_nn": 0.001, "mpc": 0.001}
    records = [cell(c, s, torque=5.0 if c == "backstepping_nn" else 30.0) for c, s in seps.items()]
    records.append({**cell("lyapunov_nn", 0.0), "name": "f2", "aborted": {"robot": "f2", "t_s": 1.0}})
    text = mpc_comparison.markdown({"truth": {"compare": {"records": records}}})
    accuracy = next(line for line in text.splitlines() if line.startswith("| accuracy, truth mode, design-model"))
    assert accuracy.endswith("| sdre |") and "**0.50 mm**" in accuracy     # f2 has no mpc cell: left out
    torque = next(line for line in text.splitlines() if line.startswith("| torque spent"))
    assert torque.endswith("| backstepping_nn |")
