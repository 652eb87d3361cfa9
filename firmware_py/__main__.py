"""``python -m firmware_py``: one car's firmware process, as ``dualbeacon firmware`` runs it.

A car's install (``pip install '.[car]'`` of a tree with only base/, hal/, comms/ and firmware_py/)
has no desktop tools, so this is how it starts its firmware (also as ``dualbeacon-firmware``).
"""
from __future__ import annotations

import argparse
import os
import sys

# the core's matrices are a few rows each: OpenBLAS's extra threads would only spin (before numpy loads)
os.environ.setdefault("OPENBLAS_NUM_THREADS", "1")

from base.errors import DualbeaconError  # noqa: E402
from firmware_py import firmware  # noqa: E402


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(prog="dualbeacon-firmware", description=(firmware.__doc__ or "").splitlines()[0])
    firmware.add_arguments(p)
    args = p.parse_args(argv)
    try:
        return firmware.main(args)
    except DualbeaconError as exc:
        print(f"dualbeacon-firmware: error: {exc}", file=sys.stderr)
        return exc.exit_code


if __name__ == "__main__":
    sys.exit(main())
