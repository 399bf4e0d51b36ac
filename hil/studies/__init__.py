"""Studies: scripts that run the HIL many times and report tables (not CI). What their
command lines share is here."""

from __future__ import annotations

import argparse
import json
from typing import Any


def parser(module: str, doc: str | None) -> argparse.ArgumentParser:
    """A study's argument parser: ``python -m firmware_py.hil.studies.NAME``, its docstring as help."""
    from firmware_py.kernel.process import limit_blas_threads
    limit_blas_threads()
    return argparse.ArgumentParser(prog=f"python -m {module}",
                                   description=doc, formatter_class=argparse.RawDescriptionHelpFormatter)


def finish(out: Any, json_path: str | None, text: str) -> int:
    """Write the study's record as JSON (if asked) and print its table; exit status 0."""
    if json_path:
        from firmware_py.kernel.files import write_atomic
        write_atomic(json_path, json.dumps(out, indent=2) + "\n")
    print(text)
    return 0
