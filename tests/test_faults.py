"""base/faults.py: a scenario's ``faults:`` and ``sitl --fault``, validated with errors naming the file and element."""
from __future__ import annotations

import pytest

from base.errors import ConfigError
from base.faults import Fault, parse_fault_args, parse_faults, targets_of

NAMES = targets_of(["A", "B", "C"])


def test_faults_parse_sorted_by_time() -> None:
    got = parse_faults([[8, "kill", "recorder"], [2.5, "pause", "firmware-C", 0.2], [1, "kill", "firmware-B"]],
                       "s.yaml", NAMES)
    assert got == (Fault(1.0, "kill", "firmware-B", 0.0, "faults[2]"),
                   Fault(2.5, "pause", "firmware-C", 0.2, "faults[1]"),
                   Fault(8.0, "kill", "recorder", 0.0, "faults[0]"))
    assert parse_faults(None, "s.yaml", NAMES) == ()


@pytest.mark.parametrize("value, field, expected", [
    ({"t": 1}, "faults", "a list of faults"),
    ([[1, "kill"]], "faults[0]", "[t_s, kill, process]"),
    ([[1, "kill", "firmware-B"], [2, "kill", "firmware-D"]], "faults[1][2]", "a process of this run"),
    ([[-1, "kill", "plant"]], "faults[0][0]", "a finite number >= 0"),
    ([[True, "kill", "plant"]], "faults[0][0]", "a finite number >= 0"),
    ([[1, "stop", "plant"]], "faults[0][1]", "one of kill, pause"),
    ([[1, "pause", "plant"]], "faults[0]", "a pause needs its duration"),
    ([[1, "pause", "plant", 0]], "faults[0][3]", "0 < duration_s"),
    ([[1, "kill", "plant", 0.2]], "faults[0]", "a kill takes no duration"),
])
def test_a_bad_fault_names_the_file_and_the_element(value, field, expected) -> None:
    with pytest.raises(ConfigError) as e:
        parse_faults(value, "runs/s.yaml", NAMES)
    assert e.value.path == "runs/s.yaml" and e.value.field == field, str(e.value)
    assert expected in e.value.expected, str(e.value)


def test_command_line_faults() -> None:
    got = parse_fault_args(["4:pause:firmware-C:0.2", "3:kill:remote"], NAMES)
    assert [(f.t_s, f.action, f.target, f.duration_s, f.where) for f in got] == \
        [(3.0, "kill", "remote", 0.0, "--fault[1]"), (4.0, "pause", "firmware-C", 0.2, "--fault[0]")]
    with pytest.raises(ConfigError, match=r"--fault\[0\]\[0\]"):
        parse_fault_args(["soon:kill:remote"], NAMES)
    with pytest.raises(ConfigError, match=r"--fault\[0\]\[2\]"):
        parse_fault_args(["1:kill:firmware-Z"], NAMES)


def test_the_scenario_loader_accepts_faults_and_sitl_reads_them(tmp_path) -> None:
    from tests.sitl_helpers import write_scenario
    from base.config import load_scenario

    p = write_scenario(tmp_path, "first_order_undirected", "with_faults", faults=[[1.0, "kill", "firmware-B"]])
    assert load_scenario(str(p)).faults[0].target == "firmware-B"
    bad = write_scenario(tmp_path, "first_order_undirected", "bad_faults", faults=[[1.0, "kill", "firmware-Q"]])
    with pytest.raises(ConfigError, match=r"bad_faults.yaml: field 'faults\[0\]\[2\]'"):
        load_scenario(str(bad))
