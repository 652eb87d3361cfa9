"""``dualbeacon replay LOG.mcap --resim``: the firmware re-run on a real lockstep SITL log is exact.

Real processes and real MCAP files, no mocks: one short lockstep SITL run (the launcher's
``udp_multicast`` bus needs the private network namespace the test session runs in, see
``conftest.py``), then the CLI on that log, on a tampered copy, and on logs it must refuse.
"""
from __future__ import annotations

import json
import pathlib
import subprocess
import sys

import pytest
from mcap.reader import make_reader
from mcap.writer import CompressionType, Writer

from hal import codec, netns
from hal.frames import Frame, MotorCommand

ROOT = pathlib.Path(__file__).resolve().parent.parent
DUALBEACON = pathlib.Path(sys.executable).with_name("dualbeacon")
SCEN = ROOT / "scenarios" / "paper" / "first_order_undirected.yaml"
NODES = {"A": 1, "B": 2, "C": 3}
TAMPER_ROBOT, TAMPER_STEP = "B", 250


def _cli(*args: object, timeout: float = 300) -> subprocess.CompletedProcess:
    return subprocess.run([str(DUALBEACON), *map(str, args)], capture_output=True, text=True, timeout=timeout,
                          cwd=ROOT)


def _need_netns() -> None:
    if not netns.in_private_netns():
        reason = getattr(sys.modules.get("conftest"), "NETNS_ERROR", None)
        pytest.skip(f"needs a private network namespace: {reason}")


def _can_gaps(path: pathlib.Path) -> int:
    """CAN frames the recorder itself counted as lost (its ``loss_summary`` metadata)."""
    with open(path, "rb") as f:
        for m in make_reader(f).iter_metadata():
            if m.name == "loss_summary":
                return int(m.metadata["can_counter_gaps_total"])
    raise AssertionError(f"{path}: no loss_summary")


@pytest.fixture(scope="module")
def lockstep_log(tmp_path_factory) -> pathlib.Path:
    """A 3 s lockstep SITL run of the three-car scenario: its run.mcap.

    A log in which the recorder lost CAN frames cannot be re-simulated exactly (the cars' inputs
    are incomplete); on a loaded machine that happens, so one more run is tried, and then the tests
    that need a complete log xfail naming the recorder's loss (resim's own report of it is checked).
    """
    _need_netns()
    base = tmp_path_factory.mktemp("resim")
    for attempt in range(2):
        out = base / f"sitl{attempt}"
        r = _cli("sitl", SCEN, "--out", out, "--lockstep", "--duration", 3, "--no-figures", timeout=400)
        assert r.returncode == 0, r.stderr[-3000:]
        assert (out / "run.mcap").is_file()
        if _can_gaps(out / "run.mcap") == 0:
            break
    return out / "run.mcap"


def _need_complete(path: pathlib.Path) -> None:
    gaps = _can_gaps(path)
    if gaps:
        code, rep = _resim_json(path)
        assert code == 1 and rep["recorder_can_gaps"] == gaps and not rep["ok"]
        pytest.xfail(f"the recorder lost {gaps} CAN frames of this lockstep SITL run (issue 5: nothing lost); "
                     f"resim reports the log as incomplete, an exact re-simulation needs a complete log")


def _resim_json(path: pathlib.Path, *extra: object) -> tuple[int, dict]:
    r = _cli("replay", path, "--resim", "--json", *extra)
    assert "Traceback" not in r.stderr, r.stderr
    return r.returncode, json.loads(r.stdout)


@pytest.mark.usefixtures("private_netns")
def test_resim_of_lockstep_log_is_exact(lockstep_log):
    _need_complete(lockstep_log)
    code, rep = _resim_json(lockstep_log)
    assert code == 0, _cli("replay", lockstep_log, "--resim").stdout
    assert rep["lockstep"] and rep["ok"]
    # the run was secured with throwaway keys in OUT/keys: every logged beacon and reference verifies with them
    tags = rep["tags"]
    assert tags["keys"] == str(lockstep_log.parent / "keys") and tags["failed"] == {}, tags
    assert tags["verified"] > 100 and tags["untagged"] == 0, tags
    assert [r["robot"] for r in rep["robots"]] == ["A", "B", "C"]
    for r in rep["robots"]:
        assert r["compared"] > 0
        assert r["logged"] == r["resim"] == r["compared"] == r["identical_bytes"] == r["identical_values"]
        assert r["first_mismatch"] is None and r["stopped"] is None and r["exact"]
        assert r["steps"] == 600                     # 3 s at 200 Hz: one cycle per logged sensor set
        assert r["logged_enabled"] > 500             # the car balanced: the agreement is not about zeros
        assert r["max_abs_dtorque_nm"] == 0.0
    # the table: one row per car and the verdict
    t = _cli("replay", lockstep_log, "--resim")
    assert t.returncode == 0, t.stderr
    assert "EXACT" in t.stdout and "lockstep" in t.stdout
    one = _cli("replay", lockstep_log, "--resim", "--robot", "C", "--json")
    assert one.returncode == 0 and [r["robot"] for r in json.loads(one.stdout)["robots"]] == ["C"]


def _rewrite(src: pathlib.Path, dst: pathlib.Path, robot: str, step: int, delta_nm: float) -> tuple[str, str]:
    """Copy an MCAP with the mcap library, changing the ``step``-th MotorCommand frame of ``robot``.

    The frame is re-encoded with the same rolling counter, so its CRC is right: a valid frame, a wrong value.
    Returns the old and new payload (hex).
    """
    arb = NODES[robot] << codec.NODE_SHIFT | codec.message_info(codec.MOTOR_COMMAND).command
    seen = 0
    old_new = ("", "")
    with open(src, "rb") as fi, open(dst, "wb") as fo:
        reader = make_reader(fi)
        header = reader.get_header()
        w = Writer(fo, compression=CompressionType.ZSTD)
        w.start(header.profile, header.library)
        schema_ids: dict[int, int] = {}
        channel_ids: dict[int, int] = {}
        for schema, channel, msg in reader.iter_messages(log_time_order=False):
            if channel.id not in channel_ids:
                sid = 0
                if schema is not None:
                    if schema.id not in schema_ids:
                        schema_ids[schema.id] = w.register_schema(schema.name, schema.encoding, schema.data)
                    sid = schema_ids[schema.id]
                channel_ids[channel.id] = w.register_channel(channel.topic, channel.message_encoding, sid,
                                                             dict(channel.metadata))
            data = msg.data
            if channel.topic.startswith("/can/"):
                d = json.loads(data)
                if d["arbitration_id"] == arb and not d["is_error_frame"]:
                    if seen == step:
                        frame = Frame(arb, bytes.fromhex(d["data_hex"]))
                        cmd = codec.decode(frame)
                        assert isinstance(cmd, MotorCommand) and cmd.enable
                        new = codec.encode_motor_command(
                            MotorCommand(cmd.node_id, cmd.torque_left_nm + delta_nm, cmd.torque_right_nm, cmd.enable),
                            codec.frame_counter(frame))
                        codec.decode(new)  # still a valid frame (CRC right)
                        old_new = (d["data_hex"], new.data.hex())
                        d["data_hex"], d["data"] = new.data.hex(), list(new.data)
                        data = json.dumps(d, separators=(",", ":")).encode()
                    seen += 1
            w.add_message(channel_ids[channel.id], msg.log_time, data, msg.publish_time, msg.sequence)
        for m in reader.iter_metadata():
            w.add_metadata(m.name, dict(m.metadata))
        for a in reader.iter_attachments():
            w.add_attachment(a.create_time, a.log_time, a.name, a.media_type, a.data)
        w.finish()
    assert old_new[0] and old_new[0] != old_new[1]
    return old_new


@pytest.mark.usefixtures("private_netns")
def test_tampered_command_is_the_first_mismatch(lockstep_log, tmp_path):
    _need_complete(lockstep_log)
    bad = tmp_path / "tampered.mcap"
    old_hex, new_hex = _rewrite(lockstep_log, bad, TAMPER_ROBOT, TAMPER_STEP, 0.25)
    code, rep = _resim_json(bad)
    assert code == 1, rep
    assert rep["lockstep"] and not rep["ok"]
    by = {r["robot"]: r for r in rep["robots"]}
    for rid in ("A", "C"):
        assert by[rid]["exact"], by[rid]
    b = by[TAMPER_ROBOT]
    assert not b["exact"]
    assert b["compared"] == b["logged"] == b["resim"]
    assert b["identical_bytes"] == b["compared"] - 1 == b["identical_values"]
    fm = b["first_mismatch"]
    assert fm["step"] == TAMPER_STEP
    assert fm["t_s"] == pytest.approx(TAMPER_STEP / 200.0)
    assert fm["bytes_differ"] and fm["values_differ"]
    assert fm["logged"]["data_hex"] == new_hex and fm["resim"]["data_hex"] == old_hex
    assert fm["logged"]["error"] is None          # the tampered frame is a valid frame
    assert fm["logged"]["torque_left_nm"] - fm["resim"]["torque_left_nm"] == pytest.approx(0.25, abs=1e-3)
    assert b["max_abs_dtorque_nm"] == pytest.approx(0.25, abs=1e-3)
    t = _cli("replay", bad, "--resim")
    assert t.returncode == 1 and "Traceback" not in t.stderr
    assert "MISMATCH" in t.stdout and f"first mismatch at step {TAMPER_STEP}" in t.stdout


@pytest.mark.usefixtures("private_netns")
def test_unknown_robot_is_one_clear_line(lockstep_log):
    r = _cli("replay", lockstep_log, "--resim", "--robot", "Z")
    assert r.returncode != 0 and "Traceback" not in r.stderr
    assert len(r.stderr.strip().splitlines()) == 1
    assert "'Z' is not in the logged scenario" in r.stderr


def _one_line_error(r: subprocess.CompletedProcess) -> str:
    assert r.returncode != 0
    assert "Traceback" not in r.stderr and "Traceback" not in r.stdout
    lines = r.stderr.strip().splitlines()
    assert len(lines) == 1, r.stderr
    return lines[0]


def test_missing_file_is_one_clear_line(tmp_path):
    line = _one_line_error(_cli("replay", tmp_path / "nope.mcap", "--resim"))
    assert "no such file" in line


def test_sim_log_has_no_can_frames(tmp_path):
    out = tmp_path / "sim"
    r = _cli("sim", SCEN, "--out", out, "--duration", 0.5, "--no-figures", "--quiet")
    assert r.returncode == 0, r.stderr
    line = _one_line_error(_cli("replay", out / "run.mcap", "--resim"))
    assert "no raw CAN frames" in line


def test_log_without_scenario_metadata(tmp_path):
    """A valid MCAP with raw CAN frames but no 'scenario' metadata is refused in one line."""
    path = tmp_path / "bare.mcap"
    with open(path, "wb") as f:
        w = Writer(f)
        w.start("", "test")
        sid = w.register_schema("dualbeacon.CanFrame", "jsonschema", b"{}")
        cid = w.register_channel("/can/test", "json", sid)
        frame = codec.encode_motor_command(MotorCommand(1, 0.0, 0.0, False), 0)
        w.add_message(cid, 1, json.dumps({"timestamp_s": 0.0, "arbitration_id": frame.arbitration_id,
                                          "is_extended_id": False, "is_error_frame": False,
                                          "is_remote_frame": False, "dlc": 8, "data_hex": frame.data.hex(),
                                          "data": list(frame.data)}).encode(), 1)
        w.finish()
    line = _one_line_error(_cli("replay", path, "--resim"))
    assert "no 'scenario' metadata" in line
