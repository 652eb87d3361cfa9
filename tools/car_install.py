"""``dualbeacon car install FLEET_OR_SCENARIO --robot A --out DIR``: systemd units that run one car as a service.

Writes, for the car's CAN channel and its firmware:

- ``80-dualbeacon-<can>.network``: systemd-networkd brings the CAN interface up at its bitrate and
  restarts it after bus-off (``[CAN] BitRate=``, ``RestartSec=``); or, with ``--can-oneshot``,
  ``dualbeacon-can-<can>.service``, a oneshot that runs ``ip link set``.
- ``dualbeacon-firmware-<robot>.service``: ``Type=notify`` (the firmware says READY=1 once its loop runs,
  STOPPING=1 on its way out, and pings WATCHDOG=1 from the control loop, so a hung loop is killed and,
  with ``Restart=on-failure``, started again); real-time scheduling, CPU affinity, locked memory; its
  output goes to journald.
- with ``--recorder``, ``dualbeacon-recorder-<robot>.service``: ``dualbeacon record`` into a directory.

``--system`` writes them into ``/etc/systemd/system`` (and ``/etc/systemd/network``) instead of ``--out``.
"""
from __future__ import annotations

import argparse
import pathlib
import shlex
import sys

from base.config import Scenario, load_scenario
from base.errors import ConfigError

SYSTEM_UNITS = pathlib.Path("/etc/systemd/system")
SYSTEM_NETWORK = pathlib.Path("/etc/systemd/network")


def add_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument("fleet", metavar="FLEET_OR_SCENARIO", help="the fleet file or scenario the car runs")
    p.add_argument("--robot", required=True, help="this car's id")
    where = p.add_mutually_exclusive_group(required=True)
    where.add_argument("--out", type=pathlib.Path, help="write the units into this directory")
    where.add_argument("--system", action="store_true", help="install them into /etc/systemd/system "
                                                            "(and the .network file into /etc/systemd/network)")
    keys = p.add_mutually_exclusive_group(required=True)
    keys.add_argument("--keys", type=pathlib.Path, metavar="DIR", help="the car's key directory")
    keys.add_argument("--insecure", action="store_true", help="no signing or TLS (a bench only)")
    p.add_argument("--python", default=sys.executable, help="the interpreter with dualbeacon installed "
                                                          "(default: this one)")
    p.add_argument("--can", default=None, metavar="CHANNEL", help="CAN channel (default: the scenario's can.channel, "
                                                                  "else can0)")
    p.add_argument("--bitrate", type=int, default=None, help="CAN bitrate [bit/s] (default: the scenario's, "
                                                             "else 500000)")
    p.add_argument("--can-oneshot", action="store_true", help="a oneshot ip-link unit instead of a .network file")
    p.add_argument("--rt-priority", type=int, default=80, help="SCHED_FIFO priority of the control loop (1-98)")
    p.add_argument("--cpus", default="1", help="CPUs the firmware runs on (CPUAffinity=, --cpus)")
    p.add_argument("--watchdog-s", type=float, default=1.0, help="WatchdogSec= [s]")
    p.add_argument("--user", default=None, help="User= for the firmware (default: root)")
    p.add_argument("--recorder", action="store_true", help="also a recorder unit")
    p.add_argument("--log-dir", type=pathlib.Path, default=pathlib.Path("/var/lib/dualbeacon"),
                   help="the recorder's output directory")


def _q(*words: object) -> str:
    return " ".join(shlex.quote(str(w)) for w in words)


def network_file(channel: str, bitrate: int) -> str:
    """A systemd-networkd file: the CAN interface up at ``bitrate`` [bit/s], restarted 100 ms after bus-off."""
    return (f"# dualbeacon: {channel} at {bitrate} bit/s, restarted after bus-off\n"
            f"[Match]\nName={channel}\n\n[CAN]\nBitRate={bitrate}\nRestartSec=100ms\n")


def can_oneshot(channel: str, bitrate: int) -> str:
    """A oneshot unit that brings ``channel`` up at ``bitrate`` [bit/s] with ``ip link``."""
    dev = f"sys-subsystem-net-devices-{channel}.device"
    return (f"[Unit]\nDescription=dualbeacon: bring up {channel} at {bitrate} bit/s\nBindsTo={dev}\nAfter={dev}\n\n"
            f"[Service]\nType=oneshot\nRemainAfterExit=yes\n"
            f"ExecStart=/usr/sbin/ip link set {channel} down\n"
            f"ExecStart=/usr/sbin/ip link set {channel} type can bitrate {bitrate} restart-ms 100\n"
            f"ExecStart=/usr/sbin/ip link set {channel} up\n\n[Install]\nWantedBy=multi-user.target\n")


def firmware_unit(sc: Scenario, source: pathlib.Path, robot: str, args: argparse.Namespace, channel: str,
                  after: str) -> str:
    """The firmware's service: Type=notify with a watchdog, restarted on failure, real-time, memory locked."""
    sec = ["--insecure"] if args.insecure else ["--keys", pathlib.Path(args.keys).resolve()]
    cmd = _q(args.python, "-m", "firmware_py", "--scenario", source, "--robot", robot, "--bus", f"socketcan:{channel}",
             *sec, "--rt-priority", args.rt_priority, "--cpus", args.cpus, "--mlock")
    user = f"User={args.user}\n" if args.user else ""
    dev = f"sys-subsystem-net-devices-{channel}.device"
    return (f"[Unit]\nDescription=dualbeacon firmware, car {robot} of fleet {sc.fleet}\n"
            f"Wants=network-online.target {after}\nAfter=network-online.target {dev} {after}\nBindsTo={dev}\n"
            f"StartLimitIntervalSec=60\nStartLimitBurst=10\n\n"
            f"[Service]\nType=notify\nNotifyAccess=main\nExecStart={cmd}\n{user}"
            # the control loop pings the watchdog; a hung loop gets SIGABRT, then a restart
            f"WatchdogSec={args.watchdog_s:g}s\nRestart=on-failure\nRestartSec=1s\nTimeoutStartSec=120s\n"
            f"TimeoutStopSec=5s\nKillSignal=SIGTERM\n"
            # the process starts at the lowest FIFO priority; the loop raises itself to --rt-priority once
            # its start-up is done (base/realtime.py: the start-up must not hold a CPU from other loops)
            f"CPUSchedulingPolicy=fifo\nCPUSchedulingPriority=1\nLimitRTPRIO={min(99, args.rt_priority + 1)}\n"
            f"CPUAffinity={args.cpus.replace(',', ' ')}\nLimitMEMLOCK=infinity\n"
            f"Environment=PYTHONUNBUFFERED=1\nStandardOutput=journal\nStandardError=journal\n"
            f"SyslogIdentifier=dualbeacon-firmware-{robot}\n\n[Install]\nWantedBy=multi-user.target\n")


def recorder_unit(sc: Scenario, source: pathlib.Path, robot: str, args: argparse.Namespace, channel: str) -> str:
    """The recorder's service (optional): CAN and Zenoh into ``--log-dir``, at normal priority."""
    dualbeacon = pathlib.Path(args.python).with_name("dualbeacon")
    sec = ["--insecure"] if args.insecure else ["--keys", pathlib.Path(args.keys).resolve()]
    cmd = _q(dualbeacon, "record", "--scenario", source, "--bus", f"socketcan:{channel}", *sec,
             "--out", pathlib.Path(args.log_dir) / f"{robot}.mcap")
    return (f"[Unit]\nDescription=dualbeacon recorder beside car {robot}\n"
            f"After=dualbeacon-firmware-{robot}.service\n\n"
            f"[Service]\nType=simple\nExecStart={cmd}\nRestart=on-failure\nRestartSec=2s\nKillSignal=SIGINT\n"
            f"StateDirectory=dualbeacon\nNice=5\nStandardOutput=journal\nStandardError=journal\n"
            f"SyslogIdentifier=dualbeacon-recorder-{robot}\n\n[Install]\nWantedBy=multi-user.target\n")


def units(sc: Scenario, source: pathlib.Path, args: argparse.Namespace) -> dict[str, tuple[str, str]]:
    """File name -> (kind ``unit`` or ``network``, text) of every file to write."""
    robot = args.robot
    if robot not in sc.robot_ids:
        raise ConfigError(sc.source, "robots", f"a robot with id {robot!r}", sc.robot_ids)
    channel = args.can or sc.can.get("channel") or "can0"
    bitrate = args.bitrate or sc.can.get("bitrate") or 500_000
    if not 1 <= args.rt_priority <= 98:
        raise ConfigError("command line", "--rt-priority", "1 to 98", args.rt_priority)
    if not args.watchdog_s > 0:
        raise ConfigError("command line", "--watchdog-s", "a positive number of seconds", args.watchdog_s)
    out: dict[str, tuple[str, str]] = {}
    if args.can_oneshot:
        can_name = f"dualbeacon-can-{channel}.service"
        out[can_name] = ("unit", can_oneshot(channel, bitrate))
        after = can_name
    else:
        out[f"80-dualbeacon-{channel}.network"] = ("network", network_file(channel, bitrate))
        after = "systemd-networkd.service"
    out[f"dualbeacon-firmware-{robot}.service"] = ("unit", firmware_unit(sc, source, robot, args, channel, after))
    if args.recorder:
        out[f"dualbeacon-recorder-{robot}.service"] = ("unit", recorder_unit(sc, source, robot, args, channel))
    return out


def main(args: argparse.Namespace) -> int:
    source = pathlib.Path(args.fleet).resolve()
    sc = load_scenario(source)
    files = units(sc, source, args)
    for name, (kind, text) in files.items():
        where = (SYSTEM_NETWORK if kind == "network" else SYSTEM_UNITS) if args.system else pathlib.Path(args.out)
        try:
            where.mkdir(parents=True, exist_ok=True)
            (where / name).write_text(text)
        except OSError as exc:
            raise ConfigError(str(where / name), "(file)", "a writable path", exc.strerror) from None
        print(f"wrote {where / name}")
    if args.system:
        print(f"now: systemctl daemon-reload && systemctl enable --now dualbeacon-firmware-{args.robot}.service"
              + ("" if args.can_oneshot else " (and systemctl enable --now systemd-networkd)"))
    return 0
