"""``dualbeacon car check``: a car's pre-flight check of its bus, sensors, clock, network and machine.

One :class:`Check` a line (PASS, WARN or FAIL); the command exits non-zero when any fails. The car
stands still (on a stand, or held) and its firmware is stopped: the check listens to its nodes.
"""
from __future__ import annotations

import ctypes
import datetime as dt
import json
import math
import socket
import subprocess
import time
from dataclasses import dataclass

import numpy as np

from base.errors import BusOffError, DualbeaconError
from base.fleet import CarEntry, Fleet
from hal.frames import NodeRole
from tools.car.link import CarLink, Refused, Samples

#: The node heartbeats' rate (docs/can.md) [Hz]; a node is present at 70 % of it.
HEARTBEAT_HZ = 10.0
#: A gyro's rest reading (less its calibrated bias): past the first a warning, past the second a fault
#: (twice an MPU-6050's bias after factory trim) [rad/s].
GYRO_REST_WARN_RAD_S, GYRO_REST_FAIL_RAD_S = 0.005, 0.02
#: The tilt a car upright on its stand may read (less its calibrated mounting pitch) [rad].
TILT_MAX_RAD = 0.02
LOAD_WARN, LOAD_FAIL = 0.5, 0.7
LATENCY_WARN_US = 200.0


def frame_bits(n: int) -> int:
    """Bits on the wire of a classic 11-bit frame with ``n`` data bytes, with worst-case bit stuffing."""
    return 47 + 8 * n + (34 + 8 * n - 1) // 4


@dataclass
class Check:
    """One line of the check."""

    status: str       # PASS | WARN | FAIL
    name: str
    text: str

    def __str__(self) -> str:
        return f"{self.status:<4}  {self.name:<16} {self.text}"


def _ok(cond: bool, name: str, good: str, bad: str, warn: bool = False) -> Check:
    return Check("PASS" if cond else ("WARN" if warn else "FAIL"), name, good if cond else bad)


def check_nodes(link: CarLink, seconds: float) -> list[Check]:
    """Every node's heartbeat at its rate."""
    out = []
    for role, name in ((NodeRole.MOTOR_DRIVER, "motor driver"), (NodeRole.IMU, "IMU"),
                       (NodeRole.ENCODERS, "encoders")):
        n = len(link.traffic.heartbeats.get(role, []))
        want = HEARTBEAT_HZ * seconds
        out.append(_ok(n >= 0.7 * want, f"node {role.name.lower()}",
                       f"{name} heartbeat {n / seconds:.1f} Hz (want {HEARTBEAT_HZ:g})",
                       f"{name} node {link.entry.node_id}: " + ("no heartbeat: missing from the bus" if n == 0 else
                                                               f"heartbeat at {n / seconds:.1f} Hz, want {HEARTBEAT_HZ:g}")))
    return out


def check_streams(s: Samples | None, link: CarLink, seconds: float) -> Check:
    rate = 0 if s is None else len(s) / seconds
    want = 1.0 / link.period_s
    return _ok(rate >= 0.9 * want, "sensor stream", f"{rate:.0f} IMU+encoder sets/s (want {want:.0f})",
               f"{rate:.0f} IMU+encoder sets/s, want {want:.0f}: a sensor node is missing or slow")


def check_e2e(link: CarLink) -> Check:
    bad = {k: v for k, v in link.io.rejected.items() if v}
    return _ok(not bad, "E2E", "no CRC, counter or length errors",
               f"rejected frames {bad}: a node's CRC, rolling counter or DBC layout is wrong")


def check_controller(link: CarLink, bus_off: bool) -> Check:
    h = link.bus.health()
    state = "BUS-OFF" if bus_off or h.bus_off else {"active": "ERROR-ACTIVE", "warning": "ERROR-ACTIVE (warning)",
                                                   "passive": "ERROR-PASSIVE"}.get(h.state, h.state.upper())
    counters = f"TEC {h.tx_error_counter} REC {h.rx_error_counter}" if h.tx_error_counter is not None else \
        "no counters reported"
    ok = state.startswith("ERROR-ACTIVE") and h.error_frames == 0
    return Check("PASS" if ok else "FAIL", "controller",
                 f"{state}, {h.error_frames} error frame(s), {counters}"
                 + ("" if ok else ": check termination (120 ohm each end), bitrate and wiring"))


def _link_bitrate(channel: str) -> int | None:
    """A SocketCAN interface's bitrate from ``ip -details -json link show`` (None: not known)."""
    try:
        r = subprocess.run(["ip", "-details", "-json", "link", "show", channel], capture_output=True, text=True,
                           timeout=2.0)
        info = json.loads(r.stdout)[0].get("linkinfo", {}).get("info_data", {})
        return int(info["bittiming"]["bitrate"])
    except (OSError, ValueError, KeyError, IndexError, subprocess.SubprocessError):
        return None


def check_load(link: CarLink, seconds: float) -> list[Check]:
    """Bus load from the frames heard, and the interface's bitrate against the fleet's."""
    h = link.bus.health()
    want = link.entry.can.get("bitrate")
    out = []
    have = _link_bitrate(link.bus.channel) if link.bus.interface == "socketcan" else None
    if have is None:
        out.append(Check("PASS" if want is None else "WARN", "bitrate",
                         f"{link.bus.interface}:{link.bus.channel} has no bitrate to read"
                         + (f" (the fleet says {want})" if want else "")))
    else:
        out.append(_ok(want is None or have == want, "bitrate", f"{have} bit/s",
                       f"{link.bus.channel} runs at {have} bit/s, the fleet says {want}"))
    rate = h.rx_frames / max(seconds, 1e-9)
    bitrate = have or want
    if bitrate:
        load = rate * frame_bits(8) / bitrate
        st = "PASS" if load < LOAD_WARN else ("WARN" if load < LOAD_FAIL else "FAIL")
        out.append(Check(st, "bus load", f"{load * 100:.0f} % ({rate:.0f} frames/s at {bitrate} bit/s)"))
    else:
        out.append(Check("PASS", "bus load", f"{rate:.0f} frames/s (no bitrate: a virtual bus)"))
    return out


def check_imu(s: Samples, gravity: float, bias: float, offset: float, calibrated: bool) -> list[Check]:
    g = float(np.mean(np.hypot(s.accel_x_m_s2, s.accel_z_m_s2)))
    out = [_ok(abs(g / gravity - 1) <= 0.02, "IMU gravity", f"|g| = {g:.3f} m/s^2 (within 2 % of {gravity:g})",
               f"|g| = {g:.3f} m/s^2, not {gravity:g} within 2 %: the accelerometer's scale or axes are wrong")]
    rest = float(np.mean(s.gyro_pitch_rad_s)) - bias
    std = float(np.std(s.gyro_pitch_rad_s))
    what = "after its calibrated bias" if calibrated else "uncalibrated"
    st = "FAIL" if abs(rest) > GYRO_REST_FAIL_RAD_S or std > 0.01 else (
        "WARN" if abs(rest) > GYRO_REST_WARN_RAD_S else "PASS")
    out.append(Check(st, "gyro at rest", f"{rest:+.4f} rad/s {what}, spread {std:.4f}" + (
        "" if st == "PASS" else f" (limits {GYRO_REST_WARN_RAD_S}/{GYRO_REST_FAIL_RAD_S} rad/s, spread 0.01): "
        "a gyro bias: run dualbeacon car calibrate-imu, or the car is not still")))
    tilt = math.atan2(-float(np.mean(s.accel_x_m_s2)), float(np.mean(s.accel_z_m_s2))) - offset
    out.append(_ok(abs(tilt) <= TILT_MAX_RAD, "IMU tilt", f"{tilt:+.4f} rad upright ({what})",
                   f"reads {tilt:+.4f} rad with the car upright ({what}; limit {TILT_MAX_RAD}): the IMU is "
                   "mounted pitched: run dualbeacon car calibrate-imu (or stand the car upright)"))
    out.append(Check("PASS" if calibrated else "WARN", "IMU calibration",
                     "calibrated" if calibrated else "no calibration.imu in the car file: run calibrate-imu"))
    return out


def check_encoders(s: Samples) -> Check:
    moved = np.ptp(s.enc, axis=0)
    return _ok(moved.max() <= 2, "encoders", f"still at rest (left {moved[0]}, right {moved[1]} counts)",
               f"count with the wheels still (left {moved[0]}, right {moved[1]}): electrical noise on the A/B "
               "lines, or a wheel turns")


def check_clock() -> Check:
    """The kernel's NTP state (adjtimex: TIME_ERROR is an unsynchronised clock)."""
    class Timex(ctypes.Structure):
        _fields_ = [("modes", ctypes.c_int), ("offset", ctypes.c_long), ("freq", ctypes.c_long),
                    ("maxerror", ctypes.c_long), ("esterror", ctypes.c_long), ("status", ctypes.c_int),
                    ("_rest", ctypes.c_byte * 200)]

    tx = Timex()
    try:
        state = ctypes.CDLL(None, use_errno=True).adjtimex(ctypes.byref(tx))
    except (OSError, AttributeError):
        state = -1
    synced = state not in (-1, 5)   # 5: TIME_ERROR, the clock is not synchronised
    text = (f"kernel clock synchronised (max error {tx.maxerror / 1000:.1f} ms)" if synced else
            "the kernel clock is not NTP-synchronised: beacons' timestamps across cars may disagree "
            "(run chrony or systemd-timesyncd)")
    return Check("PASS" if synced else "WARN", "clock sync", text)


def _endpoints(fleet: Fleet, entry: CarEntry) -> list[str]:
    eps = list(entry.zenoh.get("connect", []))
    for c in fleet.cars:
        if c.id != entry.id:
            eps += c.zenoh.get("listen", [])
    return sorted(set(eps))


def check_peers(fleet: Fleet, entry: CarEntry, timeout_s: float = 0.5) -> list[Check]:
    """Each Zenoh endpoint this car connects to (or a neighbour listens on) takes a TCP connection."""
    out = []
    for ep in _endpoints(fleet, entry):
        proto, _, addr = ep.partition("/")
        host, _, port = addr.rpartition(":")
        try:
            with socket.create_connection((host.strip("[]"), int(port)), timeout=timeout_s):
                out.append(Check("PASS", "zenoh peer", f"{ep} reachable"))
        except (OSError, ValueError) as exc:
            out.append(Check("FAIL", "zenoh peer", f"{ep} unreachable ({exc}): is the peer up, the address right?"))
    if not out:
        out.append(Check("WARN", "zenoh peer", "no endpoints in the fleet file for this car"))
    return out


def check_keys(entry: CarEntry) -> Check:
    if entry.keys is None:
        return Check("WARN", "certificates", "no keys directory: the car runs --insecure")
    from comms import keystore

    try:
        member = f"car-{entry.id}"      # the firmware's member name (comms.security)
        cert = keystore.check_certificate(entry.keys, member)
        keystore.credentials(entry.keys, member)
    except DualbeaconError as exc:
        return Check("FAIL", "certificates", str(exc))
    left = cert.not_valid_after_utc - dt.datetime.now(dt.timezone.utc)
    return _ok(left.days >= 7, "certificates", f"valid, signed by the fleet CA, {left.days} days left",
               f"valid but expire in {left.days} days: dualbeacon keys renew", warn=True)


def latency_probe(seconds: float = 1.0, interval_s: float = 0.001) -> tuple[float, float]:
    """A cyclictest-like probe: sleep to absolute deadlines; the (max, mean) wake-up latency [us]."""
    lat = []
    t = time.monotonic() + interval_s
    end = t + seconds
    while t < end:
        d = t - time.monotonic()
        if d > 0:
            time.sleep(d)
        lat.append((time.monotonic() - t) * 1e6)
        t += interval_s
    return float(max(lat)), float(np.mean(lat))


def check_latency(seconds: float) -> Check:
    worst, mean = latency_probe(seconds)
    return Check("PASS" if worst <= LATENCY_WARN_US else "WARN", "latency",
                 f"wake-up max {worst:.0f} us, mean {mean:.0f} us over {seconds:g} s"
                 + ("" if worst <= LATENCY_WARN_US else f" (past {LATENCY_WARN_US:.0f} us: PREEMPT_RT, isolcpus, "
                    "SCHED_FIFO; docs/real-cars.md)"))


def run_checks(fleet: Fleet, link: CarLink, seconds: float = 1.0, latency_s: float = 0.5) -> list[Check]:
    """Every check, in order."""
    entry = link.entry
    car = entry.car
    bus_off = False
    s = None
    t0 = time.monotonic()
    try:
        s = link.read(seconds)
    except BusOffError:
        bus_off = True
    except Refused:
        s = None
    try:
        link.listen(max(0.0, seconds - (time.monotonic() - t0)))
    except BusOffError:
        bus_off = True
    span = time.monotonic() - t0
    out = check_nodes(link, span)
    out.append(check_streams(s, link, seconds))
    out.append(check_e2e(link))
    out.append(check_controller(link, bus_off))
    out += check_load(link, span)
    if s is not None and len(s) >= 10:
        cal = entry.calibration
        out += check_imu(s, car.gravity_m_s2, cal.gyro_bias_rad_s, cal.pitch_offset_rad, cal.imu_done)
        out.append(check_encoders(s))
    else:
        out.append(Check("FAIL", "IMU", "no sensor sets: cannot check the IMU or the encoders"))
    out.append(Check("PASS" if entry.calibration.odometry_date else "WARN", "odometry",
                     "calibrated " + entry.calibration.odometry_date if entry.calibration.odometry_date else
                     "no calibration.odometry in the car file: run calibrate-odometry"))
    out.append(check_clock())
    out += check_peers(fleet, entry)
    out.append(check_keys(entry))
    out.append(check_latency(latency_s))
    return out

