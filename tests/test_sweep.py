"""Sweeps: the journal (a killed sweep resumes), and Dask (a LocalCluster, and a real
``dask scheduler`` + ``dask worker`` started as separate processes on 127.0.0.1) giving the
same CSV as the serial run."""

import csv
import json
import math
import os
import shutil
import signal
import socket
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest

from mavroute.experiments import delay_nodes, load
from mavroute.experiments.common import RunConfig
from mavroute.experiments.sweep import JOURNAL_NAME, Backend, Journal, run_tasks, task_key

TIMING_COLUMNS = {"train_s"}


def rows_without_timing(path: Path) -> list[dict]:
    with path.open(newline="") as f:
        return [{k: v for k, v in r.items() if k not in TIMING_COLUMNS}
                for r in csv.DictReader(f)]


def quick_config(out: Path, **backend) -> RunConfig:
    return RunConfig("delay-nodes", out, seeds=2, presets=("default",), quick=True, jobs=1,
                     **backend)


# --- the journal -----------------------------------------------------------------------------

def test_journal_round_trips_results_exactly(tmp_path):
    path = tmp_path / JOURNAL_NAME
    result = [{"x": 0.1 + 0.2, "nan": math.nan, "n": np.int64(3), "f": np.float64(1 / 3),
               "a": np.array([1.5, -2.0]), "i": np.arange(3)}]
    Journal(path).add("k", result)
    (back,) = Journal(path).done.values()
    assert back[0]["x"] == 0.1 + 0.2 and math.isnan(back[0]["nan"])
    assert back[0]["n"] == 3 and back[0]["f"] == 1 / 3
    assert np.array_equal(back[0]["a"], result[0]["a"]) and back[0]["i"].dtype == np.int64


def test_journal_ignores_a_last_line_cut_short_by_a_kill(tmp_path):
    path = tmp_path / JOURNAL_NAME
    Journal(path).add("a", 1)
    with path.open("a") as f:
        f.write('{"key": "b", "resu')
    assert Journal(path).done == {"a": 1}


def test_the_next_task_after_a_cut_line_is_not_lost(tmp_path):
    # A kill mid-write leaves no newline; the next run's first line must not run into it.
    path = tmp_path / JOURNAL_NAME
    Journal(path).add("a", 1)
    with path.open("a") as f:
        f.write('{"key": "b", "resu')
    Journal(path).add("c", 3)
    assert Journal(path).done == {"a": 1, "c": 3}


def test_task_keys_differ_with_the_label_and_every_argument():
    assert task_key("x", (1, "a", {"eps": 0.1})) == task_key("x", (1, "a", {"eps": 0.1}))
    assert task_key("x", (1, "a", {"eps": 0.1})) != task_key("x", (1, "a", {"eps": 0.3}))
    assert task_key("x", (1,)) != task_key("y", (1,))


CALLS = "SWEEP_TEST_CALLS"


def counted_square(k: int) -> int:
    """Appends k to the file named by $SWEEP_TEST_CALLS, and raises for k in $SWEEP_TEST_FAIL."""
    with open(os.environ[CALLS], "a") as f:
        f.write(f"{k}\n")
    if str(k) in os.environ.get("SWEEP_TEST_FAIL", "").split(","):
        raise RuntimeError(f"task {k} killed")
    return k * k


def calls(path: Path) -> list[int]:
    return [int(x) for x in path.read_text().split()] if path.exists() else []


def test_a_sweep_that_raised_after_k_tasks_resumes_without_running_them_again(tmp_path,
                                                                           monkeypatch):
    log, journal = tmp_path / "calls", tmp_path / JOURNAL_NAME
    monkeypatch.setenv(CALLS, str(log))
    monkeypatch.setenv("SWEEP_TEST_FAIL", "4")
    tasks = [(k,) for k in range(8)]
    with pytest.raises(RuntimeError, match="task 4 killed"):
        run_tasks(counted_square, tasks, journal=journal, label="t")
    assert calls(log) == [0, 1, 2, 3, 4]
    monkeypatch.setenv("SWEEP_TEST_FAIL", "")
    log.unlink()
    assert run_tasks(counted_square, tasks, journal=journal, label="t") == [
        k * k for k in range(8)]
    assert calls(log) == [4, 5, 6, 7]                  # no finished task ran twice
    log.unlink()
    run_tasks(counted_square, tasks, journal=journal, label="t")
    assert calls(log) == []                            # all journaled


@pytest.mark.slow
def test_a_killed_experiment_resumes_and_writes_the_uninterrupted_csv(tmp_path, monkeypatch):
    """delay-nodes raises inside its K+1-th task, then reruns in the same --out: the tasks
    already journaled are not run again, and the CSV equals an uninterrupted run's."""
    load("delay-nodes").run(quick_config(tmp_path / "whole"))
    total = len((tmp_path / "whole" / JOURNAL_NAME).read_text().splitlines())
    assert total == 2 * len(delay_nodes.NODES_QUICK["default"])

    real = delay_nodes.one_scenario
    ran: list[tuple] = []
    kill_after = 2

    def flaky(*task):
        if len(ran) == kill_after:
            raise KeyboardInterrupt("killed mid-sweep")
        ran.append(task[:3])
        return real(*task)

    monkeypatch.setattr(delay_nodes, "one_scenario", flaky)
    with pytest.raises(KeyboardInterrupt):
        load("delay-nodes").run(quick_config(tmp_path / "resumed"))
    first = list(ran)
    assert len(first) == kill_after
    ran.clear()
    monkeypatch.setattr(delay_nodes, "one_scenario", lambda *task: (ran.append(task[:3]),
                                                                     real(*task))[1])
    load("delay-nodes").run(quick_config(tmp_path / "resumed"))
    assert len(ran) == total - kill_after and not set(ran) & set(first)
    assert rows_without_timing(tmp_path / "resumed" / "delay-nodes.csv") == \
        rows_without_timing(tmp_path / "whole" / "delay-nodes.csv")


@pytest.mark.slow
def test_cli_fresh_runs_every_task_again_and_a_rerun_says_it_resumed(tmp_path, capsys):
    from mavroute.cli import main
    argv = ["experiment", "robustness", "--quick", "--seeds", "2", "--jobs", "1",
            "--out", str(tmp_path)]
    assert main(argv) == 0
    journal = tmp_path / JOURNAL_NAME
    first = journal.read_text()
    capsys.readouterr()
    assert main(argv) == 0
    assert "2 of 2 tasks read back" in capsys.readouterr().err
    assert journal.read_text() == first                   # nothing ran again
    assert main([*argv, "--fresh"]) == 0
    assert "read back" not in capsys.readouterr().err
    assert len(journal.read_text().splitlines()) == 2     # the journal was rewritten


KILL_SEEDS = 8


def journal_keys(path: Path) -> list[str]:
    """The keys of the journal's complete lines (a line a kill cut short is left out)."""
    keys = []
    for line in path.read_text().splitlines() if path.exists() else []:
        try:
            keys.append(json.loads(line)["key"])
        except json.JSONDecodeError:
            pass
    return keys


@pytest.mark.slow
def test_a_sigkilled_experiment_process_resumes_and_writes_the_uninterrupted_csv(tmp_path):
    """`mavroute experiment delay-nodes` as a real process, SIGKILLed once its journal holds
    finished tasks, then started again in the same --out: it reads those tasks back, runs
    only the others (every key once in the journal), and writes an uninterrupted run's CSV."""
    out = tmp_path / "killed"
    journal = out / JOURNAL_NAME
    argv = [sys.executable, "-m", "mavroute", "experiment", "delay-nodes", "--quick",
            "--preset", "default", "--seeds", str(KILL_SEEDS), "--jobs", "1",
            "--out", str(out)]
    total = KILL_SEEDS * len(delay_nodes.NODES_QUICK["default"])
    # Its own session, so the kill reaches the process group this test started, nothing else.
    proc = subprocess.Popen(argv, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL,
                            start_new_session=True)
    try:
        deadline = time.monotonic() + 120
        while len(journal_keys(journal)) < 2:
            assert proc.poll() is None, "the sweep ended before it could be killed"
            assert time.monotonic() < deadline, "no task finished within 120 s"
            time.sleep(0.01)
        os.killpg(proc.pid, signal.SIGKILL)
    finally:
        if proc.poll() is None:
            proc.kill()
        proc.wait(timeout=30)
    assert proc.returncode == -signal.SIGKILL
    before = journal_keys(journal)
    assert 2 <= len(before) < total and not (out / "delay-nodes.csv").exists()

    rerun = subprocess.run(argv, capture_output=True, text=True, timeout=300)
    assert rerun.returncode == 0, rerun.stderr
    assert f"{len(before)} of {total} tasks read back" in rerun.stderr
    after = journal_keys(journal)
    assert after[:len(before)] == before                # the killed run's lines kept
    assert len(after) == len(set(after)) == total       # no finished task ran again

    load("delay-nodes").run(RunConfig("delay-nodes", tmp_path / "whole", seeds=KILL_SEEDS,
                                      presets=("default",), quick=True, jobs=1))
    assert rows_without_timing(out / "delay-nodes.csv") == \
        rows_without_timing(tmp_path / "whole" / "delay-nodes.csv")


# --- Dask ------------------------------------------------------------------------------------

distributed = pytest.importorskip("distributed")


def test_backend_refuses_workers_and_scheduler_together():
    with pytest.raises(ValueError, match="not both"):
        Backend(workers=2, scheduler="tcp://127.0.0.1:8786")


@pytest.mark.slow
def test_local_cluster_sweep_equals_the_serial_run(tmp_path):
    load("delay-nodes").run(quick_config(tmp_path / "serial"))
    load("delay-nodes").run(quick_config(tmp_path / "dask", workers=2))
    assert rows_without_timing(tmp_path / "dask" / "delay-nodes.csv") == \
        rows_without_timing(tmp_path / "serial" / "delay-nodes.csv")


def free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def wait_for_port(port: int, proc: subprocess.Popen, timeout_s: float = 60.0) -> None:
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline:
        if proc.poll() is not None:
            raise RuntimeError(f"dask scheduler exited with {proc.returncode}")
        with socket.socket() as s:
            if s.connect_ex(("127.0.0.1", port)) == 0:
                return
        time.sleep(0.2)
    raise TimeoutError(f"nothing listens on 127.0.0.1:{port}")


@pytest.mark.slow
@pytest.mark.loopback
def test_sweep_through_a_separate_dask_scheduler_and_worker(tmp_path):
    """`dask scheduler` and `dask worker` as their own processes; `mavroute experiment
    delay-nodes --quick --scheduler tcp://127.0.0.1:PORT` writes the serial run's CSV."""
    dask = Path(sys.executable).with_name("dask")
    dask_cli = [str(dask)] if dask.exists() else [shutil.which("dask") or "dask"]
    port = free_port()
    address = f"tcp://127.0.0.1:{port}"
    env = {**os.environ, "DASK_DISTRIBUTED__WORKER__DAEMON": "False"}
    scheduler = subprocess.Popen([*dask_cli, "scheduler", "--host", "127.0.0.1", "--port",
                                  str(port), "--no-dashboard"], env=env,
                                 stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
    worker = None
    try:
        wait_for_port(port, scheduler)
        worker = subprocess.Popen([*dask_cli, "worker", address, "--host", "127.0.0.1",
                                   "--nthreads", "1", "--nworkers", "1", "--no-dashboard"],
                                  env=env, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
        remote = subprocess.run(
            [sys.executable, "-m", "mavroute", "experiment", "delay-nodes", "--quick",
             "--seeds", "2", "--preset", "default", "--scheduler", address,
             "--out", str(tmp_path / "remote")],
            capture_output=True, text=True, timeout=300)
        assert remote.returncode == 0, remote.stderr
        with distributed.Client(address) as client:
            assert len(client.scheduler_info()["workers"]) == 1
    finally:
        for proc in (worker, scheduler):
            if proc is not None:
                proc.terminate()
                try:
                    proc.wait(timeout=30)
                except subprocess.TimeoutExpired:
                    proc.kill()
    load("delay-nodes").run(quick_config(tmp_path / "serial"))
    assert rows_without_timing(tmp_path / "remote" / "delay-nodes.csv") == \
        rows_without_timing(tmp_path / "serial" / "delay-nodes.csv")
    journal = (tmp_path / "remote" / JOURNAL_NAME).read_text().splitlines()
    assert len(journal) == 2 * len(delay_nodes.NODES_QUICK["default"])
