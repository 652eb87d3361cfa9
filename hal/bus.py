"""The python-can adapter: the only module that imports ``can``.

:func:`open_bus` turns a :class:`CanConfig` (the ``can:`` block of a
scenario or of the command line) into a :class:`CanBus`, which sends and
receives :class:`hal.frames.Frame` and reports bus health. The shared logic
(Frame <-> ``can.Message``, counters, error-frame and bus-off tracking) lives
in :class:`CanBus`; each backend in :data:`BACKENDS` overrides the hook
:meth:`CanBus._open`, in the spirit of python-can's ``BusABC``
(``_recv_internal``, ``_apply_filters``), and ``udp_multicast`` also
``_transmit``, ``_receive`` (it reads its socket itself, :mod:`hal.datagram`)
and ``_apply_filters`` (its filters are group memberships).
python-can itself imports an interface's module only when it is opened.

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

Backends
    ``socketcan``
        Linux SocketCAN, channel ``vcan0`` (SITL) or ``can0`` (a car). The
        bitrate of a real controller is set with ``ip link`` (python-can's
        socketcan interface cannot set it); when ``bitrate`` is configured the
        adapter checks it against the interface and refuses a mismatch.
    ``udp_multicast``
        python-can's UDP multicast bus, between processes on one machine.
        Opens **only** inside a private network namespace
        (:func:`hal.netns.in_private_netns`), so nothing leaves the machine.
        Default group ``239.74.163.2``. The adapter emulates a CAN controller's
        acceptance filters in the kernel, as SocketCAN's ``CAN_RAW_FILTER``
        does: each standard-id frame travels on its own group, ``channel + 1 + id``
        (:func:`id_group`), and a socket joins only the groups its filters pass
        (all 2048 when unfiltered). Extended-id and error frames travel on
        ``channel`` itself, which every socket joins. A plain python-can
        ``udp_multicast`` listener on ``channel`` therefore sees only those.
    ``virtual``
        python-can's in-process virtual bus (all nodes in one process).
    any other python-can interface name
        Passed through to ``can.Bus(interface=..., channel=..., bitrate=..., **options)``.
"""
from __future__ import annotations

import errno
import ipaddress
import itertools
import json
import logging
import os
import pathlib
import select
import shutil
import socket
import struct
import subprocess
import time
from collections.abc import Sequence
from dataclasses import dataclass, field
from typing import Any, ClassVar, Iterator, Mapping

import can

from hal import netns
from hal.datagram import MalformedDatagram, decode_datagram, encode_datagram
from hal.frames import MAX_ARBITRATION_ID, MAX_CLASSIC_DATA, Frame
from base.errors import BusError, BusOffError, ConfigError

log = logging.getLogger(__name__)

DEFAULT_CHANNELS: dict[str, str] = {
    "socketcan": "vcan0",
    "udp_multicast": "239.74.163.2",
    "virtual": "dualbeacon",
}
"""Channel used when the config gives none."""

SYS_CLASS_NET = pathlib.Path("/sys/class/net")


class UnsafeNetworkError(BusError):
    """``udp_multicast`` was asked for outside a private network namespace (it would reach the real network)."""


# --------------------------------------------------------------------- config
@dataclass
class CanConfig:
    """The ``can:`` config block.

    Parameters
    ----------
    interface : str
        ``auto``, ``socketcan``, ``udp_multicast``, ``virtual`` or any python-can interface name.
    channel : str or None
        Interface channel (``vcan0``, ``can0``, a multicast group, a virtual
        channel name); None takes :data:`DEFAULT_CHANNELS`.
    bitrate : int or None
        Bit rate, bit/s. For ``socketcan`` it is checked, not set (use ``ip link``).
    options : dict
        Extra keyword arguments for ``can.Bus``.
    """

    interface: str = "auto"
    channel: str | None = None
    bitrate: int | None = None
    options: dict[str, Any] = field(default_factory=dict)

    @classmethod
    def from_mapping(cls, data: Mapping[str, Any] | None, path: str = "<config>") -> "CanConfig":
        """Build from a parsed ``can:`` block, raising ConfigError with the offending field."""
        if data is None:
            return cls()
        if not isinstance(data, Mapping):
            raise ConfigError(path, "can", "a mapping", data)
        unknown = set(data) - {"interface", "channel", "bitrate", "options"}
        if unknown:
            raise ConfigError(path, f"can.{sorted(unknown)[0]}", "one of interface, channel, bitrate, options")
        iface = data.get("interface", "auto")
        if not isinstance(iface, str) or not iface:
            raise ConfigError(path, "can.interface", "a python-can interface name or 'auto'", iface)
        channel = data.get("channel")
        if channel is not None and not isinstance(channel, (str, int)):
            raise ConfigError(path, "can.channel", "a string", channel)
        bitrate = data.get("bitrate")
        if bitrate is not None and (isinstance(bitrate, bool) or not isinstance(bitrate, int) or bitrate <= 0):
            raise ConfigError(path, "can.bitrate", "a positive integer (bit/s)", bitrate)
        options = data.get("options", {}) or {}
        if not isinstance(options, Mapping):
            raise ConfigError(path, "can.options", "a mapping", options)
        return cls(iface, None if channel is None else str(channel), bitrate, dict(options))

    @classmethod
    def resolve(cls, data: Mapping[str, Any] | None, path: str = "<config>", bus_arg: str | None = None) -> "CanConfig":
        """``--bus INTERFACE[:CHANNEL]`` when given, else the config's ``can:`` block (:meth:`from_mapping`)."""
        if bus_arg:
            iface, _, chan = bus_arg.partition(":")
            return cls(iface, chan or None, None, {})
        return cls.from_mapping(data, path)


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


# Linux <linux/can/error.h> error classes (in the error frame's id) and controller details (data[1]).
CAN_ERR_TX_TIMEOUT = 0x001
CAN_ERR_LOSTARB = 0x002
CAN_ERR_CRTL = 0x004
CAN_ERR_PROT = 0x008
CAN_ERR_TRX = 0x010
CAN_ERR_ACK = 0x020
CAN_ERR_BUSOFF = 0x040
CAN_ERR_BUSERROR = 0x080
CAN_ERR_RESTARTED = 0x100
CAN_ERR_CNT = 0x200
_ERR_NAMES = ((CAN_ERR_TX_TIMEOUT, "tx-timeout"), (CAN_ERR_LOSTARB, "lost-arbitration"),
              (CAN_ERR_CRTL, "controller"), (CAN_ERR_PROT, "protocol-violation"),
              (CAN_ERR_TRX, "transceiver"), (CAN_ERR_ACK, "no-ack"), (CAN_ERR_BUSOFF, "bus-off"),
              (CAN_ERR_BUSERROR, "bus-error"), (CAN_ERR_RESTARTED, "restarted"),
              (CAN_ERR_CNT, "error-counters"))
CAN_ERR_CRTL_RX_WARNING = 0x04
CAN_ERR_CRTL_TX_WARNING = 0x08
CAN_ERR_CRTL_RX_PASSIVE = 0x10
CAN_ERR_CRTL_TX_PASSIVE = 0x20
CAN_ERR_CRTL_ACTIVE = 0x40


def describe_error_frame(error_class: int, data: bytes) -> str:
    """Human-readable summary of a SocketCAN error frame (class bits and controller details)."""
    names = [n for bit, n in _ERR_NAMES if error_class & bit] or [f"class 0x{error_class:x}"]
    text = ",".join(names)
    if error_class & CAN_ERR_CRTL and len(data) > 1 and data[1]:
        text += f" (controller 0x{data[1]:02x})"
    return text


def error_frame(error_class: int, data: bytes = bytes(8)) -> Frame:
    """Build an error frame (e.g. to inject a bus-off on a virtual bus in a test)."""
    return Frame(error_class, bytes(data), is_error_frame=True, is_extended_id=True)


# ----------------------------------------------------------------------- bus
_TAGS = itertools.count(1)


class _Dropped(Exception):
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

    Open with :func:`open_bus`. Subclasses override :meth:`_open`, and where the backend needs it
    :meth:`_transmit`, :meth:`_receive` and :meth:`_apply_filters`.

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
    # Hooks besides _open: _transmit (send one frame), _receive (receive one), _apply_filters (filters
    # in the OS?).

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

    # -- the hook -----------------------------------------------------------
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

        Raises :class:`_Dropped` for something received that is no frame for this bus (the caller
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
        """
        if not pairs:
            self._bus.set_filters(None)
            return True
        spec = [{"can_id": i, "can_mask": m, "extended": False} for i, m in pairs]
        spec.append({"can_id": 0, "can_mask": 0, "extended": True})
        self._bus.set_filters(spec)
        if getattr(self._bus, "_is_filtered", False):
            return True
        # Filter here, not in python-can: its BusABC.recv(timeout=0) returns None at the first
        # frame that fails a filter, even with more frames queued (a drain would stop early).
        self._bus.set_filters(None)
        return False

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
            except _Dropped as drop:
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
        cls, data = frame.arbitration_id, frame.data
        self._error_frames += 1
        self._last_error = describe_error_frame(cls, data)
        if cls & CAN_ERR_CNT and len(data) >= 8:
            self._tec, self._rec = data[6], data[7]
        if cls & CAN_ERR_CRTL and len(data) > 1:
            d = data[1]
            if d & (CAN_ERR_CRTL_RX_PASSIVE | CAN_ERR_CRTL_TX_PASSIVE):
                self._state = "passive"
            elif d & (CAN_ERR_CRTL_RX_WARNING | CAN_ERR_CRTL_TX_WARNING):
                self._state = "warning"
            elif d & CAN_ERR_CRTL_ACTIVE:
                self._state = "active"
        if cls & CAN_ERR_RESTARTED:
            self._bus_off = False
            self._state = "active"
        if cls & CAN_ERR_BUSOFF:
            self._bus_off = True
            self._state = "bus_off"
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
                self._bus.shutdown()
            except (can.CanError, OSError) as exc:  # report, but closing must finish
                self._last_error = f"shutdown: {exc}"
                log.warning("CAN %s:%s shutdown: %s", self.name, self.channel, exc)

    @property
    def closed(self) -> bool:
        return self._closed

    def __enter__(self) -> "CanBus":
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()

    def __repr__(self) -> str:
        return f"<{type(self).__name__} {self.name}:{self.channel} ({self.reason})>"


class VirtualBus(CanBus):
    """python-can ``virtual``: in-process; buses with the same channel see each other's frames."""

    interface = "virtual"
    _reuse_tx_message = True

    def _open(self, cfg: CanConfig, channel: str) -> can.BusABC:
        return can.Bus(interface="virtual", channel=channel, receive_own_messages=False, **cfg.options)


class SocketcanBus(CanBus):
    """Linux SocketCAN (``vcan0``, ``can0``); the bitrate is set with ``ip link``, only checked here."""

    interface = "socketcan"
    _reuse_tx_message = True

    def _open(self, cfg: CanConfig, channel: str) -> can.BusABC:
        if cfg.bitrate is not None:
            check_socketcan_bitrate(channel, cfg.bitrate)
        bus = can.Bus(interface="socketcan", channel=channel, receive_own_messages=False, **cfg.options)
        _grow_receive_buffer(getattr(bus, "socket", None))
        return bus


#: Kernel receive buffer asked for on udp_multicast and socketcan sockets [bytes]. The default (about
#: 200 kB: a few hundred frames with their kernel overhead) overflows when a busy reader (the
#: recorder) falls behind a lockstep burst; the lost frames then show as counter gaps.
RCVBUF_BYTES = 16 * 1024 * 1024


def _grow_receive_buffer(sock: socket.socket | None) -> None:
    """Enlarge a socket's receive buffer (SO_RCVBUFFORCE as root, else SO_RCVBUF up to rmem_max)."""
    if sock is None:
        return
    force = getattr(socket, "SO_RCVBUFFORCE", 33)
    for opt in (force, socket.SO_RCVBUF):
        try:
            sock.setsockopt(socket.SOL_SOCKET, opt, RCVBUF_BYTES)
            return
        except OSError:
            continue


#: Standard (11-bit) CAN ids; on ``udp_multicast`` each has its own group (:func:`id_group`).
STANDARD_IDS = 0x800
IP_MULTICAST_ALL = getattr(socket, "IP_MULTICAST_ALL", 49)  # Linux; Python < 3.12 lacks the name
SO_TIMESTAMPNS = getattr(socket, "SO_TIMESTAMPNS", 35)     # Linux


def _group_base(channel: str) -> int:
    try:
        base = ipaddress.IPv4Address(channel)
    except ValueError as exc:
        raise BusError(f"udp_multicast channel {channel!r} is not an IPv4 multicast group") from exc
    if not base.is_multicast or int(base) + STANDARD_IDS > int(ipaddress.IPv4Address("239.255.255.255")):
        raise BusError(f"udp_multicast channel {channel}: the {STANDARD_IDS} groups after it (one per CAN id) "
                       "must be multicast too; use a group in 224.0.0.0 .. 239.255.247.255, e.g. 239.74.163.2")
    return int(base)


def id_group(channel: str, arbitration_id: int) -> str:
    """The multicast group a standard-id frame travels on over ``udp_multicast``: ``channel + 1 + id``.

    Raises
    ------
    BusError
        ``channel`` is not an IPv4 multicast group with room for 2048 groups after it.
    """
    return str(ipaddress.IPv4Address(_group_base(channel) + 1 + arbitration_id))


class UdpMulticastBus(CanBus):
    """python-can ``udp_multicast``, refused outside a private network namespace.

    Acceptance filters are group memberships: a standard-id frame is sent to :func:`id_group` of its
    id, and the socket joins the groups of the ids its filters pass. The socket and the datagram are
    python-can's own, so any python-can ``udp_multicast`` peer interoperates; but this bus reads and
    writes the socket itself with the pure codecs of :mod:`hal.datagram`, skipping python-can's
    per-frame layers (a frame that wakes a waiting process costs about half the CPU that way,
    ``bench/bench_hal.py``). Extended-id and error frames go through python-can's ``send``.
    """

    interface = "udp_multicast"
    _reuse_tx_message = True

    def _open(self, cfg: CanConfig, channel: str) -> can.BusABC:
        if not netns.in_private_netns():
            raise UnsafeNetworkError(
                f"refusing udp_multicast on {channel}: this process is in the host network namespace, "
                "so multicast would reach the real network; enter a private one first "
                "(hal.netns.enter_private_netns(), as root) or use the virtual interface")
        base = _group_base(channel)  # a clear error for a channel with no room for the id groups
        # Every datagram carries this bus's tag in its channel field, so own frames can be dropped.
        self._tx_channel = f"{channel}#{os.getpid()}.{next(_TAGS)}"
        bus = can.Bus(interface="udp_multicast", channel=channel, receive_own_messages=False, **cfg.options)
        mc = getattr(bus, "_multicast", None)
        sock: socket.socket | None = getattr(mc, "_socket", None)
        if sock is None or sock.family != socket.AF_INET or not getattr(mc, "timestamp_nanosecond", False):
            bus.shutdown()
            raise BusError(f"python-can {can.__version__}: its udp_multicast bus has no IPv4 socket with "
                           "SO_TIMESTAMPNS (python-can.interfaces.udp_multicast changed?); dualbeacon needs one "
                           "to filter by group and to read it itself")
        _grow_receive_buffer(sock)
        # Receive only the groups this socket joined (Linux's default also delivers any group another
        # socket of the namespace joined on the same port, which would undo the filtering).
        sock.setsockopt(socket.IPPROTO_IP, IP_MULTICAST_ALL, 0)
        self._sock = sock
        self._rlist = (sock,)
        # python-can's own receive settings for this socket (datagram size, SO_TIMESTAMPNS cmsg)
        self._rx_sizes = (int(mc.max_buffer), int(mc.received_ancillary_buffer_size))  # type: ignore[union-attr]
        self._ts_struct = struct.Struct(mc.received_timestamp_struct)  # type: ignore[union-attr]
        port = int(mc.port)  # type: ignore[union-attr]
        self._dest = [(str(ipaddress.IPv4Address(base + 1 + i)), port) for i in range(STANDARD_IDS)]
        self._mreq = [socket.inet_aton(g) + bytes(4) for g, _ in self._dest]  # ip_mreq, INADDR_ANY
        self._joined: set[int] = set()
        try:
            self._join(range(STANDARD_IDS))
        except BusError:
            bus.shutdown()
            raise
        return bus

    def _join(self, ids: Iterator[int] | range | Sequence[int]) -> None:
        """Make the socket's memberships exactly the groups of ``ids``."""
        want = set(ids)
        for i in sorted(self._joined - want):
            self._sock.setsockopt(socket.IPPROTO_IP, socket.IP_DROP_MEMBERSHIP, self._mreq[i])
            self._joined.discard(i)
        # For each datagram the kernel walks a socket's memberships newest first (a list): join the
        # highest ids first, so the low ones (cars 1..9 are 0x020..0x13f) are found in a few steps.
        for i in sorted(want - self._joined, reverse=True):
            try:
                self._sock.setsockopt(socket.IPPROTO_IP, socket.IP_ADD_MEMBERSHIP, self._mreq[i])
            except OSError as exc:
                if exc.errno != errno.ENOBUFS or not netns.raise_membership_limit():
                    raise self._join_error(i, len(want), exc) from exc
                try:  # the namespace's limit was raised: once more
                    self._sock.setsockopt(socket.IPPROTO_IP, socket.IP_ADD_MEMBERSHIP, self._mreq[i])
                except OSError as again:
                    raise self._join_error(i, len(want), again) from again
            self._joined.add(i)

    def _join_error(self, arb: int, wanted: int, exc: OSError) -> BusError:
        return BusError(f"udp_multicast {self.channel}: cannot join group {self._dest[arb][0]} (CAN id 0x{arb:03x}), "
                        f"membership {len(self._joined) + 1} of {wanted}: {exc}. A socket receiving all ids joins "
                        f"{STANDARD_IDS} groups: as root in this namespace run "
                        f"'sysctl -w net.ipv4.igmp_max_memberships={netns.MEMBERSHIPS_WANTED}'")

    def _transmit(self, frame: Frame) -> None:
        if frame.is_extended_id or frame.is_error_frame:
            self._bus.send(self._message(frame))  # python-can's own path, to the channel's group
        else:
            self._sock.sendto(encode_datagram(frame, self._tx_channel), self._dest[frame.arbitration_id])

    def _encode_tx(self, frame: Frame) -> Any:
        if frame.is_extended_id or frame.is_error_frame:
            return frame
        return encode_datagram(frame, self._tx_channel), self._dest[frame.arbitration_id]

    def _transmit_encoded(self, wire: Any) -> None:
        if isinstance(wire, Frame):
            self._transmit(wire)
        else:
            self._sock.sendto(*wire)

    def _receive(self, timeout_s: float | None) -> Frame | None:
        # python-can's GeneralPurposeUdpMulticastBus.recv + unpack_message, straight to a Frame
        if not select.select(self._rlist, (), (), timeout_s)[0]:
            return None
        payload, cmsgs, _flags, _addr = self._sock.recvmsg(*self._rx_sizes)
        if len(cmsgs) != 1 or cmsgs[0][:2] != (socket.SOL_SOCKET, SO_TIMESTAMPNS):
            raise _Dropped("no kernel receive timestamp")
        sec, nsec = self._ts_struct.unpack(cmsgs[0][2])
        try:
            frame, tag = decode_datagram(payload, sec + nsec * 1e-9, self.channel)
        except MalformedDatagram as exc:
            raise _Dropped(str(exc)) from None
        if frame is None or tag == self._tx_channel:
            raise _Dropped()  # CAN FD, or this bus's own frame
        return frame

    def _apply_filters(self, pairs: tuple[tuple[int, int], ...]) -> bool:
        self._bus.set_filters(None)
        if not pairs:
            self._join(range(STANDARD_IDS))
        else:
            self._join([a for a in range(STANDARD_IDS) if any(a & m == i for i, m in pairs)])
        return True


class PassThroughBus(CanBus):
    """Any other python-can interface: ``can.Bus(interface, channel, bitrate, **options)``."""

    def _open(self, cfg: CanConfig, channel: str) -> can.BusABC:
        if cfg.interface not in can.interfaces.BACKENDS:
            known = ", ".join(sorted(set(can.interfaces.BACKENDS) | {"auto"}))
            raise BusError(f"unknown CAN interface {cfg.interface!r}; known: {known}")
        kwargs = dict(cfg.options)
        if cfg.bitrate is not None:
            kwargs["bitrate"] = cfg.bitrate
        return can.Bus(interface=cfg.interface, channel=channel, **kwargs)


BACKENDS: dict[str, type[CanBus]] = {
    "socketcan": SocketcanBus,
    "udp_multicast": UdpMulticastBus,
    "virtual": VirtualBus,
}
"""The backend table; any other interface name goes to :class:`PassThroughBus`."""


def check_socketcan_bitrate(channel: str, bitrate: int) -> None:
    """Refuse a real CAN interface whose bitrate differs from the configured one.

    A ``vcan`` interface has no bitrate and passes. When ``ip`` is missing or
    says nothing about bit timing the check is skipped.

    Raises
    ------
    BusError
        The interface runs at another bitrate (the message says the ``ip`` commands to fix it).
    """
    if shutil.which("ip") is None:
        return
    out = subprocess.run(["ip", "-details", "-json", "link", "show", "dev", channel],
                         capture_output=True, text=True)
    if out.returncode != 0:
        raise BusError(f"no CAN interface {channel}: {out.stderr.strip()}")
    try:
        info = json.loads(out.stdout)[0].get("linkinfo", {})
    except (ValueError, IndexError, AttributeError):
        return
    if info.get("info_kind") != "can":
        return
    got = info.get("info_data", {}).get("bittiming", {}).get("bitrate")
    if got is not None and int(got) != bitrate:
        raise BusError(f"{channel} runs at {got} bit/s but the config says {bitrate}: run "
                       f"'ip link set {channel} down; ip link set {channel} type can bitrate {bitrate} "
                       f"restart-ms 100; ip link set {channel} up'")


def vcan0_available(name: str = "vcan0") -> bool:
    """True when ``/sys/class/net/<name>`` exists and the interface is in this process's network namespace."""
    if not (SYS_CLASS_NET / name).exists():
        return False
    try:
        socket.if_nametoindex(name)
    except OSError:
        return False
    return True


def resolve_auto(cfg: CanConfig | None = None) -> tuple[str, str, str]:
    """Pick an interface for ``interface: auto``.

    1. ``socketcan`` on ``vcan0`` when ``/sys/class/net/vcan0`` exists (and is in this
       process's network namespace);
    2. else ``udp_multicast`` when this process is in a private network
       namespace, or one can be made (the caller must then enter it with
       :func:`hal.netns.enter_private_netns` before opening, and before
       starting the processes that share the bus): as root, or, for any
       user, in a private user namespace where the kernel allows one (the
       caller re-runs itself with :func:`hal.netns.reexec_in_user_netns`);
    3. else ``virtual`` (all nodes in one process).

    Parameters
    ----------
    cfg : CanConfig, optional
        Its ``channel``, when set, is used for the picked interface.

    Returns
    -------
    tuple of str
        ``(interface, channel, reason)``.
    """
    chan = cfg.channel if cfg is not None else None
    if vcan0_available():
        return "socketcan", chan or "vcan0", "socketcan: /sys/class/net/vcan0 exists"
    if netns.in_private_netns():
        return ("udp_multicast", chan or DEFAULT_CHANNELS["udp_multicast"],
                "udp_multicast: no vcan0; this process is in a private network namespace")
    why_not = netns.netns_unavailable_reason()
    if why_not is None:
        return ("udp_multicast", chan or DEFAULT_CHANNELS["udp_multicast"],
                "udp_multicast: no vcan0, and a private network namespace can be made")
    why_not_user = netns.userns_unavailable_reason()
    if why_not_user is None:
        return ("udp_multicast", chan or DEFAULT_CHANNELS["udp_multicast"],
                "udp_multicast: no vcan0 and not root, but a private user and network namespace can be made")
    return ("virtual", chan or DEFAULT_CHANNELS["virtual"],
            f"virtual: no vcan0 and no private network namespace ({why_not}; {why_not_user}); "
            "all nodes must share one process")


def open_bus(cfg: CanConfig | Mapping[str, Any] | None = None) -> CanBus:
    """Open the configured bus (``auto`` picks one; see :func:`resolve_auto`).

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
    backend = BACKENDS.get(iface, PassThroughBus)
    bus_cfg = CanConfig(iface, channel, cfg.bitrate, dict(cfg.options))
    bus = backend(bus_cfg, channel, reason)
    log.info("CAN bus: %s on %s (%s)", iface, channel, reason)
    return bus


# ------------------------------------------------------------------ log files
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
