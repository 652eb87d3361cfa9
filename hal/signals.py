"""The logger's view of a frame: every DBC signal by name, decoded by cantools.

:func:`decode_signals` is what the recorder writes for each frame: cantools'
``Message.decode(data, decode_choices=False)`` (the DBC's signal order, ints for unscaled signals,
floats for scaled ones), for a frame that :func:`hal.codec.decode` accepts (id, flags, length, CRC,
``VAL_`` tables), so a frame the firmware would reject is rejected here with the same reason.
"""
from __future__ import annotations

from typing import Any

from hal.codec import decode_checked
from hal.dbc import DB, MessageInfo
from hal.frames import Frame

_DBC_MESSAGES = {m.name: m for m in DB.messages}


def decode_signals(frame: Frame) -> tuple[MessageInfo, dict[str, Any]]:
    """Check one frame as :func:`hal.codec.decode` does and return all of its DBC signals by name.

    Parameters
    ----------
    frame : Frame
        A received frame.

    Returns
    -------
    tuple of (MessageInfo, dict)
        The message and ``{signal name: physical value}`` as cantools decodes it
        (``crc`` and ``counter`` included for safety frames).

    Raises
    ------
    FrameRejected
        As :func:`hal.codec.decode`: id, flags, length, CRC, or a ``state`` outside the
        DBC's VAL_ table (``bad_value``).
    """
    info = decode_checked(frame)[1]
    return info, _DBC_MESSAGES[info.name].decode(frame.data, decode_choices=False)
