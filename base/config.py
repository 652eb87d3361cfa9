"""Scenario files: the documented YAML schema and its validating loader.

A scenario names the fleet, its communication graph, the remote-control
reference and the rates. Every field is checked on load; a wrong one raises
:class:`base.errors.ConfigError` naming the file, the field and what was
expected. The full schema is in ``docs/scenarios.md``. The scenario's ``car:`` block is the nominal
car its firmware knows (:mod:`base.car`); its ``truth:`` block, what only the plant simulates, is
kept as written here and checked by :func:`sim_plant.params.truths_for`.
"""
from __future__ import annotations

import math
import pathlib
import re
from dataclasses import dataclass, field, replace
from typing import Any

import yaml

from base.car import CarModel, load_car_model
from base.errors import ConfigError
from base.faults import Fault, parse_faults, targets_of
from base.network import Network, Remote, parse_network, parse_remote
from base.topology import hears

OBSERVERS = ("position_sync", "speed_sync", "first_order", "second_order")
ID_RE = re.compile(r"^[A-Za-z0-9_]{1,16}$")
MAX_ROBOTS = 1000


@dataclass(frozen=True)
class Rates:
    """Loop rates [Hz]. ``plant_hz`` is a multiple of ``control_hz``, which is a multiple of ``beacon_hz``."""

    control_hz: float = 200.0
    plant_hz: float = 1000.0
    beacon_hz: float = 50.0
    telemetry_hz: float = 50.0


@dataclass(frozen=True)
class Gains:
    """Observer and CSI gains (dimensionless or 1/s, see ``docs/paper.md``)."""

    k: float = 1.0            # consensus gain, eq. 13/14 [1/s]
    k_bx: float = 1.0         # reference position gain (first order) [1/s]
    k_bv: float = 1.0         # reference speed gain (first order) [-]
    k_b: float = 1.0          # reference gain (second order) [1/s^2]
    gamma: float = 1.0        # speed weight (second order) [s]
    k_B: float = 1.0          # position sync gain, eq. 11 [1/s]
    k_BX: float = 1.0         # speed sync position gain, eq. 12 [1/s]
    k_BV: float = 1.0         # speed sync speed gain, eq. 12 [-]
    csi_poles: tuple[float, float] = (-5.0, -5.0)  # roots of s^2 + C1 s + C0 [1/s]


@dataclass(frozen=True)
class Controller:
    """Tracking law u = u_d + K (X_d - X) and heading hold."""

    method: str = "lqr"                                  # lqr | place
    q: tuple[float, float, float, float] = (100.0, 100.0, 10.0, 1.0)
    r: float = 10.0
    integral_weight: float = 50.0                        # LQI weight on the position-error integral; 0 = paper's law
    integral_limit_m_s: float = 0.1                      # anti-windup clamp of that integral [m s]
    poles: tuple[float, float, float, float] = (-1.0, -5.0, -8.0, -400.0)  # near the LQR's own [1/s]
    feedforward: bool = False                            # the paper sets u_d = 0
    heading_kp_nm_rad: float = 0.05
    heading_kd_nm_s_rad: float = 0.02


@dataclass(frozen=True)
class Limits:
    """Desired-signal shaping and safety limits."""

    v_max_m_s: float = 1.5
    a_max_m_s2: float = 0.5
    j_max_m_s3: float = 1.5
    shaper_wn_rad_s: float = 2.0
    fault_pitch_rad: float = 0.6
    sensor_timeout_periods: int = 3
    # pre-arm checks (firmware_py.prearm) and the remote's dead-man
    arm_pitch_rad: float = 0.1            # upright within this [rad]
    arm_rate_rad_s: float = 0.3           # still: |pitch rate| below this [rad/s]
    arm_speed_m_s: float = 0.05           # still: |wheel speed| below this [m/s]
    arm_sensor_age_s: float = 0.05        # sensors fresh: the last set at most this old [s]
    remote_timeout_s: float = 0.0         # remote silent longer than this [s]: each car STOPs (0: no dead-man)


#: Commands a scenario's ``remote.commands`` may script (comms.messages.CommandKind, lower case).
REMOTE_COMMANDS = ("arm", "stop", "kill")
#: Keys of the ``remote:`` block.
REMOTE_KEYS = ("commands", "mode", "dwell_s")   # commands here; mode and dwell_s in base.network


@dataclass(frozen=True)
class RemoteCommand:
    """A scripted fleet command: at ``t_s`` [s], ``command`` (arm, stop, kill) to ``target`` (a robot id or all)."""

    t_s: float
    command: str
    target: str


@dataclass(frozen=True)
class Robot:
    """One car: id, formation offset Delta_i [m], start position [m], CAN node, its car and its truth.

    ``car`` is the nominal car its firmware knows (the scenario's ``car:`` with the robot's own on top);
    ``truth`` holds the robot's ``truth:`` overrides, which the plant puts on the scenario's.
    """

    id: str
    offset_m: float
    x0_m: float
    node_id: int
    car: CarModel = field(default_factory=load_car_model)
    truth: dict[str, Any] = field(default_factory=dict)


@dataclass(frozen=True)
class Topology:
    """Communication graph. Directed ``[from, to]`` means ``to`` hears ``from``."""

    directed: bool
    edges: tuple[tuple[str, str], ...]
    reference_to: tuple[str, ...]

    def hears(self, robot_ids: list[str]) -> dict[str, list[str]]:
        """Whom each car hears, in robot order (:func:`base.topology.hears`)."""
        return hears(robot_ids, self.edges, self.directed)


@dataclass(frozen=True)
class Reference:
    """Remote-control reference: piecewise-constant speed [(t_start_s, v_m_s), ...], x_r(0) = x0_m."""

    velocity: tuple[tuple[float, float], ...]
    x0_m: float = 0.0


@dataclass(frozen=True)
class Security:
    """The scenario's ``security:`` block: ``insecure: true`` runs every process as ``--insecure`` would."""

    insecure: bool = False


@dataclass(frozen=True)
class Scenario:
    """A validated scenario. Build with :func:`load_scenario` or :func:`parse_scenario`."""

    name: str
    duration_s: float
    seed: int
    rates: Rates
    observer: str
    gains: Gains
    controller: Controller
    limits: Limits
    topology: Topology
    robots: tuple[Robot, ...]
    reference: Reference
    noise: bool = True
    car: CarModel = field(default_factory=load_car_model)
    truth: dict[str, Any] = field(default_factory=dict)
    truth_spread: dict[str, float] = field(default_factory=dict)
    faults: tuple[Fault, ...] = ()
    remote_commands: tuple[RemoteCommand, ...] = ()
    fleet: str = "fleet0"
    can: dict[str, Any] = field(default_factory=dict)
    zenoh: dict[str, Any] = field(default_factory=dict)
    security: Security = field(default_factory=Security)
    network: Network = field(default_factory=Network)     # beacon and reference impairment (base.network)
    remote: Remote = field(default_factory=Remote)         # whom the remote reaches
    source: str = "<memory>"

    @property
    def robot_ids(self) -> list[str]:
        return [r.id for r in self.robots]

    def car_of(self, robot_id: str) -> CarModel:
        """The nominal car robot ``robot_id``'s firmware knows."""
        return next(r.car for r in self.robots if r.id == robot_id)

    def with_overrides(self, duration_s: float | None = None, seed: int | None = None) -> "Scenario":
        """A copy with the command line's ``--duration`` / ``--seed`` applied.

        Raises
        ------
        ConfigError
            A duration shorter than one control period (or not finite), or a negative seed.
        """
        if duration_s is not None:
            d = float(duration_s)
            if not math.isfinite(d) or d < 1.0 / self.rates.control_hz:
                raise ConfigError("command line", "--duration",
                                  f"a number of seconds >= one control period ({1.0 / self.rates.control_hz:g} s)",
                                  duration_s)
        if seed is not None and (isinstance(seed, bool) or int(seed) < 0):
            raise ConfigError("command line", "--seed", "an integer >= 0", seed)
        return replace(self, duration_s=self.duration_s if duration_s is None else float(duration_s),
                       seed=self.seed if seed is None else int(seed))


# ---------------------------------------------------------------- validation helpers
class _V:
    """Small validator that knows the file it is reading, for error messages."""

    def __init__(self, path: str) -> None:
        self.path = path

    def err(self, fieldname: str, expected: str, got: object = None) -> ConfigError:
        return ConfigError(self.path, fieldname, expected, got)

    def mapping(self, obj: object, name: str, allowed: tuple[str, ...]) -> dict[str, Any]:
        if obj is None:
            return {}
        if not isinstance(obj, dict):
            raise self.err(name, "a mapping", obj)
        for k in obj:
            if k not in allowed:
                raise self.err(f"{name}.{k}" if name else str(k), f"one of the known fields {sorted(allowed)}", k)
        return obj

    def number(self, obj: dict[str, Any], key: str, name: str, default: float | None = None, *,
               lo: float | None = None, hi: float | None = None, lo_open: bool = False) -> float:
        if key not in obj or obj[key] is None:
            if default is None:
                raise self.err(name, "a number (required)")
            return float(default)
        v = obj[key]
        if isinstance(v, bool) or not isinstance(v, (int, float)) or not math.isfinite(float(v)):
            raise self.err(name, "a finite number", v)
        v = float(v)
        if lo is not None and (v <= lo if lo_open else v < lo):
            raise self.err(name, f"a number {'>' if lo_open else '>='} {lo:g}", v)
        if hi is not None and v > hi:
            raise self.err(name, f"a number <= {hi:g}", v)
        return v

    def integer(self, obj: dict[str, Any], key: str, name: str, default: int, lo: int = 0) -> int:
        v = obj.get(key, default)
        if isinstance(v, bool) or not isinstance(v, int) or v < lo:
            raise self.err(name, f"an integer >= {lo}", v)
        return v

    def boolean(self, obj: dict[str, Any], key: str, name: str, default: bool) -> bool:
        v = obj.get(key, default)
        if not isinstance(v, bool):
            raise self.err(name, "true or false", v)
        return v

    def numbers(self, obj: dict[str, Any], key: str, name: str, n: int, default: tuple[float, ...]) -> tuple[float, ...]:
        if key not in obj:
            return default
        v = obj[key]
        if not isinstance(v, (list, tuple)) or len(v) != n or not all(
                isinstance(x, (int, float)) and not isinstance(x, bool) and math.isfinite(x) for x in v):
            raise self.err(name, f"a list of {n} finite numbers", v)
        return tuple(float(x) for x in v)

    def robot_id(self, v: object, name: str, known: set[str] | None = None) -> str:
        if not isinstance(v, str) or not ID_RE.match(v):
            raise self.err(name, "a robot id: 1-16 letters, digits or _", v)
        if known is not None and v not in known:
            raise self.err(name, f"the id of a robot in 'robots' ({', '.join(sorted(known)[:8])}...)", v)
        return v


TOP_KEYS = ("name", "duration", "seed", "rates", "observer", "gains", "controller", "limits", "topology",
            "robots", "reference", "noise", "car", "truth", "truth_spread", "fleet", "can", "zenoh", "description",
            "faults", "security", "network", "remote")


def _truth_block(v: _V, doc: object, name: str) -> dict[str, Any]:
    """A ``truth:`` block, kept as written (:func:`sim_plant.params.truths_for` checks its keys)."""
    if doc is None:
        return {}
    if not isinstance(doc, dict):
        raise v.err(name, "a mapping of what the plant simulates, in the car's layout (see docs/scenarios.md)", doc)
    return dict(doc)


def parse_scenario(doc: object, path: str = "<memory>") -> Scenario:
    """Validate a parsed YAML document into a :class:`Scenario`.

    Parameters
    ----------
    doc : object
        The document, as ``yaml.safe_load`` returns it.
    path : str
        The file it came from, for error messages.

    Raises
    ------
    ConfigError
        On the first wrong field, naming the file, the field and what was expected.
    """
    if isinstance(doc, dict) and (doc.get("kind") == "fleet" or "fleet_file" in doc):
        from base.fleet import parse_document   # a fleet file, or a scenario naming one (docs/real-cars.md)

        return parse_document(doc, path).scenario
    v = _V(path)
    if not isinstance(doc, dict):
        raise v.err("(top level)", "a mapping of scenario fields", type(doc).__name__)
    d = v.mapping(doc, "", TOP_KEYS)
    name = d.get("name")
    if not isinstance(name, str) or not name.strip():
        raise v.err("name", "a non-empty string", name)
    duration = v.number(d, "duration", "duration", lo=0.0, lo_open=True, hi=1e6)
    seed = v.integer(d, "seed", "seed", 0)

    r = v.mapping(d.get("rates"), "rates", ("control_hz", "plant_hz", "beacon_hz", "telemetry_hz"))
    rates = Rates(
        control_hz=v.number(r, "control_hz", "rates.control_hz", 200.0, lo=1.0, hi=10000.0),
        plant_hz=v.number(r, "plant_hz", "rates.plant_hz", 1000.0, lo=1.0, hi=100000.0),
        beacon_hz=v.number(r, "beacon_hz", "rates.beacon_hz", 50.0, lo=0.1, hi=10000.0),
        telemetry_hz=v.number(r, "telemetry_hz", "rates.telemetry_hz", 50.0, lo=0.1, hi=10000.0),
    )
    for fast, slow in (("plant_hz", "control_hz"), ("control_hz", "beacon_hz"), ("control_hz", "telemetry_hz")):
        ratio = getattr(rates, fast) / getattr(rates, slow)
        if abs(ratio - round(ratio)) > 1e-9 or round(ratio) < 1:
            raise v.err(f"rates.{fast}", f"a whole multiple of rates.{slow} ({getattr(rates, slow):g} Hz)",
                        getattr(rates, fast))

    if duration < 1.0 / rates.control_hz:
        raise v.err("duration", f"at least one control period ({1.0 / rates.control_hz:g} s)", duration)

    observer = d.get("observer", "first_order")
    if observer not in OBSERVERS:
        raise v.err("observer", f"one of {', '.join(OBSERVERS)}", observer)

    g = v.mapping(d.get("gains"), "gains", tuple(Gains.__dataclass_fields__))
    gd = Gains()
    gains = Gains(**{k: v.number(g, k, f"gains.{k}", getattr(gd, k), lo=0.0)
                     for k in Gains.__dataclass_fields__ if k != "csi_poles"},
                  csi_poles=v.numbers(g, "csi_poles", "gains.csi_poles", 2, gd.csi_poles))
    if any(p >= 0 for p in gains.csi_poles):
        raise v.err("gains.csi_poles", "two negative real numbers (a stable CSI filter)", list(gains.csi_poles))

    c = v.mapping(d.get("controller"), "controller",
                  ("method", "q", "r", "poles", "feedforward", "heading_kp_nm_rad", "heading_kd_nm_s_rad",
                   "integral_weight", "integral_limit_m_s"))
    cd = Controller()
    method = c.get("method", cd.method)
    if method not in ("lqr", "place"):
        raise v.err("controller.method", "lqr or place", method)
    controller = Controller(
        method=method,
        q=v.numbers(c, "q", "controller.q", 4, cd.q),
        r=v.number(c, "r", "controller.r", cd.r, lo=0.0, lo_open=True),
        integral_weight=v.number(c, "integral_weight", "controller.integral_weight", cd.integral_weight, lo=0.0),
        integral_limit_m_s=v.number(c, "integral_limit_m_s", "controller.integral_limit_m_s", cd.integral_limit_m_s,
                                    lo=0.0),
        poles=v.numbers(c, "poles", "controller.poles", 4, cd.poles),
        feedforward=v.boolean(c, "feedforward", "controller.feedforward", cd.feedforward),
        heading_kp_nm_rad=v.number(c, "heading_kp_nm_rad", "controller.heading_kp_nm_rad", cd.heading_kp_nm_rad, lo=0),
        heading_kd_nm_s_rad=v.number(c, "heading_kd_nm_s_rad", "controller.heading_kd_nm_s_rad",
                                     cd.heading_kd_nm_s_rad, lo=0),
    )
    if any(q < 0 for q in controller.q):
        raise v.err("controller.q", "four non-negative weights", list(controller.q))
    if method == "place" and (any(p >= 0 for p in controller.poles) or len(set(controller.poles)) < 4):
        raise v.err("controller.poles", "four distinct negative real poles", list(controller.poles))

    lm = v.mapping(d.get("limits"), "limits", tuple(Limits.__dataclass_fields__))
    ld = Limits()
    limits = Limits(
        v_max_m_s=v.number(lm, "v_max_m_s", "limits.v_max_m_s", ld.v_max_m_s, lo=0.0, lo_open=True),
        a_max_m_s2=v.number(lm, "a_max_m_s2", "limits.a_max_m_s2", ld.a_max_m_s2, lo=0.0, lo_open=True),
        j_max_m_s3=v.number(lm, "j_max_m_s3", "limits.j_max_m_s3", ld.j_max_m_s3, lo=0.0, lo_open=True),
        shaper_wn_rad_s=v.number(lm, "shaper_wn_rad_s", "limits.shaper_wn_rad_s", ld.shaper_wn_rad_s, lo=0.0,
                                 lo_open=True),
        fault_pitch_rad=v.number(lm, "fault_pitch_rad", "limits.fault_pitch_rad", ld.fault_pitch_rad, lo=0.0,
                                 lo_open=True, hi=1.5),
        sensor_timeout_periods=v.integer(lm, "sensor_timeout_periods", "limits.sensor_timeout_periods",
                                         ld.sensor_timeout_periods, lo=1),
        arm_pitch_rad=v.number(lm, "arm_pitch_rad", "limits.arm_pitch_rad", ld.arm_pitch_rad, lo=0.0, lo_open=True,
                               hi=1.5),
        arm_rate_rad_s=v.number(lm, "arm_rate_rad_s", "limits.arm_rate_rad_s", ld.arm_rate_rad_s, lo=0.0,
                                lo_open=True),
        arm_speed_m_s=v.number(lm, "arm_speed_m_s", "limits.arm_speed_m_s", ld.arm_speed_m_s, lo=0.0, lo_open=True),
        arm_sensor_age_s=v.number(lm, "arm_sensor_age_s", "limits.arm_sensor_age_s", ld.arm_sensor_age_s, lo=0.0,
                                  lo_open=True),
        remote_timeout_s=v.number(lm, "remote_timeout_s", "limits.remote_timeout_s", ld.remote_timeout_s, lo=0.0),
    )

    car = load_car_model(d.get("car"), path)
    truth = _truth_block(v, d.get("truth"), "truth")
    spread = v.mapping(d.get("truth_spread"), "truth_spread", tuple(d.get("truth_spread") or ()))
    for k in spread:
        v.number(spread, k, f"truth_spread.{k}", lo=0.0, hi=0.5)
    robots_doc = d.get("robots")
    if not isinstance(robots_doc, list) or not (1 <= len(robots_doc) <= MAX_ROBOTS):
        raise v.err("robots", f"a list of 1 to {MAX_ROBOTS} robots", type(robots_doc).__name__
                    if not isinstance(robots_doc, list) else f"{len(robots_doc)} robots")
    robots: list[Robot] = []
    seen: set[str] = set()
    for i, rd in enumerate(robots_doc):
        nm = f"robots[{i}]"
        rd = v.mapping(rd, nm, ("id", "offset", "x0", "node_id", "car", "truth"))
        rid = v.robot_id(rd.get("id"), f"{nm}.id")
        if rid in seen:
            raise v.err(f"{nm}.id", "a unique robot id", rid)
        if rid == "all":
            raise v.err(f"{nm}.id", "a robot id other than all (a command to all goes to every car)", rid)
        seen.add(rid)
        node_id = v.integer(rd, "node_id", f"{nm}.node_id", i + 1 if len(robots_doc) <= 63 else 0, lo=0)
        if len(robots_doc) <= 63 and not 1 <= node_id <= 63:
            raise v.err(f"{nm}.node_id", "a CAN node id from 1 to 63", node_id)
        robots.append(Robot(rid, v.number(rd, "offset", f"{nm}.offset", 0.0),
                            v.number(rd, "x0", f"{nm}.x0", 0.0), node_id,
                            load_car_model(rd.get("car"), path, f"{nm}.car.", base=car),
                            _truth_block(v, rd.get("truth"), f"{nm}.truth")))
    if len(robots) <= 63 and len({r.node_id for r in robots}) != len(robots):
        raise v.err("robots", "distinct node_id values (they share one CAN bus)")

    t = v.mapping(d.get("topology"), "topology", ("directed", "edges", "reference_to"))
    directed = v.boolean(t, "directed", "topology.directed", False)
    edges_doc = t.get("edges", [])
    if not isinstance(edges_doc, list):
        raise v.err("topology.edges", "a list of [from, to] pairs", edges_doc)
    edges: list[tuple[str, str]] = []
    for i, e in enumerate(edges_doc):
        if not isinstance(e, (list, tuple)) or len(e) != 2:
            raise v.err(f"topology.edges[{i}]", "a pair [from, to] of robot ids", e)
        a = v.robot_id(e[0], f"topology.edges[{i}][0]", seen)
        b = v.robot_id(e[1], f"topology.edges[{i}][1]", seen)
        if a == b:
            raise v.err(f"topology.edges[{i}]", "two different robots (no self-loops)", list(e))
        edges.append((a, b))
    ref_doc = t.get("reference_to", [robots[0].id])
    if not isinstance(ref_doc, list):
        raise v.err("topology.reference_to", "a list of robot ids", ref_doc)
    reference_to = tuple(v.robot_id(x, f"topology.reference_to[{i}]", seen) for i, x in enumerate(ref_doc))
    topology = Topology(directed, tuple(edges), reference_to)
    if observer in ("position_sync", "speed_sync"):
        if len(robots) < 2:
            raise v.err("robots", f"at least 2 robots for observer {observer} (a leader and followers)")

    ref = v.mapping(d.get("reference"), "reference", ("velocity", "x0"))
    vel = ref.get("velocity", [[0.0, 0.0]])
    if not isinstance(vel, list) or not vel:
        raise v.err("reference.velocity", "a non-empty list of [t_start_s, v_m_s] pairs", vel)
    profile: list[tuple[float, float]] = []
    for i, p in enumerate(vel):
        ok = isinstance(p, (list, tuple)) and len(p) == 2 and all(
            isinstance(x, (int, float)) and not isinstance(x, bool) and math.isfinite(x) for x in p)
        if not ok:
            raise v.err(f"reference.velocity[{i}]", "a pair [t_start_s, v_m_s] of finite numbers", p)
        if not profile and p[0] < 0:
            raise v.err(f"reference.velocity[{i}][0]", "a start time >= 0 s", p[0])
        if profile and p[0] <= profile[-1][0]:
            raise v.err(f"reference.velocity[{i}][0]", f"a start time after {profile[-1][0]:g} s", p[0])
        if abs(p[1]) > limits.v_max_m_s:
            raise v.err(f"reference.velocity[{i}][1]", f"a speed within limits.v_max_m_s = {limits.v_max_m_s:g} m/s", p[1])
        profile.append((float(p[0]), float(p[1])))
    reference = Reference(tuple(profile), v.number(ref, "x0", "reference.x0", 0.0))

    noise = v.boolean(d, "noise", "noise", True)
    faults = parse_faults(d.get("faults"), path, targets_of([r.id for r in robots]))
    remote_commands = _remote_commands(v, d.get("remote"), seen)
    fleet = d.get("fleet", "fleet0")
    if not isinstance(fleet, str) or not ID_RE.match(fleet):
        raise v.err("fleet", "a fleet name: 1-16 letters, digits or _", fleet)
    can = v.mapping(d.get("can"), "can", ("interface", "channel", "bitrate", "options"))
    for key, kinds, what in (("interface", (str,), "a python-can interface name or auto"),
                             ("channel", (str, type(None)), "a channel name, e.g. vcan0 (or null)"),
                             ("bitrate", (int, type(None)), "a bitrate in bit/s (or null)"),
                             ("options", (dict,), "a mapping of python-can bus options")):
        if key in can and (not isinstance(can[key], kinds) or isinstance(can[key], bool)):
            raise v.err(f"can.{key}", what, can[key])
    zenoh = v.mapping(d.get("zenoh"), "zenoh", ("mode", "listen", "connect", "multicast_scouting", "lease_ms"))
    if "mode" in zenoh and zenoh["mode"] not in ("peer", "client", "router"):
        raise v.err("zenoh.mode", "peer, client or router", zenoh["mode"])
    for key in ("listen", "connect"):
        eps = zenoh.get(key, [])
        if not isinstance(eps, list) or not all(isinstance(e, str) and "/" in e for e in eps):
            raise v.err(f"zenoh.{key}", "a list of endpoints like tcp/127.0.0.1:7447", eps)
    if "multicast_scouting" in zenoh and not isinstance(zenoh["multicast_scouting"], bool):
        raise v.err("zenoh.multicast_scouting", "true or false (false keeps Zenoh off the network)",
                    zenoh["multicast_scouting"])
    if "lease_ms" in zenoh and (isinstance(zenoh["lease_ms"], bool) or not isinstance(zenoh["lease_ms"], int)
                                or zenoh["lease_ms"] <= 0):
        raise v.err("zenoh.lease_ms", "a positive number of milliseconds", zenoh["lease_ms"])
    sec = v.mapping(d.get("security"), "security", ("insecure",))
    security = Security(insecure=v.boolean(sec, "insecure", "security.insecure", False))
    network = parse_network(d.get("network"), path, lambda x, nm: v.robot_id(x, nm, seen), directed,
                            rates.beacon_hz)
    remote = parse_remote(d.get("remote"), path)
    if remote.mode == "one_at_a_time" and not reference_to:
        raise v.err("remote.mode", "all, or a topology.reference_to naming the cars the remote may reach",
                    remote.mode)
    return Scenario(name=name, duration_s=duration, seed=seed, rates=rates, observer=observer, gains=gains,
                    controller=controller, limits=limits, topology=topology, robots=tuple(robots),
                    reference=reference, noise=noise, car=car, truth=truth,
                    truth_spread={k: float(x) for k, x in spread.items()}, faults=faults,
                    remote_commands=remote_commands, fleet=fleet, can=dict(can),
                    zenoh=dict(zenoh), security=security, network=network, remote=remote,
                    source=path)



def _remote_commands(v: _V, doc: object, robots: set[str]) -> tuple[RemoteCommand, ...]:
    """``remote.commands``: ``[[t_s, command, target], ...]``, checked and sorted by time (stable)."""
    remote = v.mapping(doc, "remote", REMOTE_KEYS)
    cmds = remote.get("commands", [])
    if not isinstance(cmds, list):
        raise v.err("remote.commands", "a list of [t_s, command, target]", cmds)
    out: list[RemoteCommand] = []
    for i, c in enumerate(cmds):
        nm = f"remote.commands[{i}]"
        if not isinstance(c, (list, tuple)) or len(c) != 3:
            raise v.err(nm, "a triple [t_s, command, target]", c)
        t, what, target = c
        if isinstance(t, bool) or not isinstance(t, (int, float)) or not math.isfinite(t) or t < 0:
            raise v.err(f"{nm}[0]", "a time >= 0 s", t)
        if what not in REMOTE_COMMANDS:
            raise v.err(f"{nm}[1]", f"one of {', '.join(REMOTE_COMMANDS)}", what)
        if target != "all" and target not in robots:
            raise v.err(f"{nm}[2]", f"a robot id ({', '.join(sorted(robots))}) or all", target)
        out.append(RemoteCommand(float(t), str(what), str(target)))
    return tuple(sorted(out, key=lambda rc: rc.t_s))


def load_scenario(path: str | pathlib.Path) -> Scenario:
    """Read and validate a scenario file.

    Raises
    ------
    ConfigError
        When the file is missing, is not YAML, or any field is wrong.
    """
    p = pathlib.Path(path)
    try:
        text = p.read_text()
    except OSError as exc:
        raise ConfigError(str(p), "(file)", "a readable scenario file", exc.strerror) from None
    try:
        doc = yaml.safe_load(text)
    except yaml.YAMLError as exc:
        mark = getattr(exc, "problem_mark", None)
        where = f"line {mark.line + 1}, column {mark.column + 1}" if mark else "(file)"
        raise ConfigError(str(p), where, "valid YAML", getattr(exc, "problem", str(exc))) from None
    return parse_scenario(doc, str(p))
