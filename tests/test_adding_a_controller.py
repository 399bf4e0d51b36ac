"""Adding a controller is one module and one registration (docs/controllers.md: "Adding a controller"):
a copy of the package in which ``controllers/`` holds the example module
(tests/data/example_p.py) and ``controllers/__init__.py`` lists it, and nothing else changed,
runs a full-stack scenario with a follower on it, lists its parameters and accepts it in a
robot's config."""

import json
import os
import subprocess
import sys
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
EXAMPLE = Path(__file__).parent / "data" / "example_p.py"


def package_with_example(tmp: Path) -> Path:
    """A folder for PYTHONPATH laying out the package as installed, every file this tree's but
    the controllers' registry, which lists the example too; the example module beside the others."""
    pkg = tmp / "shim" / "firmware_py"
    pkg.mkdir(parents=True)
    for entry in (ROOT / "firmware_py").iterdir():
        if entry.name != "__pycache__":
            (pkg / entry.name).symlink_to(entry)
    for name in ("drivers", "estimator", "hil"):
        (pkg / name).symlink_to(ROOT / name)
    controllers = pkg / "controllers"
    controllers.mkdir()
    for entry in (ROOT / "controllers").glob("*.py"):
        if entry.name != "__init__.py":
            (controllers / entry.name).symlink_to(entry)
    (controllers / "example_p.py").write_text(EXAMPLE.read_text())
    registry = (ROOT / "controllers" / "__init__.py").read_text()
    # the registration: import the module, add it to the tuple
    imports = "from firmware_py.controllers import backstepping_nn, leader, lyapunov_nn, mpc, offset_p, sdre, sdre_nn\n"
    listed = "_registry((backstepping_nn, sdre, sdre_nn, lyapunov_nn, offset_p, mpc))"
    assert imports in registry and listed in registry
    registry = registry.replace(imports, imports + "from firmware_py.controllers import example_p\n")
    registry = registry.replace(listed, listed.replace("mpc)", "mpc, example_p)"))
    (controllers / "__init__.py").write_text(registry)
    return tmp / "shim"


def test_a_new_controller_is_one_module_and_one_registration(tmp_path):
    env = {**os.environ, "PYTHONPATH": str(package_with_example(tmp_path)), "OPENBLAS_NUM_THREADS": "1"}
    scenario = (ROOT / "hil" / "scenarios" / "thesis-fullstack.toml").read_text()
    scenario = scenario.replace("duration_s = 120.0", "duration_s = 8.0")
    scenario = scenario.replace('controller = "backstepping_nn"', 'controller = "example_p"', 1)
    assert 'controller = "example_p"' in scenario
    (tmp_path / "example.toml").write_text(scenario)

    def firmware_py(*args):
        return subprocess.run([sys.executable, "-m", "firmware_py", *args], env=env, cwd=tmp_path,
                              capture_output=True, text=True, timeout=300)

    run = firmware_py("sim", str(tmp_path / "example.toml"), "--no-progress", "--result", str(tmp_path / "r.json"))
    assert run.returncode == 0, run.stderr
    assert any("| example_p |" in line for line in run.stdout.splitlines())
    follower = next(f for f in json.loads((tmp_path / "r.json").read_text())["followers"] if f["controller"] == "example_p")
    assert follower["separation_error_rms_last_quarter_m"] < 0.5  # it drives in formation (loosely: 8 s from its start error)
    params = firmware_py("params")
    assert params.returncode == 0 and "| `EXP_K_POS_PER_S` |" in params.stdout and "| `FOLL_CTRL` |" in params.stdout
    assert "5=example_p" in params.stdout or "example_p" in params.stdout
    # and without the registration the name is unknown: the test can fail
    plain = subprocess.run([sys.executable, "-m", "firmware_py", "sim", str(tmp_path / "example.toml")],
                           env={**os.environ, "OPENBLAS_NUM_THREADS": "1"}, cwd=tmp_path,
                           capture_output=True, text=True, timeout=300)
    assert plain.returncode == 2 and "'example_p'" in plain.stderr
