"""The real-vcan0 machinery of ``make test-vcan`` (``tools/vcan.py``, ``tools/vcan_guest/``).

* Pure parts, always run: the initramfs cpio writer, the module dependency
  closure, the static-ELF check, the capture decoding and trajectory
  comparison of the ``sitl`` step, the report of a guest killed at its timeout,
  and ``dualbeacon vcan up`` on a kernel without SocketCAN.
* A quick VM smoke (``dualbeacon vcan smoke``): build the initramfs, boot the
  guest, load can/can_raw/vcan, make vcan0, import the project's dependencies
  and do a socketcan round trip. It needs qemu, the stock kernel, a static
  busybox and can-utils; without them it skips with one line saying what to
  install. The full suite is ``make test-vcan``.
"""
from __future__ import annotations

import gzip
import json
import pathlib
import shutil
import subprocess
import sys
import time

import pytest

from tools import vcan
from tools.vcan_guest import runner

ROOT = pathlib.Path(__file__).resolve().parent.parent
SKIP_LINE = ("vcan VM tests need: apt-get install qemu-system-x86 linux-image-amd64 busybox-static can-utils; "
             "then run make test-vcan")
MISSING = vcan.missing_prerequisites()
needs_vm = pytest.mark.skipif(bool(MISSING), reason=f"{SKIP_LINE} (missing: {', '.join(MISSING)})")


# ---------------------------------------------------------------- initramfs pieces
def _read_newc(blob: bytes) -> dict[str, tuple[int, bytes, tuple[int, int]]]:
    """A minimal newc reader (independent of the writer): name -> (mode, data, (rdevmajor, rdevminor))."""
    out, pos = {}, 0
    while True:
        assert blob[pos:pos + 6] == b"070701", f"bad magic at {pos}"
        f = [int(blob[pos + 6 + 8 * i: pos + 14 + 8 * i], 16) for i in range(13)]
        namesize, filesize, mode = f[11], f[6], f[1]
        name_start = pos + 110
        name = blob[name_start:name_start + namesize - 1].decode()
        data_start = name_start + namesize
        data_start += -data_start % 4
        data = blob[data_start:data_start + filesize]
        pos = data_start + filesize
        pos += -pos % 4
        if name == "TRAILER!!!":
            return out
        out[name] = (mode, data, (f[9], f[10]))


def test_cpio_writer_round_trips() -> None:
    c = vcan.Cpio()
    c.dir("bin")
    c.file("bin/x", b"hello", 0o755)
    c.file("odd", b"abc")
    c.chardev("dev/console", 5, 1)
    entries = _read_newc(c.bytes())
    assert entries["bin"][0] == 0o040755
    assert entries["bin/x"] == (0o100755, b"hello", (0, 0))
    assert entries["odd"][1] == b"abc"
    assert entries["dev/console"][0] == 0o020600 and entries["dev/console"][2] == (5, 1)


def test_cpio_matches_gnu_cpio_when_present(tmp_path: pathlib.Path) -> None:
    if shutil.which("cpio") is None:
        pytest.skip("GNU cpio not installed (only used to cross-check the writer)")
    c = vcan.Cpio()
    c.dir("d")
    c.file("d/f", b"payload\n")
    (tmp_path / "a.cpio").write_bytes(c.bytes())
    r = subprocess.run(["cpio", "-idm", "--quiet"], stdin=open(tmp_path / "a.cpio", "rb"), cwd=tmp_path,
                       capture_output=True)
    assert r.returncode == 0, r.stderr
    assert (tmp_path / "d/f").read_bytes() == b"payload\n"


def test_module_closure_orders_dependencies_first(tmp_path: pathlib.Path) -> None:
    (tmp_path / "modules.dep").write_text(
        "kernel/net/can/can-raw.ko: kernel/net/can/can.ko\n"
        "kernel/net/can/can.ko:\n"
        "kernel/drivers/net/can/vcan.ko: kernel/drivers/net/can/dev/can-dev.ko\n"
        "kernel/drivers/net/can/dev/can-dev.ko:\n"
        "kernel/fs/9p/9p.ko: kernel/net/9p/9pnet.ko kernel/fs/netfs/netfs.ko\n"
        "kernel/net/9p/9pnet.ko:\n"
        "kernel/fs/netfs/netfs.ko:\n")
    (tmp_path / "modules.builtin").write_text("kernel/fs/overlayfs/overlay.ko\n")
    order = vcan.module_closure(tmp_path, ("can_raw", "vcan", "9p", "overlay"))
    assert order.index("kernel/net/can/can.ko") < order.index("kernel/net/can/can-raw.ko")
    assert order.index("kernel/drivers/net/can/dev/can-dev.ko") < order.index("kernel/drivers/net/can/vcan.ko")
    assert order[-1] == "kernel/fs/9p/9p.ko" and len(order) == len(set(order)) == 7
    with pytest.raises(vcan.EnvironmentUnavailable):
        vcan.module_closure(tmp_path, ("nosuchmod",))


def test_static_elf_check() -> None:
    assert not vcan.is_static_elf(pathlib.Path(sys.executable).resolve())  # CPython is dynamic
    assert not vcan.is_static_elf(ROOT / "pyproject.toml")


# ---------------------------------------------------------------- the sitl step's checks
def _runner(tmp_path: pathlib.Path) -> runner.Runner:
    res = tmp_path / "results"
    res.mkdir()
    r = runner.Runner(ROOT, sys.executable, res, {"deadline_s": 60})
    shutil.rmtree(r.scratch)
    r.scratch = tmp_path / "scratch"  # inside pytest's tmp_path, cleaned with it
    return r


def test_decode_capture_counts_undecodable_and_foreign_frames(tmp_path: pathlib.Path) -> None:
    from hal import codec
    from hal.frames import ImuSample, MotorCommand

    good = [codec.encode_imu(ImuSample(1, 0.1, 0.0, 0.0, 9.8), 0),
            codec.encode_motor_command(MotorCommand(2, 0.5, 0.5, True), 0)]
    lines = [f"({1700000000 + i}.000000) vcan0 {f.arbitration_id:03X}#{f.data.hex().upper()}"
             for i, f in enumerate(good)]
    cap = tmp_path / "ok.log"
    cap.write_text("\n".join(lines) + "\n")
    r = _runner(tmp_path)
    ok, detail, info = r.decode_capture(cap, ROOT / "hal/protocol.dbc")
    assert ok, detail
    assert info["frames"] == 2 and info["undecodable"] == 0 and info["node_ids"] == [1, 2]

    bad = tmp_path / "bad.log"
    bad.write_text("\n".join(lines + ["(1700000009.000000) vcan0 02F#0011", "(1700000010.000000) vcan0 7FF#00",
                                      "(1700000011.000000) vcan0 021#00"]) + "\n")
    ok, detail, info = r.decode_capture(bad, ROOT / "hal/protocol.dbc")
    assert not ok
    assert info["frames"] == 5 and info["undecodable"] == 3, info  # unknown command, node 63 cmd 31 short, short
    assert "0x2f" in info["foreign_ids"]


def _write_mcap(path: pathlib.Path, xs: dict[str, list[float]], dt_ns: int = 5_000_000, log0_ns: int = 0) -> None:
    from mcap.writer import Writer

    with open(path, "wb") as f:
        w = Writer(f)
        w.start()
        sid = w.register_schema("state", "jsonschema", b"{}")
        chans = {car: w.register_channel(f"/plant/{car}/state", "json", sid) for car in xs}
        other = w.register_channel("/events", "json", sid)
        w.add_message(other, 0, b"{}", 0)
        for car, series in xs.items():
            for i, x in enumerate(series):
                t = log0_ns + i * dt_ns + 1234 * i  # a recorder's wall-clock log time, unlike sim's
                w.add_message(chans[car], t, json.dumps({"timestamp_s": i * dt_ns / 1e9, "x_m": x}).encode(), t)
        w.finish()


def test_compare_trajectories(tmp_path: pathlib.Path) -> None:
    a, b, c = tmp_path / "a.mcap", tmp_path / "b.mcap", tmp_path / "c.mcap"
    _write_mcap(a, {"A": [0.0, 0.1, 0.2], "B": [4.0, 4.1, 4.2]})
    _write_mcap(b, {"A": [0.0, 0.1, 0.2 + 5e-7], "B": [4.0, 4.1, 4.2]}, log0_ns=1_797_000_000 * 10**9)
    _write_mcap(c, {"A": [0.0, 0.1, 0.2 + 5e-6], "B": [4.0, 4.1, 4.2]})
    ok, detail, _ = runner.compare_trajectories(a, b)
    assert ok, detail
    ok, detail, info = runner.compare_trajectories(a, c)
    assert not ok and info["max_abs_dx_m"] == pytest.approx(5e-6)
    _write_mcap(c, {"A": [0.0, 0.1, 0.2]})
    assert not runner.compare_trajectories(a, c)[0]


def test_formation_convergence(tmp_path: pathlib.Path) -> None:
    scen = tmp_path / "s.yaml"
    scen.write_text("robots:\n  - {id: A, offset: 0.0}\n  - {id: B, offset: 4.0}\n")
    run = tmp_path / "r.mcap"
    _write_mcap(run, {"A": [0.0, 1.0, 2.0], "B": [0.5, 3.5, 5.9]})  # spread 3.5 -> 0.1
    ok, detail, info = runner.formation_convergence(run, scen, 0.5)
    assert ok and info["formation_spread_m"] == [3.5, 0.1], detail
    _write_mcap(run, {"A": [0.0, 1.0, 2.0], "B": [0.5, 1.5, 2.5]})  # stays 3.5 apart from the formation
    assert not runner.formation_convergence(run, scen, 0.5)[0]


def test_junit_counts_report_skips(tmp_path: pathlib.Path) -> None:
    x = tmp_path / "j.xml"
    x.write_text('<testsuites><testsuite tests="4" failures="1" errors="0" skipped="1">'
                 '<testcase classname="tests.test_a" name="a" time="1.5"/>'
                 '<testcase classname="tests.test_a" name="b"><failure message="x"/></testcase>'
                 '<testcase classname="tests.test_a" name="c"><skipped message="no vcan0"/></testcase>'
                 '<testcase classname="tests.test_b" name="d"/>'
                 '</testsuite></testsuites>')
    c = runner._junit_counts(x, "test_a")
    assert (c["tests"], c["passed"], c["failures"], c["skipped"]) == (3, 1, 1, 1)
    assert c["skip_reasons"] == ["no vcan0"] and c["failed"] == ["b"] and c["time_s"] == 1.5
    assert runner._junit_counts(x, "test_b")["passed"] == 1 and runner._junit_counts(x)["tests"] == 4


def test_report_of_a_guest_killed_at_the_timeout(capsys: pytest.CaptureFixture[str]) -> None:
    run = vcan.GuestRun(pathlib.Path("/nonexistent"), {"kernel": "k", "steps": [
        {"name": "setup", "ok": True, "detail": "fine", "seconds": 1.0}]}, "line1\nline2", True, None, None, 99.0)
    assert not vcan.report(run, "QEMU guest", ("setup", "bus", "sitl"))
    out = capsys.readouterr().out
    assert "FAIL  bus" in out and "killed at the timeout" in out and "did not finish within the timeout" in out


def test_vcan_up_without_socketcan_says_so() -> None:
    if vcan.kernel_can_reason() is None:
        pytest.skip("this kernel has SocketCAN; `vcan up` would really bring up vcan0")
    r = subprocess.run([str(vcan.venv_python()), "-m", "tools.cli", "vcan", "up"], cwd=ROOT,
                       capture_output=True, text=True, timeout=60)
    assert r.returncode == 3, r
    lines = [ln for ln in r.stderr.splitlines() if ln.strip()]
    assert len(lines) == 1 and "no SocketCAN" in lines[0] and "dualbeacon vcan test" in lines[0], r.stderr


# ---------------------------------------------------------------- the VM
def test_initramfs_has_busybox_init_and_modules(tmp_path: pathlib.Path) -> None:
    if MISSING:
        pytest.skip(f"{SKIP_LINE} (missing: {', '.join(MISSING)})")
    kernel = vcan.find_kernel()
    entries = _read_newc(gzip.decompress(vcan.build_initramfs(tmp_path, kernel).read_bytes()))
    order = entries["modules.order"][1].decode().split()
    names = [vcan._modname(m) for m in order]
    for m in vcan.GUEST_MODULES:
        assert m in names, (m, names)
    assert names.index("can") < names.index("can_raw") and names.index("virtio") < names.index("virtio_pci")
    assert all(f"lib/modules/{m}" in entries for m in order)
    assert entries["init"][0] == 0o100755 and vcan.is_static_elf(vcan.find_busybox())


@needs_vm
def test_vm_smoke_boots_and_makes_vcan0() -> None:
    t = time.monotonic()
    r = subprocess.run([str(vcan.venv_python()), "-m", "tools.cli", "vcan", "smoke", "--timeout", "90"], cwd=ROOT,
                       capture_output=True, text=True, timeout=150)
    wall = time.monotonic() - t
    assert r.returncode == 0, r.stdout[-3000:] + r.stderr[-2000:]
    assert "PASS  setup" in r.stdout and "socketcan round trips/s on vcan0" in r.stdout, r.stdout
    print(f"vcan VM smoke: {wall:.1f} s")
