"""The recorder behind ``dualbeacon record`` (the command is :mod:`tools.record`).

- :mod:`~tools.recorder.recorder`: :class:`Recorder` turns what was received
  into MCAP messages, through one :class:`tools.mcaplog.AsyncMcapLog` whose
  queue is where all sources meet (the disk work is on its writer thread).
- :mod:`~tools.recorder.loss`: the "nothing lost" accounting.
- :mod:`~tools.recorder.can_tap`, :mod:`~tools.recorder.zenoh_tap`: the taps,
  each on a thread of its own, working in batches (a wake-up per message costs
  more CPU than the message); log times are receive times all the same.
- :mod:`~tools.recorder.fleet_view`, :mod:`~tools.recorder.viz_timer`: what the 3D view draws, and
  its clock.
- :mod:`~tools.recorder.tee`: a log that also serves Foxglove live.
- :mod:`~tools.recorder.output`: the file a recording goes to, and what each
  file starts with.
"""
from tools.recorder.can_tap import CanTap
from tools.recorder.loss import LossAccounting, lost_total, print_loss_summary
from tools.recorder.output import RecordingInfo, open_recording
from tools.recorder.recorder import Recorder
from tools.recorder.tee import TeeLog
from tools.recorder.viz_timer import VizTimer
from tools.recorder.zenoh_tap import RECORDER_TOKEN, ZenohTap

__all__ = ["CanTap", "LossAccounting", "Recorder", "RecordingInfo", "TeeLog", "VizTimer", "ZenohTap",
           "RECORDER_TOKEN", "lost_total", "open_recording", "print_loss_summary"]
