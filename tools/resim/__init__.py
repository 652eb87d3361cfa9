"""Re-simulate a log: run each car's firmware shell again on its logged sensor frames.

``dualbeacon replay LOG.mcap --resim`` (:func:`tools.replay.resim`) uses this package.

The firmware shell (:class:`firmware_py.shell.CarShell`) is not changed; it is given log-backed
implementations of its parameter types (:mod:`tools.resim.standins`): the HAL
(:class:`hal.car_io.FirmwareIO`, ``CarIO`` itself over a bus that hands out the logged raw frames,
minus the frames this car's firmware sent itself, as a real bus does not echo them) and the lockstep
beacon link (:class:`firmware_py.link_port.LockstepLink`, answered from the logged beacons and
references). It is driven by the firmware's own ``start_up`` and ``run_lockstep``, then
``stop_motors``, as ``dualbeacon firmware`` does (:mod:`tools.resim.run`).

- :mod:`tools.resim.log`: reading the log (I/O), telling lockstep from real time.
- :mod:`tools.resim.standins`: the log-backed bus, HAL and link.
- :mod:`tools.resim.compare`: setting the commands against the logged ones (pure).
- :mod:`tools.resim.report`: the results, as a table or JSON (pure).
- :mod:`tools.resim.tags`: the logged beacons' and references' tags, verified with the run's keys.
"""
from __future__ import annotations

from tools.resim.compare import CommandValue, Mismatch, compare_commands
from tools.resim.log import LoggedFrame, ResimLog, detect_lockstep, logged_commands, read_log
from tools.resim.report import ResimReport, RobotResult, format_report, report_json
from tools.resim.run import resim_log, resim_robot
from tools.resim.standins import LogBus, LogCarIO, LogLink
from tools.resim.tags import TagCheck, check_tags, keys_dir_of

__all__ = ["CommandValue", "LogBus", "LogCarIO", "LogLink", "LoggedFrame", "Mismatch", "ResimLog", "ResimReport",
           "RobotResult", "TagCheck", "check_tags", "compare_commands", "detect_lockstep", "format_report", "logged_commands", "keys_dir_of", "read_log",
           "report_json", "resim_log", "resim_robot"]
