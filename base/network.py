"""A scenario's ``network:`` and ``remote:`` blocks: the schema and its validation.

``network`` says how beacons and the remote's reference are lost and delayed, for all links and per
link, and when links are down; ``remote`` says whether the remote reaches every car (the paper's
simulation) or one car at a time (its experiment). :mod:`comms.impair` turns them into a seeded,
deterministic impairment model. The fields are documented in ``docs/scenarios.md`` and
``docs/networks.md``.
"""
from __future__ import annotations

import math
from dataclasses import dataclass, field
from typing import Any, Callable

from base.errors import ConfigError

#: Longest latency + jitter a link may have, s (the lockstep link keeps that many beacons).
MAX_DELAY_S = 1.0
LINK_KEYS = ("beacon_loss", "latency_s", "jitter_s", "loss_burst_s")
NETWORK_KEYS = LINK_KEYS + ("reference_loss", "links", "outages", "compensate_latency")
REMOTE_MODES = ("all", "one_at_a_time")


@dataclass(frozen=True)
class LinkImpairment:
    """How one directed link treats beacons.

    Attributes
    ----------
    beacon_loss : float
        Share of beacons lost, 0..1 (long-run mean).
    latency_s : float
        Fixed transport delay, s.
    jitter_s : float
        Width of a uniform extra delay on top, s (delay in [latency_s, latency_s + jitter_s)).
    loss_burst_s : float
        Mean length of a loss burst, s; 0: i.i.d. losses, > 0: Gilbert-Elliott (a two-state chain).
    """

    beacon_loss: float = 0.0
    latency_s: float = 0.0
    jitter_s: float = 0.0
    loss_burst_s: float = 0.0

    @property
    def ideal(self) -> bool:
        return self.beacon_loss == 0.0 and self.latency_s == 0.0 and self.jitter_s == 0.0


@dataclass(frozen=True)
class Network:
    """The network conditions of a run.

    Attributes
    ----------
    default : LinkImpairment
        What every link does unless ``links`` says otherwise.
    links : tuple of ((str, str), LinkImpairment)
        Per-link conditions, ``(from, to)``; in an undirected graph they hold both ways.
    reference_loss : float
        Share of the remote's reference periods (one beacon period each) that a car misses.
    outages : tuple of (str, str, float, float)
        ``(from, to, t0_s, t1_s)``: beacons sent in [t0_s, t1_s) on that link are lost.
    compensate_latency : bool
        Carry a late neighbour's position forward by its speed times the beacon's extra age.
    directed : bool
        The graph's direction, which decides whether per-link entries hold both ways.
    """

    default: LinkImpairment = field(default_factory=LinkImpairment)
    links: tuple[tuple[tuple[str, str], LinkImpairment], ...] = ()
    reference_loss: float = 0.0
    outages: tuple[tuple[str, str, float, float], ...] = ()
    compensate_latency: bool = True
    directed: bool = False

    def _match(self, a: str, b: str, x: str, y: str) -> bool:
        return (a, b) == (x, y) or (not self.directed and (a, b) == (y, x))

    def link(self, sender: str, receiver: str) -> LinkImpairment:
        """The conditions of the link from ``sender`` to ``receiver`` (the last matching entry wins)."""
        got = self.default
        for (x, y), imp in self.links:
            if self._match(sender, receiver, x, y):
                got = imp
        return got

    def outages_of(self, sender: str, receiver: str) -> list[tuple[float, float]]:
        """The intervals [t0_s, t1_s) the link from ``sender`` to ``receiver`` is down."""
        return [(t0, t1) for x, y, t0, t1 in self.outages if self._match(sender, receiver, x, y)]

    @property
    def ideal(self) -> bool:
        """True when nothing is lost or late: the run is the unimpaired one."""
        return (self.default.ideal and all(i.ideal for _, i in self.links) and not self.outages
                and self.reference_loss == 0.0)


@dataclass(frozen=True)
class Remote:
    """Whom the remote reaches: ``all`` (every car in ``topology.reference_to``, all the time) or
    ``one_at_a_time`` (one of them for a seeded random dwell in [dwell_s[0], dwell_s[1]] s, then another)."""

    mode: str = "all"
    dwell_s: tuple[float, float] = (2.0, 5.0)


def _num(path: str, doc: dict[str, Any], key: str, name: str, default: float, lo: float, hi: float,
         hi_open: bool = False) -> float:
    v = doc.get(key, default)
    if isinstance(v, bool) or not isinstance(v, (int, float)) or not math.isfinite(float(v)):
        raise ConfigError(path, name, "a finite number", v)
    v = float(v)
    if v < lo or (v >= hi if hi_open else v > hi):
        raise ConfigError(path, name, f"a number in [{lo:g}, {hi:g}{')' if hi_open else ']'}", v)
    return v


def _mapping(path: str, obj: object, name: str, allowed: tuple[str, ...]) -> dict[str, Any]:
    if obj is None:
        return {}
    if not isinstance(obj, dict):
        raise ConfigError(path, name, "a mapping", obj)
    for k in obj:
        if k not in allowed:
            raise ConfigError(path, f"{name}.{k}", f"one of the known fields {sorted(allowed)}", k)
    return obj


def _link(path: str, doc: dict[str, Any], name: str, base: LinkImpairment, beacon_hz: float) -> LinkImpairment:
    imp = LinkImpairment(
        beacon_loss=_num(path, doc, "beacon_loss", f"{name}.beacon_loss", base.beacon_loss, 0.0, 1.0, hi_open=True),
        latency_s=_num(path, doc, "latency_s", f"{name}.latency_s", base.latency_s, 0.0, MAX_DELAY_S),
        jitter_s=_num(path, doc, "jitter_s", f"{name}.jitter_s", base.jitter_s, 0.0, MAX_DELAY_S),
        loss_burst_s=_num(path, doc, "loss_burst_s", f"{name}.loss_burst_s", base.loss_burst_s, 0.0, 3600.0))
    if imp.latency_s + imp.jitter_s > MAX_DELAY_S:
        raise ConfigError(path, f"{name}.jitter_s", f"latency_s + jitter_s <= {MAX_DELAY_S:g} s",
                          imp.latency_s + imp.jitter_s)
    if imp.loss_burst_s > 0 and imp.beacon_loss > 0:
        burst = max(1.0, imp.loss_burst_s * beacon_hz)     # mean burst, beacons
        if imp.beacon_loss / (1.0 - imp.beacon_loss) / burst > 1.0:
            raise ConfigError(path, f"{name}.loss_burst_s",
                              f"bursts of at least {imp.beacon_loss / (1 - imp.beacon_loss) / beacon_hz:.3g} s for "
                              f"a loss of {imp.beacon_loss:g} (a Gilbert-Elliott chain cannot lose more)",
                              imp.loss_burst_s)
    return imp


def parse_network(doc: object, path: str, robot_id: Callable[[object, str], str], directed: bool,
                  beacon_hz: float) -> Network:
    """Validate a ``network:`` block.

    Parameters
    ----------
    doc : object
        The block as YAML gives it (None: an ideal network).
    path : str
        The scenario file, for errors.
    robot_id : callable
        ``robot_id(value, fieldname)`` checks a robot id of the scenario and returns it.
    directed : bool
        The topology's direction.
    beacon_hz : float
        The beacon rate [Hz] (a burst shorter than one beacon is one beacon).

    Raises
    ------
    ConfigError
        Naming the file, the field and what was expected.
    """
    d = _mapping(path, doc, "network", NETWORK_KEYS)
    default = _link(path, d, "network", LinkImpairment(), beacon_hz)
    links_doc = d.get("links", [])
    if not isinstance(links_doc, list):
        raise ConfigError(path, "network.links", "a list of {from, to, beacon_loss, ...} mappings", links_doc)
    links = []
    for i, ld in enumerate(links_doc):
        nm = f"network.links[{i}]"
        ld = _mapping(path, ld, nm, ("from", "to") + LINK_KEYS)
        a, b = robot_id(ld.get("from"), f"{nm}.from"), robot_id(ld.get("to"), f"{nm}.to")
        if a == b:
            raise ConfigError(path, nm, "two different robots in from and to", [a, b])
        links.append(((a, b), _link(path, ld, nm, default, beacon_hz)))
    out_doc = d.get("outages", [])
    if not isinstance(out_doc, list):
        raise ConfigError(path, "network.outages", "a list of [from, to, t0_s, t1_s]", out_doc)
    outages = []
    for i, o in enumerate(out_doc):
        nm = f"network.outages[{i}]"
        if not isinstance(o, (list, tuple)) or len(o) != 4:
            raise ConfigError(path, nm, "a list [from, to, t0_s, t1_s]", o)
        a, b = robot_id(o[0], f"{nm}[0]"), robot_id(o[1], f"{nm}[1]")
        t0 = _num(path, {"t": o[2]}, "t", f"{nm}[2]", 0.0, 0.0, 1e6)
        t1 = _num(path, {"t": o[3]}, "t", f"{nm}[3]", 0.0, 0.0, 1e6)
        if t1 <= t0:
            raise ConfigError(path, f"{nm}[3]", f"an end time after t0_s = {t0:g} s", t1)
        outages.append((a, b, t0, t1))
    comp = d.get("compensate_latency", True)
    if not isinstance(comp, bool):
        raise ConfigError(path, "network.compensate_latency", "true or false", comp)
    return Network(default, tuple(links), _num(path, d, "reference_loss", "network.reference_loss", 0.0, 0.0, 1.0,
                                               hi_open=True), tuple(outages), comp, directed)


def parse_remote(doc: object, path: str) -> Remote:
    """Validate a ``remote:`` block (None: the remote reaches every car in ``reference_to``).

    Raises
    ------
    ConfigError
        Naming the file, the field and what was expected.
    """
    d = _mapping(path, doc, "remote", ("mode", "dwell_s", "commands"))   # commands: base.config
    mode = d.get("mode", "all")
    if mode not in REMOTE_MODES:
        raise ConfigError(path, "remote.mode", f"one of {', '.join(REMOTE_MODES)}", mode)
    dw = d.get("dwell_s", [2.0, 5.0])
    if (not isinstance(dw, (list, tuple)) or len(dw) != 2
            or not all(isinstance(x, (int, float)) and not isinstance(x, bool) and math.isfinite(x) for x in dw)
            or not 0 < dw[0] <= dw[1]):
        raise ConfigError(path, "remote.dwell_s", "[min, max] seconds with 0 < min <= max", dw)
    return Remote(mode, (float(dw[0]), float(dw[1])))
