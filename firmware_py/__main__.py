"""``python -m firmware_py``: one car's firmware process, the ``dualbeacon firmware`` command without the
desktop CLI (a car installs only the bottom package, ``hal``, ``comms`` and ``firmware_py``)."""
from __future__ import annotations

import argparse
import os
import sys

# one OpenBLAS thread, before numpy is first imported (as the dualbeacon CLI asks): the core's matrices
# are a few rows each, and a second thread only spin-waits
os.environ.setdefault("OPENBLAS_NUM_THREADS", "1")

from base.errors import DualbeaconError  # noqa: E402
from firmware_py import firmware  # noqa: E402


def main(argv: list[str] | None = None) -> int:
    """Parse ``argv`` (default: the command line) with :func:`firmware.add_arguments` and run the firmware.

    Returns
    -------
    int
        The process's exit code: the firmware's, or the error's ``exit_code`` for a
        :class:`base.errors.DualbeaconError` (printed as one line), 130 on Ctrl-C.
    """
    parser = argparse.ArgumentParser(prog="python -m firmware_py", description=firmware.__doc__.splitlines()[0])
    firmware.add_arguments(parser)
    args = parser.parse_args(argv)
    try:
        return int(firmware.main(args) or 0)
    except DualbeaconError as exc:
        print(f"firmware {args.robot}: error: {exc}", file=sys.stderr)
        return exc.exit_code
    except KeyboardInterrupt:
        print(f"firmware {args.robot}: interrupted", file=sys.stderr)
        return 130


if __name__ == "__main__":
    sys.exit(main())
