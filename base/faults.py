"""Process faults a SITL run injects on purpose: a scenario's ``faults:`` list and ``sitl --fault``.

Each fault is ``[t_s, action, target]`` or ``[t_s, pause, target, duration_s]``:

- ``t_s``: when, on the plant's clock [s] (its first sensor set is t = 0; in lockstep, simulated time);
- ``action``: ``kill`` (SIGKILL) or ``pause`` (SIGSTOP, then SIGCONT after ``duration_s``: a stalled process);
- ``target``: a process of the run: ``firmware-<robot id>``, ``remote``, ``recorder`` or ``plant``.

``sitl --fault T:ACTION:TARGET[:DURATION]`` adds one from the command line (repeatable).
"""
from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Iterable

from base.errors import ConfigError

ACTIONS = ("kill", "pause")
#: the targets every run has besides its firmwares (``recorder`` only when it records)
PROCESSES = ("recorder", "remote", "plant")


@dataclass(frozen=True)
class Fault:
    """One fault to inject.

    Parameters
    ----------
    t_s : float
        Plant time at which to inject it [s].
    action : str
        ``kill`` or ``pause``.
    target : str
        The process's name in the run (``firmware-B``, ``recorder``, ...).
    duration_s : float
        How long a pause lasts [s]; 0 for a kill.
    where : str
        Where it was asked for, for messages (``faults[1]``, ``--fault[0]``).
    """

    t_s: float
    action: str
    target: str
    duration_s: float = 0.0
    where: str = ""

    def describe(self) -> str:
        what = f"pause {self.target} for {self.duration_s:g} s" if self.action == "pause" else f"kill {self.target}"
        return f"{what} at t = {self.t_s:g} s ({self.where})"


def targets_of(robot_ids: Iterable[str]) -> tuple[str, ...]:
    """Every process name a fault may name, for a fleet of these robots."""
    return tuple(f"firmware-{r}" for r in robot_ids) + PROCESSES


def _number(v: object) -> bool:
    return isinstance(v, (int, float)) and not isinstance(v, bool) and math.isfinite(v)


def parse_faults(value: object, source: str, targets: Iterable[str], field: str = "faults") -> tuple[Fault, ...]:
    """Validate a ``faults`` value (as YAML loads it) into :class:`Fault` s, sorted by time.

    Parameters
    ----------
    value : object
        The raw value: a list of lists, or None for no faults.
    source : str
        The file (or ``command line``) it came from, for error messages.
    targets : iterable of str
        The process names of this run (:func:`targets_of`).
    field : str
        The field's name in ``source``.

    Raises
    ------
    ConfigError
        Naming ``source`` and the element, e.g. ``faults[1][2]``, and what was expected there.
    """
    if value is None:
        return ()
    if not isinstance(value, (list, tuple)):
        raise ConfigError(source, field, "a list of faults, each [t_s, kill|pause, process(, duration_s)]",
                          type(value).__name__)
    names = tuple(targets)
    out = []
    for i, item in enumerate(value):
        at = f"{field}[{i}]"
        if not isinstance(item, (list, tuple)) or len(item) not in (3, 4):
            raise ConfigError(source, at, "[t_s, kill, process] or [t_s, pause, process, duration_s]", item)
        t, action, target = item[0], item[1], item[2]
        if not _number(t) or t < 0:
            raise ConfigError(source, f"{at}[0]", "a time on the plant's clock, a finite number >= 0 [s]", t)
        if action not in ACTIONS:
            raise ConfigError(source, f"{at}[1]", f"one of {', '.join(ACTIONS)}", action)
        if target not in names:
            raise ConfigError(source, f"{at}[2]", f"a process of this run ({', '.join(names)})", target)
        duration = 0.0
        if action == "pause":
            if len(item) != 4:
                raise ConfigError(source, at, "[t_s, pause, process, duration_s]: a pause needs its duration", item)
            duration = item[3]
            if not _number(duration) or not 0 < duration <= 3600:
                raise ConfigError(source, f"{at}[3]", "a pause duration, 0 < duration_s <= 3600 [s]", duration)
        elif len(item) == 4:
            raise ConfigError(source, at, "[t_s, kill, process]: a kill takes no duration", item)
        out.append(Fault(float(t), action, target, float(duration), at))
    return tuple(sorted(out, key=lambda f: f.t_s))


def parse_fault_args(args: list[str] | None, targets: Iterable[str]) -> tuple[Fault, ...]:
    """``--fault T:ACTION:TARGET[:DURATION]`` options into :class:`Fault` s (field ``--fault[i]``).

    Raises
    ------
    ConfigError
        On a malformed option, naming it.
    """
    items: list[list[object]] = []
    for i, text in enumerate(args or []):
        parts: list[object] = text.split(":")
        for j in (0, 3):
            if j < len(parts):
                try:
                    parts[j] = float(parts[j])  # type: ignore[arg-type]
                except ValueError:
                    raise ConfigError("command line", f"--fault[{i}][{j}]", "a number [s]", parts[j]) from None
        items.append(parts)
    return parse_faults(items, "command line", targets, "--fault")
