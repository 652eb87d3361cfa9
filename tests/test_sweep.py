"""``dualbeacon sweep``: a grid of in-process runs, one row a run; resumable; on a real Dask cluster."""
from __future__ import annotations

import os
import signal
import subprocess
import sys
import time

import pytest
import yaml

from tests.sitl_helpers import DUALBEACON, PAPER, cli, wait_for

pytestmark = [pytest.mark.slow, pytest.mark.timeout(600)]


def _spec(tmp_path, **extra):
    doc = {"base": str(PAPER / "first_order_undirected.yaml"), "grid": {"seed": [0, 1], "gains.k": [0.5, 2.0]},
           "duration": 3.0, **extra}
    p = tmp_path / "spec.yaml"
    p.write_text(yaml.safe_dump(doc, sort_keys=False))
    return p


def _table(out):
    return (out / "runs.csv").read_text()


def test_a_sweep_is_one_row_a_run_and_resumes_to_the_same_table(tmp_path):
    spec = _spec(tmp_path)
    whole = tmp_path / "whole"
    r = cli("sweep", spec, "--out", whole, "--workers", "2", "--quiet", timeout=300)
    assert r.returncode == 0, r.stderr[-2000:]
    lines = _table(whole).splitlines()
    assert len(lines) == 5 and lines[0].startswith("run,seed,gains.k,") and lines[0].endswith(",all_claims_hold")
    assert {tuple(ln.split(",")[1:3]) for ln in lines[1:]} == {("0", "0.5"), ("0", "2.0"), ("1", "0.5"),
                                                                ("1", "2.0")}
    assert (whole / "figures" / "sweep_gains_k.png").stat().st_size > 10_000
    # the same sweep, killed after its first row, then run again: the same table
    part = tmp_path / "part"
    proc = subprocess.Popen([str(DUALBEACON), "sweep", str(spec), "--out", str(part), "--workers", "1", "--quiet",
                             "--no-figures"], stdout=subprocess.DEVNULL, stderr=subprocess.PIPE,
                            start_new_session=True)
    try:
        assert wait_for(lambda: (part / "runs.csv").exists(), 240), "no row after 240 s"
        os.killpg(proc.pid, signal.SIGKILL)
        proc.wait(10)
    finally:
        if proc.poll() is None:
            os.killpg(proc.pid, signal.SIGKILL)
    n_before = len(_table(part).splitlines()) - 1
    assert 1 <= n_before < 4, n_before
    r = cli("sweep", spec, "--out", part, "--workers", "2", "--quiet", "--no-figures", timeout=300)
    assert r.returncode == 0, r.stderr[-2000:]
    assert _table(part) == _table(whole)


def test_a_sweep_on_a_real_dask_cluster_gives_the_local_table(tmp_path):
    from distributed import LocalCluster

    spec = _spec(tmp_path, grid={"seed": [3], "gains.k": [0.5, 1.0, 2.0]})
    local = tmp_path / "local"
    assert cli("sweep", spec, "--out", local, "--quiet", "--no-figures", timeout=300).returncode == 0
    with LocalCluster(n_workers=2, threads_per_worker=1, processes=True, host="127.0.0.1", dashboard_address=None,
                      silence_logs=50) as cluster:
        r = cli("sweep", spec, "--out", tmp_path / "dask", "--cluster", cluster.scheduler_address, "--quiet",
                "--no-figures", timeout=300)
    assert r.returncode == 0, r.stderr[-2000:]
    assert _table(tmp_path / "dask") == _table(local)


@pytest.mark.parametrize("change,field", [({"grid": {"gains.kk": [1.0]}}, "gains.kk"),
                                          ({"grid": {"seed": []}}, "grid.seed"),
                                          ({"grid": {"rates.control_hz": [333.0]}}, "rates.control_hz"),
                                          ({"sample": 0}, "sample"), ({"bogus": 1}, "bogus")])
def test_a_bad_spec_names_its_file_and_field_before_any_run(tmp_path, change, field):
    spec = _spec(tmp_path, **change)
    r = cli("sweep", spec, "--out", tmp_path / "o", "--quiet")
    assert r.returncode == 2 and f"'{field}'" in r.stderr and str(spec) in r.stderr, r.stderr
    assert "Traceback" not in r.stderr and not (tmp_path / "o" / "runs.csv").exists()
