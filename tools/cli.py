"""The ``dualbeacon`` command: one subcommand per module, imported only when chosen.

Each command module exposes ``add_arguments(parser)`` and ``main(args) -> int``.
"""
from __future__ import annotations

import argparse
import importlib
import sys

from tools import single_threaded_blas

single_threaded_blas()  # before any command imports numpy

from base.errors import DualbeaconError  # noqa: E402

#: subcommand -> (module, one-line help). Modules are imported only when their command runs.
COMMANDS: dict[str, tuple[str, str]] = {
    "sim": ("tools.cmd_sim", "run a scenario in-process on a simulated clock"),
    "sweep": ("tools.sweep", "run a scenario over a grid of changes (local cores or a Dask cluster); one row a run"),
    "sitl": ("tools.cmd_sitl", "multi-process software-in-the-loop run over CAN + Zenoh"),
    "firmware": ("firmware_py.firmware", "one car's firmware process"),
    "plant": ("sim_plant.plant_process", "the plant process: physics + emulated CAN nodes"),
    "remote": ("tools.cmd_remote", "publish the remote-control reference over Zenoh"),
    "record": ("tools.record", "record CAN + Zenoh traffic to MCAP"),
    "replay": ("tools.replay", "replay a log onto a bus, or re-simulate the firmware on it"),
    "report": ("tools.report", "print the paper's claims beside a run's measured figures"),
    "log": ("tools.cmd_log", "log utilities: recover, export, info"),
    "vcan": ("tools.vcan", "bring up vcan0, or run the SocketCAN suite in a QEMU guest"),
    "car-install": ("tools.car_install", "systemd units that run one car's firmware as a service"),
    "keys": ("tools.keys", "fleet credentials: CA, certificates, signing keys, revocation"),
}


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(prog="dualbeacon", description=__doc__.splitlines()[0])
    sub = parser.add_subparsers(dest="command", metavar="COMMAND")
    sub.required = True
    chosen = next((a for a in sys.argv[1:] if not a.startswith("-")), None)
    for name, (module, help_) in COMMANDS.items():
        p = sub.add_parser(name, help=help_, description=help_)
        if name == chosen:
            importlib.import_module(module).add_arguments(p)
            p.set_defaults(_module=module)
    return parser


def main(argv: list[str] | None = None) -> int:
    if argv is not None:
        sys.argv = [sys.argv[0], *argv]
    args = build_parser().parse_args()
    try:
        return int(importlib.import_module(args._module).main(args) or 0)
    except DualbeaconError as exc:
        print(f"dualbeacon {args.command}: error: {exc}", file=sys.stderr)
        return exc.exit_code
    except KeyboardInterrupt:
        print(f"dualbeacon {args.command}: interrupted", file=sys.stderr)
        return 130


if __name__ == "__main__":
    sys.exit(main())
