"""Check the layers (``.importlinter``) on the package as it is installed.

The customer's top-level folders are installed as subpackages of ``firmware_py``
(``[tool.setuptools] package-dir`` in pyproject.toml); import-linter reads a package from
one folder, so this lays the sources out as site-packages would hold them (a copy in a
temporary folder) and runs ``lint-imports`` on that. Exit status: lint-imports's.

    python tests/lint_imports.py
"""

from __future__ import annotations

import os
import shutil
import subprocess
import sys
import tempfile
import tomllib
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]


def installed_layout(dest: Path) -> list[str]:
    """Copy every listed package's modules to where an install puts them; the package names."""
    tool = tomllib.loads((ROOT / "pyproject.toml").read_text())["tool"]["setuptools"]
    package_dir: dict[str, str] = tool["package-dir"]
    for package in tool["packages"]:
        # the nearest mapped parent decides the folder (setuptools' own rule)
        parts = package.split(".")
        for n in range(len(parts), 0, -1):
            mapped = ".".join(parts[:n])
            if mapped in package_dir:
                source = ROOT / package_dir[mapped] / Path(*parts[n:])
                break
        target = dest / Path(*parts)
        target.mkdir(parents=True, exist_ok=True)
        for module in source.glob("*.py"):
            shutil.copy2(module, target / module.name)
    return tool["packages"]


def main() -> int:
    with tempfile.TemporaryDirectory(prefix="firmware-py-layers-") as tmp:
        installed_layout(Path(tmp))
        env = {**os.environ, "PYTHONPATH": tmp}
        lint = Path(sys.executable).with_name("lint-imports")
        return subprocess.run([str(lint), "--no-cache", str(ROOT / ".importlinter")],
                              cwd=tmp, env=env).returncode


if __name__ == "__main__":
    sys.exit(main())
