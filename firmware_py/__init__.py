"""firmware_py: the on-board formation-control runtime for car-like robots.

One installed namespace, in layers (each imports only the ones below it; CI checks it with
import-linter, see ``.importlinter``):

* ``firmware_py.kernel`` -- the shared vocabulary: typed messages, clocks, angles, strict
  TOML tables, atomic files, the thesis robot's constants;
* ``firmware_py.drivers``, ``firmware_py.estimator``, ``firmware_py.controllers`` -- device
  codecs and transports, the navigation filter, the formation laws;
* ``firmware_py.onboard`` -- the robot's runtime: loop, modes, robot core, its MAVLink link,
  configuration, recorder, the systemd service;
* ``firmware_py.hil`` -- the simulated world, the runners, replay, data, studies;
* ``firmware_py.tools`` -- the command line, the base station, the log tool.
"""

__version__ = "0.1.0"
ERROR_PREFIX = "firmware_py: error:"     # what every command line error begins with
