"""The E2E receiver: each received frame decoded and checked, its rolling counter against the last one of its id."""
from __future__ import annotations

from base.errors import FrameRejected, ProtocolError
from hal.codec import REJECT_REASONS, decode_checked
from hal.frames import Frame, Message


class E2EReceiver:
    """Stateful end-to-end check of received frames, per arbitration id.

    A frame is accepted when it decodes (id, flags, length, CRC) and, for a
    safety frame, its counter is exactly one more (mod 16) than the last
    accepted or resynchronised counter of that arbitration id (the first frame
    from an id is accepted). Rejected frames are dropped and counted:

    * ``repeated_counter``: same counter as the last one (a stuck sender or a
      replayed frame); the state is not changed.
    * ``skipped_counter``: the counter jumped by more than ``max_delta`` (frames
      were lost); the frame is dropped and the receiver **resynchronises** on
      its counter, so the next in-sequence frame is accepted.

    :meth:`accept` never raises, for any frame contents.

    Parameters
    ----------
    max_delta : int
        Largest accepted counter step (AUTOSAR ``MaxDeltaCounter``); 1 means
        no frame may be lost.

    Attributes
    ----------
    counts : dict[str, int]
        Rejections by reason (every reason of :data:`hal.codec.REJECT_REASONS`, from 0).
    accepted : int
        Frames accepted.
    """

    def __init__(self, max_delta: int = 1) -> None:
        if not 1 <= max_delta <= 14:
            raise ProtocolError(f"max_delta must be 1..14, got {max_delta}")
        self.max_delta = max_delta
        self.counts: dict[str, int] = dict.fromkeys(REJECT_REASONS, 0)
        self.accepted = 0
        self._last: dict[int, int] = {}

    @property
    def rejected(self) -> int:
        """Total rejected frames."""
        return sum(self.counts.values())

    def reset(self, arbitration_id: int | None = None) -> None:
        """Forget the counter state of one id (or all): the next frame is accepted as a first one."""
        if arbitration_id is None:
            self._last.clear()
        else:
            self._last.pop(arbitration_id, None)

    def accept(self, frame: Frame) -> Message | None:
        """Check one frame.

        Parameters
        ----------
        frame : Frame
            A received frame.

        Returns
        -------
        Message or None
            The decoded message, or None when the frame was rejected (and counted).
        """
        try:
            msg, _, counter = decode_checked(frame)
        except FrameRejected as exc:
            self.counts[exc.reason] = self.counts.get(exc.reason, 0) + 1
            return None
        if counter >= 0:
            arb = frame.arbitration_id
            last = self._last.get(arb)
            if last is not None:
                delta = (counter - last) & 15
                if delta == 0:
                    self.counts["repeated_counter"] += 1
                    return None
                if delta > self.max_delta:
                    self._last[arb] = counter
                    self.counts["skipped_counter"] += 1
                    return None
            self._last[arb] = counter
        self.accepted += 1
        return msg
