"""cartpend evaluate on an external Dask cluster: `dask scheduler` + two `dask worker` processes on
127.0.0.1 (random free ports, no dashboard), one worker killed (SIGKILL) in the middle of the campaign:
every run still completes exactly once, with the results of the same campaign run in one process.

Every process this test starts is stopped in its ``finally`` (by its own pid).
"""
from __future__ import annotations

import csv
import os
import shutil
import signal
import socket
import subprocess
import sys
import time

import pytest

pytestmark = [pytest.mark.multiproc, pytest.mark.slow]

RUNS = 60
TIMING = {"call_ms_mean", "call_ms_max"}
ARGS = ["--controller", "lqr_upright", "--initial", "upright", "--runs", str(RUNS), "--seed", "7",
        "--t-final", "3", "--no-figures", "--no-progress"]


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def _rows(path):
    if not path.exists():
        return []
    with open(path, newline="") as fh:
        return [{k: v for k, v in r.items() if k not in TIMING} for r in csv.DictReader(fh)]


def _lines(path) -> int:
    try:
        return max(0, len(path.read_text().splitlines()) - 1)
    except OSError:
        return 0


def _stop(proc):
    if proc.poll() is None:
        proc.send_signal(signal.SIGTERM)
        try:
            proc.wait(timeout=10)
        except subprocess.TimeoutExpired:
            proc.kill()
            proc.wait(timeout=10)


@pytest.mark.skipif(shutil.which("dask") is None, reason="the dask command line is not installed")
def test_killed_worker_loses_no_run_and_repeats_none(tmp_path):
    port = _free_port()
    addr = f"tcp://127.0.0.1:{port}"
    env = dict(os.environ, PYTHONUNBUFFERED="1", DASK_DISTRIBUTED__WORKER__DAEMON="False")
    procs = []
    log = open(tmp_path / "dask.log", "w")
    try:
        procs.append(subprocess.Popen(["dask", "scheduler", "--host", "127.0.0.1", "--port", str(port),
                                       "--no-dashboard"], stdout=log, stderr=subprocess.STDOUT, env=env))
        workers = []
        for i in range(2):
            w = subprocess.Popen(["dask", "worker", addr, "--host", "127.0.0.1", "--nthreads", "1",
                                  "--no-nanny", "--no-dashboard", "--name", f"w{i}"],
                                 stdout=log, stderr=subprocess.STDOUT, env=env)
            procs.append(w)
            workers.append(w)
        out = tmp_path / "dask"
        client = subprocess.Popen([sys.executable, "-m", "cartpend_bringup.cli", "evaluate", *ARGS,
                                   "--out", str(out), "--scheduler", addr, "--timeout", "60", "--batch", "2"],
                                  stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True, env=env)
        procs.append(client)
        # kill one worker once a fifth of the runs are in
        deadline = time.monotonic() + 240
        while _lines(out / "runs.csv") < RUNS // 5:
            assert client.poll() is None, client.communicate()
            assert time.monotonic() < deadline, "no progress"
            time.sleep(0.02)
        done_at_kill = _lines(out / "runs.csv")
        workers[0].send_signal(signal.SIGKILL)
        workers[0].wait(timeout=10)
        stdout, stderr = client.communicate(timeout=300)
        assert client.returncode == 0, stderr
        assert done_at_kill < RUNS
        rows = _rows(out / "runs.csv")
        runs = [int(r["run"]) for r in rows]
        assert sorted(runs) == list(range(RUNS)), "every run exactly once"
        assert "lqr_upright: " in stdout and "dask scheduler" in stdout
    finally:
        for p in reversed(procs):
            _stop(p)
        log.close()
    # the same campaign in this process gives the same rows
    ref = subprocess.run([sys.executable, "-m", "cartpend_bringup.cli", "evaluate", *ARGS, "--out",
                          str(tmp_path / "local"), "--workers", "0"], capture_output=True, text=True,
                         timeout=300)
    assert ref.returncode == 0, ref.stderr
    assert rows == _rows(tmp_path / "local" / "runs.csv")
