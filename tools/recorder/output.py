"""Where a recording goes: the MCAP file and what each file carries from its start.

Every file of a recording opens here (:func:`open_recording`), so a recorder
that starts a new part file (after a restart of the run) gets the same
metadata and scenario attachment in it; hand the new log to
:attr:`tools.recorder.recorder.Recorder.log`.
"""
from __future__ import annotations

import json
import os
import time
from dataclasses import dataclass, field
from typing import TYPE_CHECKING, Any, Mapping

from tools.mcaplog import AsyncMcapLog
from tools.recorder.tee import TeeLog

if TYPE_CHECKING:
    from base.config import Scenario

__all__ = ["RecordingInfo", "open_recording"]


@dataclass(frozen=True)
class RecordingInfo:
    """What a recording's files say about it.

    Attributes
    ----------
    fleet : str
        The fleet recorded.
    robots : mapping of int to str
        CAN node id -> robot id.
    scenario_path : str
        The scenario file given to ``dualbeacon record`` ("" for none).
    mode : str
        ``lockstep``, ``realtime`` or ``unknown``.
    scenario : Scenario or None
        The loaded scenario (with the run's overrides): its metadata and file go into each file.
    """

    fleet: str
    robots: Mapping[int, str] = field(default_factory=dict)
    scenario_path: str = ""
    mode: str = "unknown"
    scenario: "Scenario | None" = None


def open_recording(path: str | os.PathLike[str], info: RecordingInfo, live: Any = None) -> AsyncMcapLog | TeeLog:
    """Create one MCAP file of a recording, with its ``recording`` and ``scenario`` metadata.

    Parameters
    ----------
    path : str or os.PathLike
        The file to create (truncated if it exists).
    info : RecordingInfo
        What the file says about the recording.
    live : tools.foxglove.LiveView, optional
        Also serve every message live (the returned log is then a :class:`TeeLog`).

    Returns
    -------
    AsyncMcapLog or TeeLog
        The open log; the caller closes it.

    Raises
    ------
    LogError
        The file cannot be created.
    """
    log: AsyncMcapLog | TeeLog = AsyncMcapLog(path)
    if live is not None:
        log = TeeLog(log, live)
    log.metadata("recording", {"scenario": info.scenario_path, "fleet": info.fleet,
                               "robots": json.dumps(dict(info.robots)), "started_ns": str(time.time_ns()),
                               "tool": "dualbeacon record", "mode": info.mode})
    scen = info.scenario
    if scen is not None:
        from tools.runlog import scenario_metadata

        log.metadata("scenario", scenario_metadata(scen))  # lets `dualbeacon report` read the log alone
        if scen.source and scen.source != "<memory>":
            try:
                with open(scen.source, "rb") as f:
                    log.attachment("scenario.yaml", f.read(), "text/yaml")
            except OSError:
                pass  # the scenario metadata above still describes the run
    return log
