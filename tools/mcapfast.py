"""``mcap.writer.Writer.add_message`` without most of its per-message cost, byte for byte the same file.

The mcap package's writer spends about 9 us of Python per message (a
``Message`` record object, eight small ``struct.pack`` + ``BytesIO`` writes
and a seek per record, the statistics and the chunk's message index), which
was most of the recorder's writer thread. :class:`FastAdd` does the same
bookkeeping on the writer's own objects with one ``struct.pack`` per message,
and writes each chunk's message indexes with one ``pack`` per channel.

It reaches into ``Writer``'s private state (mcap 1.x: the statistics, the
chunk builder and its record buffer), so :func:`fast_add` checks that state
first and returns None when it looks different (another mcap version, no
chunking); the caller then keeps using ``Writer.add_message``.
``tests/test_mcaplog.py`` proves that both paths write identical bytes.
"""
from __future__ import annotations

import io
import struct
from typing import Any, Callable

from mcap.opcode import Opcode
from mcap.records import MessageIndex
from mcap.writer import Writer

__all__ = ["FastAdd", "fast_add"]

# A Message record: opcode, record length, channel id, sequence, log time, publish time (then the data).
_MESSAGE_HEAD = struct.Struct("<BQHIQQ")
_MESSAGE_FIELDS = 2 + 4 + 8 + 8  # record length without the data, bytes


class _PackedMessageIndex(MessageIndex):
    """A ``MessageIndex`` that writes all of its (time, offset) pairs with one ``struct.pack``."""

    def write(self, stream: Any) -> None:
        recs = self.records
        stream.start_record(Opcode.MESSAGE_INDEX)
        stream.write(struct.pack(f"<HI{2 * len(recs)}Q", self.channel_id, 16 * len(recs),
                                 *[v for rec in recs for v in rec]))
        stream.finish_record()


class FastAdd:
    """Adds messages to a chunking :class:`mcap.writer.Writer` as ``add_message`` would.

    Parameters
    ----------
    writer : mcap.writer.Writer
        A started writer with chunking on (checked by :func:`fast_add`).

    Notes
    -----
    Not thread safe (neither is the writer). Use the instance for every
    message of the writer (mixing it with ``add_message`` is fine: both keep
    the same state).
    """

    def __init__(self, writer: Writer) -> None:
        self._stats = writer._Writer__statistics  # type: ignore[attr-defined]
        self._chunk = writer._Writer__chunk_builder  # type: ignore[attr-defined]
        self._chunk_size: int = writer._Writer__chunk_size  # type: ignore[attr-defined]
        self._maybe_finalize: Callable[[], None] = writer._Writer__maybe_finalize_chunk  # type: ignore[attr-defined]

    def add(self, channel_id: int, log_time: int, data: bytes, publish_time: int) -> None:
        """Add one message (sequence 0), as ``writer.add_message(channel_id, log_time, data, publish_time)``.

        Parameters
        ----------
        channel_id : int
            A registered channel.
        log_time, publish_time : int
            ns, 0 .. 2**64 - 1.
        data : bytes
            The encoded message.
        """
        st = self._stats
        if st.message_count == 0 or log_time < st.message_start_time:
            st.message_start_time = log_time
        if log_time > st.message_end_time:
            st.message_end_time = log_time
        st.channel_message_counts[channel_id] += 1
        st.message_count += 1
        cb = self._chunk
        if cb.num_messages == 0 or log_time < cb.message_start_time:
            cb.message_start_time = log_time
        if log_time > cb.message_end_time:
            cb.message_end_time = log_time
        index = cb.message_indices.get(channel_id)
        if index is None:
            index = cb.message_indices[channel_id] = _PackedMessageIndex(channel_id=channel_id, records=[])
        buf = cb.record_writer._buffer  # replaced by a new BytesIO after each chunk
        offset = buf.tell()
        index.records.append((log_time, offset))
        cb.num_messages += 1
        n = len(data)
        buf.write(_MESSAGE_HEAD.pack(Opcode.MESSAGE, _MESSAGE_FIELDS + n, channel_id, 0, log_time, publish_time))
        buf.write(data)
        if offset + 9 + _MESSAGE_FIELDS + n > self._chunk_size:
            self._maybe_finalize()


def fast_add(writer: Writer) -> FastAdd | None:
    """A :class:`FastAdd` for ``writer``, or None when its private state is not the one expected.

    Parameters
    ----------
    writer : mcap.writer.Writer
        A started writer.

    Returns
    -------
    FastAdd or None
        None for a writer without chunking or from an mcap version whose
        internals differ (then use ``writer.add_message``).
    """
    try:
        fa = FastAdd(writer)
        cb, st = fa._chunk, fa._stats
        ok = (cb is not None and isinstance(cb.record_writer._buffer, io.BytesIO)
              and isinstance(cb.message_indices, dict) and isinstance(cb.num_messages, int)
              and isinstance(st.message_count, int) and hasattr(st.channel_message_counts, "default_factory")
              and isinstance(fa._chunk_size, int) and callable(fa._maybe_finalize))
    except AttributeError:
        return None
    return fa if ok else None
