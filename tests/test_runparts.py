"""tools/runparts.py: a supervised run's recorder parts and the launcher's journal become one run.mcap.

Real MCAP files written by the project's writer (tools/mcaplog.py); the first part is cut off as a
SIGKILL leaves it (its last chunk and the summary missing).
"""
from __future__ import annotations

import os

from tests.sitl_helpers import mcap_messages, mcap_metadata
from tools.mcaplog import McapLog
from tools.runparts import finish_log, is_complete, part_path, supervision
from tools.schemas import plant_state
from tools.supervise import Event

T0 = 1_765_600_000.0


def part(path, t0_s: float, n: int, cut: bool = False) -> None:
    log = McapLog(path, chunk_size=4096)
    log.metadata("scenario", {"name": "parts"})
    log.add_channel("/plant/A/state", *plant_state())
    for k in range(n):
        log.write("/plant/A/state", int((T0 + t0_s + 0.005 * k) * 1e9), {"timestamp_s": t0_s + 0.005 * k, "x_m": 0.0})
    log.close()
    if cut:
        size = os.path.getsize(path)
        with open(path, "r+b") as f:
            f.truncate(size * 2 // 3)


def test_a_cut_part_and_its_successor_become_one_log_with_the_journal(tmp_path) -> None:
    part(part_path(tmp_path, 1), 0.0, 600, cut=True)
    part(part_path(tmp_path, 2), 4.0, 400)
    assert not is_complete(tmp_path / "run.mcap") and is_complete(tmp_path / "run.part2.mcap")
    events = [Event(T0 + 3.0, 3.0, "death", "recorder", "recorder killed by SIGKILL (asked for: faults[0])",
                    "WARNING", True),
              Event(T0 + 3.5, 3.5, "restart", "recorder", "recorder restarted (restart 1)")]
    said = finish_log(tmp_path, [part_path(tmp_path, 1), part_path(tmp_path, 2)], events, T0)
    assert any("run.part1.mcap was cut off" in s for s in said), said
    assert is_complete(tmp_path / "run.mcap")
    assert (tmp_path / "run.part1.mcap").is_file() and not is_complete(tmp_path / "run.part1.mcap")  # kept as it was
    assert not list(tmp_path.glob("*.recovered.mcap"))
    t = [m["timestamp_s"] for _, _, m in mcap_messages(tmp_path / "run.mcap", ["/plant/A/state"])]
    assert 200 < sum(x < 3.0 for x in t) < 600 and sum(x >= 4.0 for x in t) == 400   # the cut lost the rest
    logged = [m["message"] for _, _, m in mcap_messages(tmp_path / "run.mcap", ["/events"])]
    assert logged == [e.text for e in events]
    got, t0 = supervision(tmp_path / "run.mcap")
    assert [e["kind"] for e in got] == ["death", "restart"] and t0 == T0
    assert mcap_metadata(tmp_path / "run.mcap", "scenario") == {"name": "parts"}


def test_a_run_with_nothing_to_tell_is_left_alone_and_one_with_events_is_rewritten(tmp_path) -> None:
    part(part_path(tmp_path, 1), 0.0, 100)
    before = (tmp_path / "run.mcap").read_bytes()
    assert finish_log(tmp_path, [part_path(tmp_path, 1)], [], None) == []
    assert (tmp_path / "run.mcap").read_bytes() == before
    finish_log(tmp_path, [part_path(tmp_path, 1)], [Event(T0 + 0.2, 0.2, "fault", "firmware-B", "x")], T0)
    assert not (tmp_path / "run.part1.mcap").exists()
    assert len(mcap_messages(tmp_path / "run.mcap", ["/plant/A/state"])) == 100
    assert [m["message"] for _, _, m in mcap_messages(tmp_path / "run.mcap", ["/events"])] == ["x"]
