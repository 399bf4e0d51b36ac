"""The base-station tool, ``python -m firmware_py gcs`` (its usage: ``session``).

* ``actions``: the command-line actions (--param, --mode, --arm, --disarm, --formation,
  --controller), parsed, and their MAVLink encodings; pure;
* ``fleet``: each robot's state from what it sends, the fleet table and its JSON; pure;
* ``session``: the I/O shell: the link, the signing timestamp, the actions' sends and
  retries, the tlog, the loop and ``main``.
"""

from firmware_py.tools.basestation.session import main

__all__ = ["main"]
