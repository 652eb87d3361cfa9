"""The project's typed error hierarchy, in one place.

Every error a user can cause (bad config, bad scenario, unavailable bus, a
child process that died) is a :class:`DualbeaconError`. The CLI catches these
and prints one clear line with no traceback; anything else is a bug.
"""
from __future__ import annotations


class DualbeaconError(Exception):
    """Base of every error the project raises on purpose."""

    exit_code: int = 1


class ConfigError(DualbeaconError):
    """A configuration or scenario file is wrong.

    Parameters
    ----------
    path : str
        The file that holds the mistake.
    field : str
        Dotted path of the offending field, e.g. ``robots[1].offset``.
    expected : str
        What was expected there, in words.
    got : object, optional
        What was found instead.
    """

    exit_code = 2

    def __init__(self, path: str, field: str, expected: str, got: object = None) -> None:
        self.path, self.field, self.expected, self.got = str(path), field, expected, got
        msg = f"{self.path}: field '{field}': expected {expected}"
        if got is not None:
            msg += f", got {got!r}"
        super().__init__(msg)


class ProtocolError(DualbeaconError):
    """A frame or message could not be encoded or decoded."""


class FrameRejected(ProtocolError):
    """A received CAN frame failed an end-to-end check (CRC, counter, length, id)."""

    def __init__(self, reason: str, detail: str = "") -> None:
        self.reason = reason
        super().__init__(f"{reason}: {detail}" if detail else reason)


class BeaconRejected(ProtocolError):
    """A received Zenoh payload failed validation (decode, version, NaN, sender, sequence)."""

    def __init__(self, reason: str, detail: str = "") -> None:
        self.reason = reason
        super().__init__(f"{reason}: {detail}" if detail else reason)


class BusError(DualbeaconError):
    """The CAN bus reported an error, or could not be opened."""


class BusOffError(BusError):
    """The CAN controller went bus-off."""


class CommsError(DualbeaconError):
    """A Zenoh session could not be opened or configured."""


class SafetyFault(DualbeaconError):
    """A safety limit was crossed (used for reporting; the firmware itself cuts torque)."""


class LockstepTimeout(DualbeaconError):
    """A lockstep participant did not answer within its timeout."""


class ChildProcessFailed(DualbeaconError):
    """A supervised child process exited with an error."""


class LogError(DualbeaconError):
    """An MCAP log is missing, unreadable or incomplete."""


class EnvironmentUnavailable(DualbeaconError):
    """Something the command needs is not on this machine (a kernel module, qemu, root)."""

    exit_code = 3
