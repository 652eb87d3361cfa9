"""Test-session setup.

The whole test session runs inside a private network namespace when it can
(root + iproute2): nothing a test sends can reach the real network, and
python-can's ``udp_multicast`` is safe to use. Without it, tests that need
multicast skip with a line saying why.
"""
from __future__ import annotations

import os
import pathlib
import sys

import pytest

ROOT = pathlib.Path(__file__).resolve().parent.parent
if str(ROOT) not in sys.path:
    sys.path.insert(0, str(ROOT))

from hal import netns  # noqa: E402

NETNS_ERROR: str | None = None
if os.environ.get("DUALBEACON_TEST_NO_NETNS") != "1":
    try:
        netns.enter_private_netns()
    except Exception as exc:  # any failure just means multicast tests skip
        NETNS_ERROR = str(exc)
else:
    NETNS_ERROR = "DUALBEACON_TEST_NO_NETNS=1"

PRIVATE_NETNS = netns.in_private_netns()


def pytest_report_header(config: pytest.Config) -> str:
    if PRIVATE_NETNS:
        return "network: private namespace (loopback only, multicast routed to lo)"
    return f"network: host namespace; multicast tests will skip ({NETNS_ERROR})"


@pytest.fixture
def private_netns() -> None:
    """Skip unless the session runs in a private network namespace."""
    if not PRIVATE_NETNS:
        pytest.skip(f"needs a private network namespace: {NETNS_ERROR}")


@pytest.fixture(scope="session")
def repo_root() -> pathlib.Path:
    return ROOT
