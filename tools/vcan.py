"""``dualbeacon vcan``: bring up ``vcan0``, or run the SocketCAN suite on a real ``vcan0``.

``dualbeacon vcan up [--name vcan0]``
    On a Linux machine whose kernel has SocketCAN: loads ``vcan`` and brings the
    interface up (as root), or prints exactly what to run with ``sudo``.
``dualbeacon vcan test [--timeout 280] [--keep] [--only bus|sitl|safety]``
    Runs the steps of :mod:`tools.vcan_guest.runner` on a real ``vcan0``: on the
    host when its kernel has one, else in a QEMU guest (TCG) booted from the
    Debian stock kernel with a tiny busybox initramfs and the host's root shared
    read-only over 9p. Prints a per-step report; exit 0 only if every step passed.
``dualbeacon vcan smoke [--timeout 60]``
    Boots the guest just far enough to make ``vcan0`` and import the project's
    dependencies (what ``tests/test_vcan_vm.py`` runs in ``make test``).

See ``docs/vcan.md``.
"""
from __future__ import annotations

import argparse
import gzip
import json
import os
import pathlib
import re
import shutil
import socket
import subprocess
import sys
import tempfile
import threading
import time
from dataclasses import dataclass, field

from base.errors import ConfigError, DualbeaconError, EnvironmentUnavailable

CHECKOUT = pathlib.Path(__file__).resolve().parent.parent
GUEST_DIR = pathlib.Path(__file__).resolve().parent / "vcan_guest"
STEPS = ("bus", "safety", "sitl")
#: modules the guest needs, loaded in the initramfs with their dependencies
GUEST_MODULES = ("virtio_pci", "9pnet_virtio", "9p", "overlay", "can", "can_raw", "vcan")
PACKAGES = "qemu-system-x86 linux-image-amd64 busybox-static can-utils"
INSTALL_HINT = f"apt-get install {PACKAGES}; then run make test-vcan"
ARPHRD_CAN = 280
#: the whole VM stage's budget in CI: reported against, not enforced (a timing assertion
#: on a shared machine would make CI flaky); a quiet 2-core machine here takes about 190 s.
BUDGET_S = 300.0
#: the guest is killed (and the run fails, saying so) after this long: a hang bound, not a budget
DEFAULT_TIMEOUT_S = 480.0
QEMU = "qemu-system-x86_64"


class VcanTestFailed(DualbeaconError):
    """A step of the vcan suite failed, or the guest did not finish."""


# ---------------------------------------------------------------------------
# the host: does it have SocketCAN / vcan0 itself?
# ---------------------------------------------------------------------------
def interface_is_can(name: str) -> bool:
    """True when ``/sys/class/net/<name>`` exists and is a CAN interface."""
    try:
        return int(pathlib.Path(f"/sys/class/net/{name}/type").read_text()) == ARPHRD_CAN
    except (OSError, ValueError):
        return False


def interface_is_up(name: str) -> bool:
    try:
        flags = int(pathlib.Path(f"/sys/class/net/{name}/flags").read_text(), 16)
    except (OSError, ValueError):
        return False
    return bool(flags & 0x1)  # IFF_UP


def kernel_can_reason() -> str | None:
    """Why this kernel cannot have SocketCAN, or None when it can (or might, with modprobe)."""
    try:
        s = socket.socket(socket.AF_CAN, socket.SOCK_RAW, socket.CAN_RAW)
        s.close()
        return None
    except (OSError, AttributeError) as exc:
        release = os.uname().release
        if any(pathlib.Path(f"/lib/modules/{release}").rglob("vcan.ko*")):
            return None  # the module is there, modprobe vcan will make AF_CAN work
        return (f"this kernel ({release}) has no SocketCAN: AF_CAN socket failed ({exc}) "
                f"and /lib/modules/{release} has no vcan module")


def bring_up_commands(name: str) -> list[list[str]]:
    return [["modprobe", "vcan"], ["ip", "link", "add", "dev", name, "type", "vcan"],
            ["ip", "link", "set", "up", name]]


def bring_up(name: str, quiet: bool = False) -> None:
    """Make ``name`` a vcan interface that is up.

    Raises
    ------
    EnvironmentUnavailable
        No SocketCAN in this kernel, not root (the message says what to run with
        sudo), or a command failed.
    """
    if interface_is_can(name) and interface_is_up(name):
        if not quiet:
            print(f"{name} is already up")
        return
    reason = kernel_can_reason()
    if reason:
        raise EnvironmentUnavailable(f"{reason}; {name} cannot exist here. "
                                     f"Run `dualbeacon vcan test` to run the SocketCAN suite in a QEMU guest")
    cmds = bring_up_commands(name)
    if interface_is_can(name):
        cmds = cmds[2:]
    if os.geteuid() != 0:
        line = " && ".join("sudo " + " ".join(c) for c in cmds)
        raise EnvironmentUnavailable(f"bringing up {name} needs root; run: {line}")
    for c in cmds:
        if c[0] == "modprobe" and shutil.which("modprobe") is None:
            continue  # vcan may be built in
        if not quiet:
            print("+ " + " ".join(c))
        r = subprocess.run(c, capture_output=True, text=True)
        if r.returncode != 0:
            raise EnvironmentUnavailable(f"`{' '.join(c)}` failed: {(r.stderr or r.stdout).strip()}")
    if not interface_is_up(name):
        raise EnvironmentUnavailable(f"{name} is still not up after {' ; '.join(' '.join(c) for c in cmds)}")
    if not quiet:
        print(f"{name} is up; try: candump {name}  (and `dualbeacon sitl SCENARIO --bus socketcan:{name}`)")


# ---------------------------------------------------------------------------
# the guest: kernel, modules, initramfs
# ---------------------------------------------------------------------------
@dataclass
class Kernel:
    """A kernel image with its module tree."""

    release: str
    image: pathlib.Path
    modules: pathlib.Path


def find_kernel() -> Kernel:
    """The newest ``/boot/vmlinuz-<ver>`` whose ``/lib/modules/<ver>`` has the CAN modules."""
    found = []
    for image in pathlib.Path("/boot").glob("vmlinuz-*"):
        release = image.name[len("vmlinuz-"):]
        mods = pathlib.Path("/lib/modules") / release
        if (mods / "modules.dep").exists() and any((mods / "kernel/drivers/net/can").glob("vcan.ko*")):
            found.append(Kernel(release, image, mods))
    if not found:
        raise EnvironmentUnavailable(f"no /boot/vmlinuz-* with CAN modules in /lib/modules: {INSTALL_HINT}")
    return sorted(found, key=lambda k: _version_key(k.release))[-1]


def _version_key(release: str) -> list:
    return [int(p) if p.isdigit() else p for p in re.split(r"[.\-+]", release)]


def module_closure(modules_dir: pathlib.Path, names: tuple[str, ...] = GUEST_MODULES) -> list[str]:
    """Module files (relative to ``modules_dir``) for ``names`` and their dependencies, in load order.

    Reads ``modules.dep`` (what ``modprobe --show-depends`` reads), so the host
    needs no kmod.
    """
    deps: dict[str, list[str]] = {}
    by_name: dict[str, str] = {}
    for line in (modules_dir / "modules.dep").read_text().splitlines():
        if ":" not in line:
            continue
        path, rest = line.split(":", 1)
        deps[path] = rest.split()
        by_name[_modname(path)] = path
    order: list[str] = []

    def visit(path: str, stack: tuple[str, ...] = ()) -> None:
        if path in order or path in stack:
            return
        for d in deps.get(path, []):
            visit(d, stack + (path,))
        order.append(path)

    for n in names:
        key = n.replace("-", "_")
        if key not in by_name:
            builtin = (modules_dir / "modules.builtin").read_text() if (modules_dir / "modules.builtin").exists() else ""
            if any(_modname(p) == key for p in builtin.split()):
                continue  # built into the kernel
            raise EnvironmentUnavailable(f"module {n} not in {modules_dir}/modules.dep: {INSTALL_HINT}")
        visit(by_name[key])
    return order


def _modname(path: str) -> str:
    base = path.rsplit("/", 1)[-1]
    base = re.sub(r"\.ko(\.(xz|zst|gz))?$", "", base)
    return base.replace("-", "_")


def find_busybox() -> pathlib.Path:
    """A statically linked busybox (``busybox-static``)."""
    for cand in ("/bin/busybox", "/usr/bin/busybox", shutil.which("busybox") or ""):
        p = pathlib.Path(cand) if cand else None
        if p and p.exists() and is_static_elf(p):
            return p
    raise EnvironmentUnavailable(f"no statically linked busybox: {INSTALL_HINT}")


def is_static_elf(path: pathlib.Path) -> bool:
    """True for a 64-bit little-endian ELF without a PT_INTERP program header."""
    try:
        with open(path, "rb") as f:
            head = f.read(64)
            if head[:4] != b"\x7fELF" or head[4] != 2 or head[5] != 1:
                return False
            phoff = int.from_bytes(head[0x20:0x28], "little")
            phentsize = int.from_bytes(head[0x36:0x38], "little")
            phnum = int.from_bytes(head[0x38:0x3A], "little")
            f.seek(phoff)
            table = f.read(phentsize * phnum)
    except OSError:
        return False
    return all(int.from_bytes(table[i:i + 4], "little") != 3 for i in range(0, len(table), phentsize))


class Cpio:
    """Writer of a ``newc`` cpio archive (the initramfs format), so the host needs no cpio."""

    def __init__(self) -> None:
        self.parts: list[bytes] = []
        self.ino = 1

    def _entry(self, name: str, mode: int, data: bytes = b"", rdev: tuple[int, int] = (0, 0)) -> None:
        fields = [self.ino, mode, 0, 0, 1, 0, len(data), 0, 0, rdev[0], rdev[1], len(name) + 1, 0]
        self.ino += 1
        header = b"070701" + b"".join(b"%08X" % v for v in fields)
        blob = header + name.encode() + b"\0"
        blob += b"\0" * (-len(blob) % 4)
        blob += data + b"\0" * (-len(data) % 4)
        self.parts.append(blob)

    def dir(self, name: str) -> None:
        self._entry(name, 0o040755)

    def file(self, name: str, data: bytes, mode: int = 0o644) -> None:
        self._entry(name, 0o100000 | mode, data)

    def chardev(self, name: str, major: int, minor: int) -> None:
        self._entry(name, 0o020600, rdev=(major, minor))

    def bytes(self) -> bytes:
        self.ino = 0
        self._entry("TRAILER!!!", 0)
        return b"".join(self.parts)


def build_initramfs(dest: pathlib.Path, kernel: Kernel) -> pathlib.Path:
    """Write ``dest/initramfs.cpio.gz``: busybox, the guest modules and ``/init``."""
    mods = module_closure(kernel.modules)
    c = Cpio()
    for d in ("bin", "dev", "proc", "sys", "lib", "lib/modules", "host", "rw", "newroot"):
        c.dir(d)
    c.chardev("dev/console", 5, 1)
    c.chardev("dev/null", 1, 3)
    c.file("bin/busybox", find_busybox().read_bytes(), 0o755)
    c.file("init", (GUEST_DIR / "init").read_bytes(), 0o755)
    made = set()
    for m in mods:
        parts = m.split("/")
        for i in range(1, len(parts)):
            d = "lib/modules/" + "/".join(parts[:i])
            if d not in made:
                c.dir(d)
                made.add(d)
        c.file("lib/modules/" + m, (kernel.modules / m).read_bytes())
    c.file("modules.order", ("\n".join(mods) + "\n").encode())
    out = dest / "initramfs.cpio.gz"
    out.write_bytes(gzip.compress(c.bytes(), compresslevel=1))
    return out


def missing_prerequisites() -> list[str]:
    """What the VM path lacks on this machine (empty when it can run)."""
    missing = []
    if shutil.which(QEMU) is None:
        missing.append(QEMU)
    if not list(pathlib.Path("/boot").glob("vmlinuz-*")):
        missing.append("/boot/vmlinuz-*")
    else:
        try:
            find_kernel()
        except EnvironmentUnavailable:
            missing.append("a kernel with CAN modules (linux-image-amd64)")
    try:
        find_busybox()
    except EnvironmentUnavailable:
        missing.append("static busybox")
    for tool in ("candump", "cansend"):
        if shutil.which(tool) is None:
            missing.append(tool)
    return missing


# ---------------------------------------------------------------------------
# running the guest
# ---------------------------------------------------------------------------
@dataclass
class GuestRun:
    """What came back from a guest: its results document and serial log."""

    workdir: pathlib.Path
    results: dict | None
    serial: str
    timed_out: bool
    exit_code: int | None
    boot_s: float | None = None
    wall_s: float = 0.0
    markers: dict[str, float] = field(default_factory=dict)


def _check_path(p: pathlib.Path | str, what: str) -> str:
    s = str(p)
    if re.search(r"\s", s) or '"' in s:
        raise ConfigError(s, what, "a path without whitespace or quotes (it goes on the guest kernel command line)")
    return s


def venv_python() -> pathlib.Path:
    """The checkout's virtual-environment Python (the one running this, normally)."""
    cand = CHECKOUT / ".venv" / "bin" / "python"
    if cand.exists():
        return cand
    return pathlib.Path(sys.executable)


def qemu_command(kernel: Kernel, initrd: pathlib.Path, results: pathlib.Path, mode: str,
                 python: pathlib.Path, memory_mb: int = 1024, smp: int = 2) -> list[str]:
    """The QEMU command line of the guest (TCG, no network, two 9p shares)."""
    append = " ".join([
        "console=ttyS0", "panic=1", "loglevel=4", "quiet", "mitigations=off", "tsc=reliable",
        f"dualbeacon.checkout={_check_path(CHECKOUT, 'checkout')}",
        f"dualbeacon.python={_check_path(python, 'python')}",
        f"dualbeacon.mode={mode}",
    ])
    return [
        QEMU, "-accel", "tcg", "-cpu", "max", "-smp", str(smp), "-m", str(memory_mb),
        "-nographic", "-nic", "none", "-no-reboot", "-monitor", "none",
        "-kernel", str(kernel.image), "-initrd", str(initrd), "-append", append,
        "-virtfs", "local,path=/,mount_tag=hostroot,security_model=none,readonly=on,multidevs=remap",
        "-virtfs", f"local,path={_check_path(results, 'results')},mount_tag=results,security_model=none",
    ]


def run_guest(mode: str, timeout: float, config: dict, keep: bool, echo: bool = True,
              workdir: pathlib.Path | None = None) -> GuestRun:
    """Build the initramfs, boot the guest, wait for it (killing it at ``timeout``)."""
    kernel = find_kernel()
    t0 = time.monotonic()
    work = workdir or pathlib.Path(tempfile.mkdtemp(prefix="dualbeacon-vcan-vm-"))
    results = work / "results"
    results.mkdir(parents=True, exist_ok=True)
    initrd = build_initramfs(work, kernel)
    # The guest's runner stops its work this long after boot, leaving time to report and power
    # off. Guest uptime lags QEMU's start by the BIOS and kernel loading: 3 s on a quiet
    # machine, up to 12 s measured on a loaded one.
    config = dict(config, deadline_s=max(10.0, timeout - 30.0), deadline_is_uptime=True)
    (results / "config.json").write_text(json.dumps(config, indent=2))
    cmd = qemu_command(kernel, initrd, results, mode, venv_python())
    (work / "qemu-command.txt").write_text(" ".join(f"'{a}'" if " " in a else a for a in cmd) + "\n")
    serial_path = work / "serial.log"
    markers: dict[str, float] = {}
    lines: list[str] = []
    with open(serial_path, "w") as serial:
        proc = subprocess.Popen(cmd, stdin=subprocess.DEVNULL, stdout=subprocess.PIPE, stderr=subprocess.STDOUT,
                                start_new_session=True)

        def pump() -> None:
            assert proc.stdout is not None
            for raw in iter(proc.stdout.readline, b""):
                line = raw.decode(errors="replace").rstrip("\r\n")
                serial.write(line + "\n")
                serial.flush()
                lines.append(line)
                now = round(time.monotonic() - t0, 2)
                for tag in ("VCAN-INIT: switch_root", "VCAN-STAGE2: vcan0 up", "VCAN-DONE", "VCAN-STEP-START"):
                    if line.startswith(tag):
                        key = tag if tag != "VCAN-STEP-START" else "start " + line.split()[1]
                        markers.setdefault(key, now)
                if echo and (line.startswith("VCAN-") or "Kernel panic" in line or "Traceback" in line):
                    print(f"  guest {now:6.1f}s | {line[:200]}", flush=True)

        reader = threading.Thread(target=pump, daemon=True)
        reader.start()
        timed_out = False
        try:
            rc: int | None = proc.wait(timeout=timeout)
        except subprocess.TimeoutExpired:
            timed_out = True
            proc.kill()
            proc.wait()
            rc = None
        reader.join(timeout=5)
    wall = time.monotonic() - t0
    res_path = results / "results.json"
    doc = None
    if res_path.exists():
        try:
            doc = json.loads(res_path.read_text())
        except ValueError:
            doc = None
    run = GuestRun(work, doc, "\n".join(lines), timed_out, rc, markers.get("VCAN-STAGE2: vcan0 up"), wall, markers)
    return run


def run_on_host(mode: str, config: dict) -> GuestRun:
    """Run the runner directly on this machine's own ``vcan0``."""
    work = pathlib.Path(tempfile.mkdtemp(prefix="dualbeacon-vcan-host-"))
    results = work / "results"
    results.mkdir()
    (results / "config.json").write_text(json.dumps(config, indent=2))
    t0 = time.monotonic()
    py = str(venv_python())
    rc = subprocess.call([py, str(GUEST_DIR / "runner.py"), "--mode", mode, "--results", str(results),
                          "--checkout", str(CHECKOUT), "--python", py], cwd=CHECKOUT)
    doc = json.loads((results / "results.json").read_text()) if (results / "results.json").exists() else None
    return GuestRun(work, doc, "", False, rc, None, time.monotonic() - t0)


def host_reference_sim(work: pathlib.Path, config: dict) -> dict:
    """Run ``dualbeacon sim`` on the host for the sitl step's comparison (fast here, slow under TCG)."""
    py = str(venv_python())
    help_ = subprocess.run([py, "-m", "tools.cli", "sitl", "--help"], cwd=CHECKOUT, capture_output=True)
    if help_.returncode != 0:
        return {"ran": False, "why": "dualbeacon sitl not available; the guest reports it"}
    out = work / "results" / "sim"
    # The run also fills a numba cache for a generic x86-64 CPU, which the guest (TCG, another
    # CPU model) can load: compiling the jitted core costs ~2 minutes under TCG, loading it seconds.
    cache = work / "results" / "numba-cache"
    env = dict(os.environ, NUMBA_CACHE_DIR=str(cache), NUMBA_CPU_NAME="generic")
    t = time.monotonic()
    try:
        r = subprocess.run([py, "-m", "tools.cli", "sim", str(CHECKOUT / config["scenario"]), "--out", str(out),
                            "--duration", f"{config['duration_s']:g}", "--no-figures", "--quiet"],
                           cwd=CHECKOUT, capture_output=True, text=True, timeout=120, env=env)
    except subprocess.TimeoutExpired:
        return {"ran": False, "why": "dualbeacon sim took over 120 s on the host; the guest runs it itself"}
    (work / "results" / "sim-host.log").write_text(r.stdout + r.stderr)
    if r.returncode == 0 and (out / "run.mcap").exists():
        config["sim_ref"] = "/vcan_results/sim"  # as the guest sees it
        if cache.is_dir():
            config["numba_cache"] = "/vcan_results/numba-cache"
        return {"ran": True, "seconds": round(time.monotonic() - t, 2)}
    return {"ran": False, "why": f"dualbeacon sim exit {r.returncode}; the guest runs it itself"}


def report(run: GuestRun, where: str, expected: tuple[str, ...]) -> bool:
    """Print the per-step report; True when every expected step ran and passed."""
    steps = (run.results or {}).get("steps", [])
    done = {s["name"] for s in steps}
    print(f"\nvcan suite on a real vcan0 ({where}, kernel {(run.results or {}).get('kernel', '?')}):")
    ok = True
    for s in steps:
        ok &= bool(s["ok"])
        print(f"  {'PASS' if s['ok'] else 'FAIL'}  {s['name']:<7} {s['seconds']:6.1f}s  {s['detail']}")
    for name in expected:
        if name not in done:
            ok = False
            why = ("guest killed at the timeout before it ran" if run.timed_out
                   else "did not run (the runner stopped early)")
            print(f"  FAIL  {name:<7}    --    {why}")
    if run.timed_out:
        print(f"  FAIL  the guest did not finish within the timeout: killed after {run.wall_s:.0f} s")
    elif run.results is None:
        ok = False
        print("  FAIL  no results.json came back from the guest")
    timing = f"  total {run.wall_s:.1f}s"
    if run.boot_s is not None:
        timing += f"; boot to vcan0 up {run.boot_s:.1f}s"
    if where.startswith("QEMU"):
        timing += (f" (within the {BUDGET_S:.0f} s budget of the VM stage)" if run.wall_s <= BUDGET_S else
                   f" - OVER the {BUDGET_S:.0f} s budget of the VM stage (a loaded machine? see docs/vcan.md)")
    print(timing)
    if not ok and run.serial:
        tail = [ln for ln in run.serial.splitlines() if ln.strip()][-15:]
        print("  last serial lines:\n" + "\n".join("    " + ln[:200] for ln in tail))
    return ok and not run.timed_out


# ---------------------------------------------------------------------------
# the command
# ---------------------------------------------------------------------------
def add_arguments(parser: argparse.ArgumentParser) -> None:
    sub = parser.add_subparsers(dest="vcan_action", metavar="ACTION")
    sub.required = True
    up = sub.add_parser("up", help="bring up a vcan interface on this machine")
    up.add_argument("--name", default="vcan0", help="interface name (default vcan0)")
    t = sub.add_parser("test", help="run the SocketCAN suite on a real vcan0 (this host or a QEMU guest)")
    t.add_argument("--timeout", type=float, default=DEFAULT_TIMEOUT_S,
                   help="kill the guest after this many seconds (default %(default)s)")
    t.add_argument("--keep", action="store_true", help="keep the work dir (initramfs, serial log, results)")
    t.add_argument("--only", action="append", choices=STEPS, help="run only this step (repeatable)")
    t.add_argument("--scenario", default="scenarios/paper/first_order_undirected.yaml",
                   help="scenario of the sitl step, relative to the checkout")
    t.add_argument("--duration", type=float, default=3.0,
                   help="simulated seconds of the sitl step (default %(default)s: the default scenario's "
                        "formation spread shrinks from 3.5 m to 0.7 m in 3 s)")
    t.add_argument("--converge-ratio", type=float, default=0.5,
                   help="the sitl step's formation spread must shrink to this fraction (default %(default)s)")
    t.add_argument("--vm", action="store_true", help="use the QEMU guest even if this host has vcan0")
    s = sub.add_parser("smoke", help="boot the guest, make vcan0, import the dependencies, power off")
    s.add_argument("--timeout", type=float, default=60.0)
    s.add_argument("--keep", action="store_true")


def _host_vcan_usable() -> bool:
    if interface_is_can("vcan0") and interface_is_up("vcan0"):
        return True
    if kernel_can_reason() is None and os.geteuid() == 0:
        try:
            bring_up("vcan0", quiet=True)
            return True
        except EnvironmentUnavailable:
            return False
    return False


def main(args: argparse.Namespace) -> int:
    if args.vcan_action == "up":
        bring_up(args.name)
        return 0
    mode = "smoke" if args.vcan_action == "smoke" else "test"
    only = tuple(dict.fromkeys(args.only)) if getattr(args, "only", None) else (STEPS if mode == "test" else ())
    config = {"only": list(only), "deadline_s": max(20.0, args.timeout - 25.0)}
    if mode == "test":
        config.update({"scenario": args.scenario, "duration_s": args.duration,
                       "converge_ratio": args.converge_ratio})
    else:
        config["imports"] = ["can"]  # keep the smoke short: python-can for the round trip only
    expected = ("setup", *only)
    if not getattr(args, "vm", False) and mode == "test" and _host_vcan_usable():
        run = run_on_host(mode, config)
        ok = report(run, "this host", expected)
        print(f"  results: {run.workdir}")
        if not ok:
            raise VcanTestFailed("vcan suite failed (see the report above)")
        return 0
    missing = missing_prerequisites()
    if missing:
        raise EnvironmentUnavailable(f"the vcan VM needs {', '.join(missing)}: {INSTALL_HINT}")
    t0 = time.monotonic()
    work = pathlib.Path(tempfile.mkdtemp(prefix="dualbeacon-vcan-vm-"))
    (work / "results").mkdir()
    if mode == "test" and "sitl" in only:
        ref = host_reference_sim(work, config)
        print(f"reference `dualbeacon sim` on the host: "
              + (f"{ref['seconds']} s" if ref.get("ran") else ref.get("why", "not run")), flush=True)
    kernel = find_kernel()
    # --timeout bounds the whole command: the guest gets what the host-side preparation left.
    guest_timeout = max(30.0, args.timeout - (time.monotonic() - t0))
    print(f"booting {QEMU} (TCG) with {kernel.image.name}; guest timeout {guest_timeout:.0f} s; work dir {work}",
          flush=True)
    run = run_guest(mode, guest_timeout, config, args.keep, workdir=work)
    ok = report(run, f"QEMU guest, {mode}", expected)
    keep = args.keep or not ok
    if keep:
        print(f"  kept {work} (serial.log, results/, qemu-command.txt, initramfs.cpio.gz)")
    else:
        shutil.rmtree(work, ignore_errors=True)
    if not ok:
        raise VcanTestFailed("vcan suite failed (see the report above)" if not run.timed_out
                             else f"the guest did not finish within {guest_timeout:.0f} s and was killed")
    return 0
