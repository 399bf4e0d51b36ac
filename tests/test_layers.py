"""The house's structure: one installed namespace, and the layers import-linter enforces."""

from __future__ import annotations

import subprocess
import sys
import tomllib
from pathlib import Path

import lint_imports

ROOT = Path(__file__).resolve().parents[1]


def test_every_package_folder_is_installed():
    tool = tomllib.loads((ROOT / "pyproject.toml").read_text())["tool"]["setuptools"]
    listed = set(tool["packages"])
    found = set()
    for package, folder in tool["package-dir"].items():
        for init in (ROOT / folder).rglob("__init__.py"):
            rel = init.parent.relative_to(ROOT / folder)
            name = ".".join((package, *rel.parts))
            if not any(name.startswith(p + ".") for p in tool["package-dir"] if p != package and p.startswith(package + ".")):
                found.add(name)
    assert found == listed, f"not listed: {sorted(found - listed)}; listed but absent: {sorted(listed - found)}"


def test_nothing_generic_at_the_top_of_site_packages(tmp_path):
    lint_imports.installed_layout(tmp_path)
    assert [p.name for p in tmp_path.iterdir()] == ["firmware_py"]


def test_layers_hold():
    run = subprocess.run([sys.executable, str(ROOT / "tests" / "lint_imports.py")], capture_output=True, text=True)
    assert run.returncode == 0, run.stdout[-3000:] + run.stderr[-2000:]
    assert "0 broken" in run.stdout


def test_layers_refuse_an_on_board_module_that_imports_the_simulator(tmp_path, monkeypatch):
    """The contracts can fail: an on-board module importing the HIL breaks them."""
    lint_imports.installed_layout(tmp_path)
    (tmp_path / "firmware_py" / "onboard" / "bad.py").write_text("import firmware_py.hil.run.sim\n")
    lint = Path(sys.executable).with_name("lint-imports")
    run = subprocess.run([str(lint), "--no-cache", str(ROOT / ".importlinter")], cwd=tmp_path,
                         env={"PYTHONPATH": str(tmp_path), "PATH": "/usr/bin:/bin"}, capture_output=True, text=True)
    assert run.returncode != 0 and "firmware_py.onboard.bad -> firmware_py.hil.run.sim" in run.stdout


def test_the_cli_names_the_extra_of_every_optional_package():
    """``cli.EXTRA_OF`` (a command that needs a package a robot's install leaves out names the
    extra to install) agrees with pyproject's extras, both ways."""
    import importlib.metadata as md
    import re

    from firmware_py.tools.cli import EXTRA_OF

    project = tomllib.loads((ROOT / "pyproject.toml").read_text())["project"]
    extra_of_dist = {}
    for extra in ("hil", "tools", "live", "mpc"):
        for req in project["optional-dependencies"][extra]:
            name = re.split(r"[<>=\[; ]", req, maxsplit=1)[0].lower().replace("_", "-")
            if name != "firmware-py":
                extra_of_dist.setdefault(name, extra)
    dists_of = md.packages_distributions()
    named = {}
    for module, extra in EXTRA_OF.items():
        for dist in dists_of[module]:
            named[dist.lower().replace("_", "-")] = extra
    assert {d: e for d, e in named.items() if d in extra_of_dist} == named, "a module of no extra"
    assert named == extra_of_dist
    robot = {re.split(r"[<>=\[; ]", r, maxsplit=1)[0] for r in project["dependencies"]}
    assert robot == {"numpy", "pyserial", "pymavlink", "mcap"}
