"""The fast path of the typed codecs: one generated pack and unpack function per DBC message.

cantools' ``Message.encode`` and ``decode`` cost several times a frame's trip through python-can, so
with them the HAL would miss its target (``bench/bench_hal.py``: send + receive + E2E within 25 % of
bare python-can; its "cantools encode/decode" row shows the difference). So each message's signals
are compiled into a small Python function of straight-line integer shifts, generated from the DBC
(:mod:`hal.dbc`) and nothing else. ``tests/test_codec.py`` proves every generated function equal
to cantools' ``encode`` / ``decode`` on every DBC message.

The arithmetic is cantools' own: clip to ``[minimum, maximum]``, ``raw = round((v - offset) / scale)``
(round half to even), ``physical = raw * scale + offset``; identity signals ``round(v)`` and decode
to int; wrapping signals (DBC attribute ``Wrapping = 1``) keep ``raw & mask``, the two's-complement
wrap modulo ``2**length``. NaN raises :class:`base.errors.ProtocolError`.
"""
from __future__ import annotations

import math
from typing import Any, Callable

from base.errors import ProtocolError
from hal.dbc import MESSAGES


def _clip(v: Any, lo: float, hi: float, what: str) -> Any:
    """Slow path of a generated packer: a value outside [lo, hi], or NaN."""
    if v != v:
        raise ProtocolError(f"{what}: NaN cannot be encoded")
    return lo if v < lo else hi


def pack_function(msg: str, names: tuple[str, ...]) -> Callable[..., int]:
    """``pack(*values) -> int``: the payload integer of message ``msg`` from the physical values of ``names``,
    in that order (the other signals stay 0)."""
    ns: dict[str, Any] = {"ProtocolError": ProtocolError, "clip": _clip, "INF": math.inf}
    args = ", ".join(f"v{i}" for i in range(len(names)))
    lines = [f"def pack({args}):"]
    terms = []
    for i, n in enumerate(names):
        sig = MESSAGES[msg].signals[n]
        ns[f"LO{i}"], ns[f"HI{i}"], ns[f"SC{i}"], ns[f"OF{i}"] = sig.minimum, sig.maximum, sig.scale, sig.offset
        if sig.wrap:
            lines.append(f"    if v{i} != v{i} or v{i} in (INF, -INF):")
            lines.append(f"        raise ProtocolError('{msg}.{n}: NaN or infinity cannot be wrapped')")
            raw = f"round(v{i})"
        else:
            # NaN fails the range test too, so the fast path is one chained comparison.
            lines.append(f"    if not (LO{i} <= v{i} <= HI{i}):\n        v{i} = clip(v{i}, LO{i}, HI{i}, '{msg}.{n}')")
            if sig.identity:
                raw = f"round(v{i})"
            elif sig.offset == 0:  # v - 0 == v exactly, so this is cantools' (v - offset) / scale
                raw = f"round(v{i} / SC{i})"
            else:
                raw = f"round((v{i} - OF{i}) / SC{i})"
        terms.append(f"(({raw}) & {sig.mask}) << {sig.start}")
    lines.append("    return " + " | ".join(terms))
    exec("\n".join(lines), ns)  # noqa: S102 - source built above from the DBC only
    return ns["pack"]


def unpack_function(msg: str, names: tuple[str, ...]) -> Callable[[int], tuple]:
    """``unpack(word) -> tuple``: the physical values of ``names`` of message ``msg`` from its payload integer
    (ints for unscaled signals, floats for scaled ones, as cantools)."""
    ns: dict[str, Any] = {}
    lines = ["def unpack(w):"]
    outs = []
    for i, n in enumerate(names):
        sig = MESSAGES[msg].signals[n]
        ns[f"SC{i}"], ns[f"OF{i}"] = sig.scale, sig.offset
        lines.append(f"    r{i} = (w >> {sig.start}) & {sig.mask}")
        if sig.signed:
            lines.append(f"    if r{i} >= {1 << (sig.length - 1)}:\n        r{i} -= {1 << sig.length}")
        outs.append(f"r{i}" if sig.identity else f"r{i} * SC{i} + OF{i}")  # + 0 kept: -0.0 + 0 -> 0.0
    lines.append("    return (" + ", ".join(outs) + ",)")
    exec("\n".join(lines), ns)  # noqa: S102
    return ns["unpack"]
