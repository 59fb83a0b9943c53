"""ipmc_opt.parallel on a real LocalCluster, and Ctrl-C during ``ipmc identify --multistart``.

Issue 8 item 5: the multistart workers shut down on the first Ctrl-C, with no
hang and no orphaned process, tested by sending SIGINT to a running
multistart (to the whole process group, as a terminal does, and twice).
"""

from __future__ import annotations

import math
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import psutil
import pytest

from ipmc_opt.parallel import Runner

ROOT = Path(__file__).resolve().parents[1]


def _alive(pids) -> list[int]:
    alive = []
    for pid in pids:
        try:
            if psutil.Process(pid).status() != psutil.STATUS_ZOMBIE:
                alive.append(pid)
        except psutil.Error:
            pass
    return alive


def _worker_environment() -> dict:
    import dask

    env = {k: os.environ.get(k) for k in ("MALLOC_TRIM_THRESHOLD_", "OMP_NUM_THREADS", "OPENBLAS_NUM_THREADS")}
    env["profile"] = dask.config.get("distributed.worker.profile.enabled")
    return env


@pytest.mark.slow
def test_local_cluster_runs_tasks_shares_once_and_leaves_no_process(monkeypatch):
    # An earlier default LocalCluster in this process leaves Dask's value in os.environ (its
    # nanny sets it there before spawning); the Runner's workers must not get it from Dask.
    monkeypatch.delenv("MALLOC_TRIM_THRESHOLD_", raising=False)
    before = {p.pid for p in psutil.Process().children(recursive=True)}
    with Runner(scheduler="local", workers=2, progress=False) as run:
        assert run.client is not None and len(run.client.scheduler_info()["workers"]) == 2
        # Worker processes: glibc's own malloc trimming (Dask's 64 KiB threshold costs page
        # faults at every CasADi evaluation), one BLAS thread each, no statistical profiler
        # taking cycles from the fits; the scheduler sends a single-threaded worker one task
        # at a time.
        envs = run.client.run(_worker_environment)
        assert len(envs) == 2
        for env in envs.values():
            assert env == {"MALLOC_TRIM_THRESHOLD_": None, "OMP_NUM_THREADS": "1", "OPENBLAS_NUM_THREADS": "1",
                           "profile": False}, env
        assert run.client.run_on_scheduler(lambda dask_scheduler: dask_scheduler.WORKER_SATURATION) == 1.0
        shared = run.share(5)
        outs = sorted(run.map(max, [1, 7, 3], shared), key=lambda o: o.index)
        assert [o.value for o in outs] == [5, 7, 5]
        errs = list(run.map(math.sqrt, [4.0, -1.0]))
        assert sorted((o.index, o.ok) for o in errs) == [(0, True), (1, False)]
        assert isinstance(next(o for o in errs if not o.ok).error, ValueError)
        workers = [p.pid for p in psutil.Process().children(recursive=True) if p.pid not in before]
        assert len(workers) >= 2
    time.sleep(0.5)
    assert _alive(workers) == [] or all("resource_tracker" in " ".join(psutil.Process(p).cmdline()) for p in _alive(workers))


@pytest.mark.slow
def test_multistart_ctrl_c_shuts_workers_down(tmp_path):
    out = tmp_path / "r.json"
    data = ROOT / "examples" / "data" / "A_step_1V.csv"
    cmd = [sys.executable, "-c", "import sys, ipmc_cli; sys.exit(ipmc_cli.main())", "identify", str(data),
           "--out", str(out), "--free", "c_A,r_c,alpha_0,E", "--multistart", "8", "--workers", "2", "--quiet"]
    proc = subprocess.Popen(cmd, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True, start_new_session=True)
    # Wait until both worker processes are up and have had time to start solving.
    deadline = time.monotonic() + 90
    workers: list[int] = []
    while time.monotonic() < deadline and proc.poll() is None:
        try:
            kids = psutil.Process(proc.pid).children(recursive=True)
            workers = [p.pid for p in kids if "spawn_main" in " ".join(p.cmdline())]
        except psutil.Error:
            pass
        if len(workers) >= 2:
            break
        time.sleep(0.1)
    time.sleep(4.0)
    assert proc.poll() is None and len(workers) >= 2, "the multistart ended (or never started) before the Ctrl-C"
    children = [p.pid for p in psutil.Process(proc.pid).children(recursive=True)]
    # A terminal's Ctrl-C goes to the whole process group; an impatient user presses it twice.
    os.killpg(proc.pid, signal.SIGINT)
    time.sleep(0.3)
    try:
        os.killpg(proc.pid, signal.SIGINT)
    except ProcessLookupError:
        pass
    t0 = time.monotonic()
    try:
        _, err = proc.communicate(timeout=40)
    except subprocess.TimeoutExpired:
        os.killpg(proc.pid, signal.SIGKILL)
        raise AssertionError("ipmc identify --multistart hung after Ctrl-C")
    assert proc.returncode == 130, err
    assert "Traceback" not in err, err
    assert "interrupted" in err
    assert time.monotonic() - t0 < 30
    time.sleep(1.0)
    assert _alive(children) == [], "processes left behind after Ctrl-C"
    assert not out.exists()  # nothing written


@pytest.mark.slow
def test_stability_study_on_a_local_cluster_equals_serial():
    from tuning.cases.position import stability_study

    kw = dict(n_runs=4, seconds=2.5, max_iter=2, random_state=3)
    serial = stability_study(scheduler="none", **kw)
    dask = stability_study(scheduler="local", workers=2, **kw)
    serial.pop("seconds"), dask.pop("seconds")
    assert dask == serial  # same seeds, same summary, wherever the runs ran
    assert serial["runs"] == 4 and serial["destabilised_runs"] == 0
