"""CAN log files (candump ``.log``, ``.asc``, ``.blf``, ``.csv``) of :class:`Frame` objects, with python-can's
writers and ``LogReader``."""
from __future__ import annotations

import os
import pathlib
from typing import Iterator

import can

from base.errors import BusError
from hal.frames import Frame

LOG_FORMATS: dict[str, str] = {".log": "CanutilsLogWriter", ".asc": "ASCWriter", ".blf": "BLFWriter",
                               ".csv": "CSVWriter"}
"""File suffix -> python-can writer class (``.log`` is candump ``-L`` format, readable by ``cantools decode``)."""


def _to_message(frame: Frame, channel: str | None = None) -> can.Message:
    return can.Message(timestamp=frame.timestamp_s, arbitration_id=frame.arbitration_id,
                       is_extended_id=frame.is_extended_id, is_error_frame=frame.is_error_frame,
                       is_remote_frame=frame.is_remote_frame, dlc=frame.dlc, data=frame.data,
                       channel=frame.channel if channel is None else channel, check=False)


class FrameLogWriter:
    """Write :class:`Frame` objects to a CAN log file with python-can's writers.

    Parameters
    ----------
    path : str or os.PathLike
        Output file; its suffix picks the format (:data:`LOG_FORMATS`).
    channel : str, optional
        Channel name written for every frame (default: each frame's own, else ``can0``
        for the candump format, which needs one).

    Raises
    ------
    BusError
        Unsupported suffix, or the file cannot be created.
    """

    def __init__(self, path: str | os.PathLike[str], channel: str | None = None) -> None:
        ext = pathlib.Path(path).suffix.lower()
        if ext not in LOG_FORMATS:
            raise BusError(f"{path}: unsupported CAN log format {ext!r} (use {', '.join(LOG_FORMATS)})")
        try:
            self._writer = getattr(can, LOG_FORMATS[ext])(str(path))
        except OSError as exc:
            raise BusError(f"{path}: cannot create: {exc.strerror or exc}") from exc
        self._channel = channel
        self._default_channel = "can0" if ext == ".log" else None
        self.frames = 0

    def write(self, frame: Frame) -> None:
        """Append one frame (its ``timestamp_s`` is the log time, s)."""
        ch = self._channel or frame.channel or self._default_channel
        self._writer.on_message_received(_to_message(frame, ch))
        self.frames += 1

    def close(self) -> None:
        """Flush and close the file (idempotent)."""
        if self._writer is not None:
            self._writer.stop()
            self._writer = None

    def __enter__(self) -> "FrameLogWriter":
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()


def read_frame_log(path: str | os.PathLike[str]) -> Iterator[Frame]:
    """Iterate the frames of a CAN log file (any format python-can's ``LogReader`` reads).

    Yields
    ------
    Frame
        In file order, with the logged timestamps, s.

    Raises
    ------
    BusError
        The file is missing or not a CAN log.
    """
    try:
        reader = can.LogReader(str(path))
    except (OSError, ValueError, NotImplementedError) as exc:
        raise BusError(f"{path}: cannot read CAN log: {exc}") from exc
    with reader:
        for msg in reader:
            yield Frame(msg.arbitration_id, bytes(msg.data), msg.timestamp, msg.is_extended_id,
                        msg.is_error_frame, msg.is_remote_frame, msg.dlc, msg.channel)
