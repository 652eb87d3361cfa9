"""Command-line tools: CLI, launcher, recorder, replay and report."""
from __future__ import annotations

import os


def single_threaded_blas() -> None:
    """Ask OpenBLAS (numpy's and scipy's) for one thread, unless ``OPENBLAS_NUM_THREADS`` is set already.

    The control core's matrices are a few rows each; OpenBLAS's second thread only spin-waits after
    each product, costing CPU for no wall time. It must run before numpy is first imported; the
    launcher's children inherit it through the environment.
    """
    os.environ.setdefault("OPENBLAS_NUM_THREADS", "1")
