"""Three "hosts" on one machine: network namespaces the test makes itself, joined pairwise by veths.

Shared by tests/test_netns_hosts.py (bare Zenoh cars) and tests/test_three_hosts.py (the whole stack).
Each host i has an address on the link to host j: ``addr(i, j, i)``; traffic never leaves these
namespaces. Needs root and iproute2.
"""
from __future__ import annotations

import os
import signal
import subprocess

#: the three links, each with its own /24: (1, 2) -> 10.x.12.0/24, ...
PAIRS = {(1, 2): 12, (2, 3): 23, (1, 3): 13}


def ip(*args: str) -> None:
    """Run ``ip ARGS``, raising on failure."""
    subprocess.run(["ip", *args], check=True, capture_output=True, text=True)


class ThreeHostMesh:
    """Namespaces ``<tag><letter>1..3`` and veths ``<tag><veth_letter>ij`` on 10.<octet>.<pair>.<host>/24.

    Parameters
    ----------
    ns_letter, veth_letter : str
        Name parts, so that two test modules' meshes never collide.
    octet : int
        Second octet of the links' addresses.
    lo_multicast : bool
        Also route 224.0.0.0/4 to each host's own loopback (udp_multicast CAN stays on that host).
    """

    def __init__(self, ns_letter: str, veth_letter: str, octet: int, lo_multicast: bool = False) -> None:
        self.tag = f"db{os.getpid() % 100000}"
        self.ns = {i: f"{self.tag}{ns_letter}{i}" for i in (1, 2, 3)}
        self._veth_letter = veth_letter
        self._octet = octet
        self._lo_multicast = lo_multicast
        self.made: list[str] = []
        self.procs: list[subprocess.Popen] = []

    def veth(self, i: int, j: int) -> str:
        """Host i's end of the link to host j."""
        return f"{self.tag}{self._veth_letter}{i}{j}"

    def addr(self, i: int, j: int, who: int) -> str:
        """Address of host ``who`` on the link between i and j."""
        return f"10.{self._octet}.{PAIRS[(min(i, j), max(i, j))]}.{who}"

    def build(self) -> None:
        for n in self.ns.values():
            ip("netns", "add", n)
            self.made.append(n)
            ip("-n", n, "link", "set", "lo", "up")
            if self._lo_multicast:
                ip("-n", n, "link", "set", "lo", "multicast", "on")
                ip("-n", n, "route", "add", "224.0.0.0/4", "dev", "lo")
        for (i, j) in PAIRS:
            a, b = self.veth(i, j), self.veth(j, i)
            ip("link", "add", a, "type", "veth", "peer", "name", b)
            ip("link", "set", a, "netns", self.ns[i])
            ip("link", "set", b, "netns", self.ns[j])
            ip("-n", self.ns[i], "addr", "add", self.addr(i, j, i) + "/24", "dev", a)
            ip("-n", self.ns[j], "addr", "add", self.addr(i, j, j) + "/24", "dev", b)
            ip("-n", self.ns[i], "link", "set", a, "up")
            ip("-n", self.ns[j], "link", "set", b, "up")

    def link(self, i: int, j: int, up: bool) -> None:
        """Set host i's end of the i-j link up or down (``ip link set ... down`` cuts the link)."""
        ip("-n", self.ns[i], "link", "set", self.veth(i, j), "up" if up else "down")

    def close(self) -> None:
        """Kill the processes started in the hosts (their process groups when they lead one), delete the hosts."""
        for p in self.procs:
            if p.poll() is None:
                try:
                    if os.getpgid(p.pid) == p.pid:
                        os.killpg(p.pid, signal.SIGKILL)
                    else:
                        p.kill()
                except ProcessLookupError:
                    pass
        for p in self.procs:
            try:
                p.wait(5)
            except subprocess.TimeoutExpired:
                pass
        for n in self.made:  # deleting a namespace deletes its veth ends
            subprocess.run(["ip", "netns", "del", n], capture_output=True)
