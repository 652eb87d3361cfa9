"""The CAN bus the rest of the stack sees: :class:`CanBus` (frames in and out, health) and :func:`open_bus`.

:func:`open_bus` turns a :class:`hal.config.CanConfig` (the ``can:`` block of a scenario or of the
command line) into a :class:`CanBus` of the backend the table :data:`hal.backends.BACKENDS` names
for its interface. The shared logic (Frame <-> ``can.Message``, checks, counters, error-frame and
bus-off tracking, filters) lives here; a backend overrides :meth:`CanBus._open`, in the spirit of
python-can's ``BusABC`` (``_recv_internal``, ``_apply_filters``), and ``udp_multicast``, which reads
and writes its socket itself, also the I/O hooks ``_transmit``, ``_receive`` and ``_apply_filters``.

Semantics common to every backend
    * A bus never receives the frames it sent itself (``receive_own_messages=False``;
      for ``udp_multicast``, whose sockets do see their own datagrams, the
      adapter tags and drops them).
    * :meth:`CanBus.recv` returns error frames (``is_error_frame=True``) after
      counting them in :meth:`CanBus.health`; a bus-off error frame raises
      :class:`base.errors.BusOffError` instead. A send or receive failure of
      the interface raises :class:`base.errors.BusError` (``BusOffError`` when
      the interface is down). Nothing is swallowed.
    * Timestamps are the interface's receive timestamps, epoch seconds.

Backends (:mod:`hal.backends`, docs/can.md): ``socketcan`` (``vcan0``, ``can0``), ``udp_multicast``
(between processes, only inside a private network namespace), ``virtual`` (in one process), and any
other python-can interface name, passed through to ``can.Bus``.

The names this module had before the split (config, auto pick, error-frame constants, log files,
id groups) are re-exported at the end.
"""
from __future__ import annotations

import errno
import logging
import time
from collections.abc import Sequence
from dataclasses import dataclass
from typing import Any, ClassVar, Mapping

import can

from base.errors import BusError, BusOffError
from hal.backends import BACKENDS, DEFAULT_CHANNELS, UnsafeNetworkError, backend_class
from hal.config import CanConfig, resolve_auto
from hal.errorframes import read_error_frame
from hal.frames import MAX_ARBITRATION_ID, MAX_CLASSIC_DATA, Frame

log = logging.getLogger(__name__)


@dataclass(frozen=True)
class BusHealth:
    """A snapshot of a bus's health.

    Attributes
    ----------
    state : str
        ``active``, ``warning``, ``passive``, ``bus_off`` or ``closed``.
    error_frames : int
        Error frames received.
    tx_errors : int
        Sends that failed (the interface raised).
    rx_errors : int
        Receives that failed (the interface raised).
    rx_malformed : int
        Datagrams that were not CAN frames (``udp_multicast``: not python-can's msgpack layout),
        dropped. A receive never raises for one.
    bus_off : bool
        The controller reported bus-off and has not reported a restart.
    last_error : str or None
        Description of the last error seen.
    tx_frames, rx_frames : int
        Frames sent and received (error frames included in ``rx_frames``).
    tx_error_counter, rx_error_counter : int or None
        The controller's TEC/REC from the last error frame that carried them.
    """

    state: str
    error_frames: int
    tx_errors: int
    rx_errors: int
    bus_off: bool
    last_error: str | None
    tx_frames: int = 0
    rx_frames: int = 0
    tx_error_counter: int | None = None
    rx_error_counter: int | None = None
    rx_malformed: int = 0


class Dropped(Exception):
    """From a backend's :meth:`CanBus._receive`: a datagram that is no frame for this bus (its own, a CAN
    FD frame on a classic bus, or one that is no frame at all: then ``malformed`` says why)."""

    def __init__(self, malformed: str | None = None) -> None:
        super().__init__(malformed or "not for this bus")
        self.malformed = malformed


_SKIPPED = Frame(0, b"")  # recv's marker for "received something, not a frame to return"


@dataclass(frozen=True, slots=True)
class PreparedFrame:
    """A frame checked and encoded by :meth:`CanBus.prepare`, for :meth:`CanBus.send_prepared` of the same bus.

    Attributes
    ----------
    frame : Frame
        The frame as given.
    wire : object
        The backend's encoding of it (the frame itself where the backend does not encode ahead).
    """

    frame: Frame
    wire: Any


class CanBus:
    """A CAN bus carrying :class:`Frame` objects; base of every backend.

    Open with :func:`open_bus`. Subclasses override :meth:`_open`, and where the backend does its
    own I/O :meth:`_transmit`, :meth:`_encode_tx` with :meth:`_transmit_encoded`, :meth:`_receive`
    and :meth:`_apply_filters`.

    Attributes
    ----------
    interface : str
        The python-can interface name.
    channel : str
        The channel it is open on.
    reason : str
        Why this interface was chosen (``configured`` or the auto-pick reason).
    """

    interface: ClassVar[str] = ""
    # True when the python-can backend copies (virtual) or serialises (socketcan, udp_multicast) a
    # message inside send(), so one can.Message object can be reused for every data frame.
    _reuse_tx_message: ClassVar[bool] = False
    # True when python-can's set_filters reaches the OS (socketcan: CAN_RAW_FILTER); else recv filters.
    _kernel_filters: ClassVar[bool] = False

    def __init__(self, cfg: CanConfig, channel: str, reason: str = "configured") -> None:
        self.config = cfg
        self.channel = channel
        self.reason = reason
        self._closed = False
        self._tx_frames = 0
        self._rx_frames = 0
        self._tx_errors = 0
        self._rx_errors = 0
        self._rx_malformed = 0
        self._error_frames = 0
        self._bus_off = False
        self._state = "active"
        self._last_error: str | None = None
        self._tec: int | None = None
        self._rec: int | None = None
        self._tx_channel: str | None = None
        self._soft_filters: tuple[tuple[int, int], ...] = ()
        self._os_filtered = False
        self._tx_msg: can.Message | None = None
        try:
            self._bus: can.BusABC = self._open(cfg, channel)
        except BusError:
            raise
        except (can.CanError, OSError, ValueError, ImportError, NotImplementedError, TypeError) as exc:
            raise BusError(f"cannot open CAN interface {self.name!r} on channel {channel!r}: {exc}") from exc
        if self._reuse_tx_message:
            self._tx_msg = can.Message(is_extended_id=False, channel=self._tx_channel)

    @property
    def name(self) -> str:
        return self.interface or self.config.interface

    # -- the hooks ----------------------------------------------------------
    def _open(self, cfg: CanConfig, channel: str) -> can.BusABC:
        """Open and return the python-can bus. Override in a backend."""
        raise NotImplementedError

    def _transmit(self, frame: Frame) -> None:
        """Hand one frame to the interface. Override where the backend writes frames itself."""
        self._bus.send(self._message(frame))

    def _encode_tx(self, frame: Frame) -> Any:
        """What :meth:`_transmit_encoded` sends for ``frame``: the frame itself unless a backend encodes
        ahead (override both together)."""
        return frame

    def _transmit_encoded(self, wire: Any) -> None:
        """Send what :meth:`_encode_tx` made."""
        self._transmit(wire)

    def _receive(self, timeout_s: float | None) -> Frame | None:
        """One frame from the interface, None at the timeout. Override where the backend reads itself.

        Raises :class:`Dropped` for something received that is no frame for this bus (the caller
        counts it when malformed and goes on); any other ``can.CanError``, ``OSError`` or
        ``ValueError`` is a failed interface.
        """
        msg = self._bus.recv(timeout_s)
        if msg is None:
            return None
        return Frame(msg.arbitration_id, bytes(msg.data), msg.timestamp, msg.is_extended_id, msg.is_error_frame,
                     msg.is_remote_frame, msg.dlc, self.channel)

    def _message(self, frame: Frame) -> can.Message:
        """The ``can.Message`` to send for ``frame`` (one reused object for data frames where allowed)."""
        if frame.dlc is None and not (frame.is_extended_id or frame.is_error_frame or frame.is_remote_frame):
            msg = self._tx_msg
            if msg is None:
                return can.Message(arbitration_id=frame.arbitration_id, data=frame.data, is_extended_id=False,
                                   channel=self._tx_channel)
            data = frame.data   # the backend copies or serialises the message in send(): reuse one object
            msg.arbitration_id = frame.arbitration_id
            msg.data = data
            msg.dlc = len(data)
            return msg
        return can.Message(arbitration_id=frame.arbitration_id, data=frame.data,
                           is_extended_id=frame.is_extended_id, is_error_frame=frame.is_error_frame,
                           is_remote_frame=frame.is_remote_frame, dlc=frame.dlc, channel=self._tx_channel)

    def _apply_filters(self, pairs: tuple[tuple[int, int], ...]) -> bool:
        """Give the filters to the interface; True when the OS applies them, False to filter in :meth:`recv`.

        ``pairs`` are ``(can_id & can_mask, can_mask)`` for standard ids; empty receives everything.
        Where the OS does not filter, python-can's own filters stay off: its ``BusABC.recv(timeout=0)``
        returns None at the first frame that fails a filter, even with more frames queued.
        """
        if not pairs or not self._kernel_filters:
            self._bus.set_filters(None)
            return False
        spec = [{"can_id": i, "can_mask": m, "extended": False} for i, m in pairs]
        spec.append({"can_id": 0, "can_mask": 0, "extended": True})
        self._bus.set_filters(spec)
        return True

    # -- I/O ------------------------------------------------------------------
    def send(self, frame: Frame) -> None:
        """Send one frame.

        Not thread-safe: use one sending thread per bus (data frames share one reused
        ``can.Message`` on the virtual, socketcan and udp_multicast backends).

        Parameters
        ----------
        frame : Frame
            The frame (its ``timestamp_s`` and ``channel`` are ignored).

        Raises
        ------
        BusOffError
            The interface is down (bus-off without restart, or link down).
        BusError
            The bus is closed, the frame is no classic CAN frame (an id beyond 11 or 29 bits, more
            than 8 data bytes), or the interface refused it.
        """
        self._check_frame(frame)
        try:
            self._transmit(frame)
        except (can.CanError, OSError, ValueError) as exc:
            raise self._tx_error(exc) from exc
        self._tx_frames += 1

    def prepare(self, frame: Frame) -> PreparedFrame:
        """Check and encode one frame now, to send it later with :meth:`send_prepared`.

        A real-time loop encodes its command as soon as it is computed and only sends at its deadline:
        the send is then the system call alone (on ``udp_multicast``, the datagram is built here).

        Raises
        ------
        BusError
            As :meth:`send`: the frame is no classic CAN frame.
        """
        self._check_frame(frame)
        return PreparedFrame(frame, self._encode_tx(frame))

    def send_prepared(self, prepared: PreparedFrame) -> None:
        """Send a frame from :meth:`prepare` (of this bus). Raises as :meth:`send`."""
        self._check_open()
        try:
            self._transmit_encoded(prepared.wire)
        except (can.CanError, OSError, ValueError) as exc:
            raise self._tx_error(exc) from exc
        self._tx_frames += 1

    def _check_open(self) -> None:
        if self._closed:
            raise BusError(f"CAN bus {self.name}:{self.channel} is closed")

    def _check_frame(self, frame: Frame) -> None:
        self._check_open()
        arb, n = frame.arbitration_id, len(frame.data)
        if not 0 <= arb <= MAX_ARBITRATION_ID[frame.is_extended_id] or n > MAX_CLASSIC_DATA:
            raise BusError(f"CAN {self.name}:{self.channel}: not a classic CAN frame: id 0x{arb:x} "
                           f"({'29' if frame.is_extended_id else '11'}-bit), {n} data bytes")

    def _tx_error(self, exc: Exception) -> BusError:
        """Count a failed send; the error to raise for it (BusOffError when the interface is down)."""
        self._tx_errors += 1
        self._last_error = f"send: {exc}"
        err = getattr(exc, "error_code", None) or getattr(exc, "errno", None)
        if err == errno.ENETDOWN:
            self._bus_off = True
            self._state = "bus_off"
            return BusOffError(f"CAN {self.name}:{self.channel} is down: {exc}")
        return BusError(f"CAN {self.name}:{self.channel} send failed: {exc}")

    def recv(self, timeout_s: float | None = 0.0) -> Frame | None:
        """Receive one frame.

        Parameters
        ----------
        timeout_s : float or None
            Longest wait, s; 0 polls, None waits forever.

        Returns
        -------
        Frame or None
            The next frame (possibly an error frame), or None at the timeout.

        Raises
        ------
        BusOffError
            A bus-off error frame arrived (health then shows ``bus_off``).
        BusError
            The bus is closed, or the interface failed.
        """
        self._check_open()
        deadline = None  # for the retries after a skipped frame or datagram
        if timeout_s is not None and timeout_s > 0:
            deadline = time.monotonic() + timeout_s
        while True:
            try:
                frame = self._receive(timeout_s)
            except Dropped as drop:
                if drop.malformed is not None:  # a datagram that is no frame: count it, drop it, go on
                    self._rx_malformed += 1
                    self._last_error = f"recv: dropped a malformed datagram ({drop.malformed:.120})"
                frame = _SKIPPED
            except (can.CanError, OSError, ValueError) as exc:
                self._rx_errors += 1
                self._last_error = f"recv: {exc}"
                raise BusError(f"CAN {self.name}:{self.channel} receive failed: {exc}") from exc
            if frame is None:
                return None
            if frame is _SKIPPED or (self._soft_filters and self._filtered_out(frame)):
                if deadline is not None:
                    timeout_s = max(0.0, deadline - time.monotonic())
                continue
            self._rx_frames += 1
            if frame.is_error_frame:
                self._on_error_frame(frame)
            return frame

    def _on_error_frame(self, frame: Frame) -> None:
        report = read_error_frame(frame.arbitration_id, frame.data)
        self._error_frames += 1
        self._last_error = report.text
        if report.counters is not None:
            self._tec, self._rec = report.counters
        if report.state is not None:
            self._state = report.state
        if report.bus_off is not None:
            self._bus_off = report.bus_off
        if report.bus_off:
            raise BusOffError(f"CAN {self.name}:{self.channel} went bus-off ({self._last_error})")

    def set_filters(self, filters: Sequence[tuple[int, int]] | None) -> None:
        """Receive only the standard-id frames matching one ``(can_id, can_mask)`` pair.

        On ``socketcan`` the kernel applies them (``CAN_RAW_FILTER``), and on ``udp_multicast``
        the kernel's group memberships do (one group per id): frames of other cars never wake this
        process. Other backends filter in :meth:`recv`. Extended-id frames (none are in the
        protocol: counted as foreign by the receivers) and error frames always pass, so bus
        errors still reach :meth:`health`.

        Parameters
        ----------
        filters : sequence of (int, int) or None
            ``(can_id, can_mask)``: a frame passes when ``id & can_mask == can_id & can_mask``.
            None (or empty) receives everything again.
        """
        pairs = tuple((int(i) & int(m), int(m)) for i, m in filters or ())
        self._soft_filters = ()
        self._os_filtered = self._apply_filters(pairs) and bool(pairs)
        if pairs and not self._os_filtered:
            self._soft_filters = pairs

    @property
    def kernel_filtered(self) -> bool:
        """True when :meth:`set_filters` filters are set and applied by the OS, not in Python."""
        return self._os_filtered

    def _filtered_out(self, frame: Frame) -> bool:
        if frame.is_extended_id or frame.is_error_frame:
            return False
        arb = frame.arbitration_id
        return not any(arb & m == i for i, m in self._soft_filters)

    def health(self) -> BusHealth:
        """A snapshot of the counters and the controller state."""
        return BusHealth("closed" if self._closed else self._state, self._error_frames, self._tx_errors,
                         self._rx_errors, self._bus_off, self._last_error, self._tx_frames, self._rx_frames,
                         self._tec, self._rec, self._rx_malformed)

    def close(self) -> None:
        """Shut the interface down (idempotent)."""
        if not self._closed:
            self._closed = True
            try:
                self._close_interface()
            except (can.CanError, OSError) as exc:  # report, but closing must finish
                self._last_error = f"shutdown: {exc}"
                log.warning("CAN %s:%s shutdown: %s", self.name, self.channel, exc)

    def _close_interface(self) -> None:
        """Shut the python-can bus down (a backend with resources of its own releases them too)."""
        self._bus.shutdown()

    @property
    def closed(self) -> bool:
        return self._closed

    def __enter__(self) -> "CanBus":
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()

    def __repr__(self) -> str:
        return f"<{type(self).__name__} {self.name}:{self.channel} ({self.reason})>"


def open_bus(cfg: CanConfig | Mapping[str, Any] | None = None) -> CanBus:
    """Open the configured bus (``auto`` picks one; see :func:`hal.config.resolve_auto`).

    Parameters
    ----------
    cfg : CanConfig or mapping or None
        The ``can:`` block; None means ``interface: auto``.

    Returns
    -------
    CanBus
        The open bus; ``.interface``, ``.channel`` and ``.reason`` say what was picked and why
        (also logged at INFO on ``hal.bus``).

    Raises
    ------
    UnsafeNetworkError
        ``udp_multicast`` outside a private network namespace.
    BusError
        The interface could not be opened.
    """
    if not isinstance(cfg, CanConfig):
        cfg = CanConfig.from_mapping(cfg)
    if cfg.interface == "auto":
        iface, channel, reason = resolve_auto(cfg)
    else:
        iface = cfg.interface
        channel = cfg.channel if cfg.channel is not None else DEFAULT_CHANNELS.get(iface, "")
        reason = "configured"
    if not channel and iface not in DEFAULT_CHANNELS:
        channel = cfg.channel or ""
    try:
        backend = backend_class(iface)
    except ImportError as exc:
        raise BusError(f"cannot load the HAL backend for CAN interface {iface!r}: {exc}") from exc
    bus_cfg = CanConfig(iface, channel, cfg.bitrate, dict(cfg.options))
    bus = backend(bus_cfg, channel, reason)
    log.info("CAN bus: %s on %s (%s)", iface, channel, reason)
    return bus


# Names of this module before the split, for the callers outside hal/.
from hal.canlog import LOG_FORMATS, FrameLogWriter, read_frame_log  # noqa: E402
from hal.config import SYS_CLASS_NET, vcan0_available  # noqa: E402
from hal.errorframes import (  # noqa: E402
    CAN_ERR_ACK,
    CAN_ERR_BUSERROR,
    CAN_ERR_BUSOFF,
    CAN_ERR_CNT,
    CAN_ERR_CRTL,
    CAN_ERR_CRTL_ACTIVE,
    CAN_ERR_CRTL_RX_PASSIVE,
    CAN_ERR_CRTL_RX_WARNING,
    CAN_ERR_CRTL_TX_PASSIVE,
    CAN_ERR_CRTL_TX_WARNING,
    CAN_ERR_LOSTARB,
    CAN_ERR_PROT,
    CAN_ERR_RESTARTED,
    CAN_ERR_TRX,
    CAN_ERR_TX_TIMEOUT,
    describe_error_frame,
    error_frame,
)
from hal.idgroups import STANDARD_IDS, id_group  # noqa: E402

__all__ = [
    "BusHealth", "CanBus", "PreparedFrame", "Dropped", "open_bus", "BACKENDS", "DEFAULT_CHANNELS",
    "CanConfig", "resolve_auto", "vcan0_available", "SYS_CLASS_NET", "UnsafeNetworkError",
    "LOG_FORMATS", "FrameLogWriter", "read_frame_log", "STANDARD_IDS", "id_group",
    "describe_error_frame", "error_frame", "CAN_ERR_TX_TIMEOUT", "CAN_ERR_LOSTARB", "CAN_ERR_CRTL",
    "CAN_ERR_PROT", "CAN_ERR_TRX", "CAN_ERR_ACK", "CAN_ERR_BUSOFF", "CAN_ERR_BUSERROR", "CAN_ERR_RESTARTED",
    "CAN_ERR_CNT", "CAN_ERR_CRTL_RX_WARNING", "CAN_ERR_CRTL_TX_WARNING", "CAN_ERR_CRTL_RX_PASSIVE",
    "CAN_ERR_CRTL_TX_PASSIVE", "CAN_ERR_CRTL_ACTIVE",
]
