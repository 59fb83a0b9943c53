"""``ipmc identify-batch`` on a synthetic lot: recovery, outliers, corrupt file, Dask = serial, lost worker, resume.

The lot (examples/make_example_lot.py): 12 strips drawn from a known population
(c_A, r_c, alpha_0 varied log-normally by 6 %, the other parameters at the
example set's generating values), two injected outliers (strip-04: c_A x 1.8,
strip-09: alpha_0 x 0.6) and one corrupt file (strip-13). To keep the tests
short each strip has one 3 s record at 100 Hz and three free parameters, and
the strips are simulated with the fit's own discretisation (6 segments), so
the 95 % intervals are exact statements and "recovered within the interval"
can be tested; the batch's behaviour does not depend on this choice.
"""

from __future__ import annotations

import importlib.util
import json
import os
import signal
import subprocess
import sys
import threading
import time
from pathlib import Path

import numpy as np
import pytest

import ipmc_cli
from identification.batch import BatchOptions, group_files, plan_batch, population_summary, run_batch
from ipmc_opt import PARAM_NAMES, InputError, Parameters
from ipmc_opt.parallel import Runner, resolve_scheduler, worker_cache

ROOT = Path(__file__).resolve().parents[1]
FREE = ("c_A", "r_c", "alpha_0")
NSEG = 6
OUTLIERS = {"strip-04", "strip-09"}


def _lot_module():
    spec = importlib.util.spec_from_file_location("make_example_lot", ROOT / "examples" / "make_example_lot.py")
    mod = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(mod)
    return mod


@pytest.fixture(scope="module")
def lot(tmp_path_factory):
    folder = tmp_path_factory.mktemp("lot")
    truth = _lot_module().write_lot(folder, n_samples=12, n_segments=NSEG, substeps=1)
    files = sorted(str(p) for p in folder.glob("*.csv"))
    return folder, files, truth


def _options(folder: Path) -> BatchOptions:
    start = json.loads((folder / "start.json").read_text())
    return BatchOptions(free=FREE, start=start, n_segments=NSEG)


def _cli_args(folder: Path, files, out, *extra):
    return ["identify-batch", *files, "--free", ",".join(FREE), "--start", str(folder / "start.json"),
            "--n-segments", str(NSEG), "--out", str(out), *map(str, extra)]


@pytest.fixture(scope="module")
def serial(lot, tmp_path_factory):
    folder, files, _ = lot
    out = tmp_path_factory.mktemp("serial")
    batch = run_batch(files, out, _options(folder), scheduler="none", plot=out / "lot.png")
    return out, batch


@pytest.fixture(scope="module")
def cluster():
    from distributed import Client, LocalCluster

    import logging

    with LocalCluster(n_workers=2, threads_per_worker=1, processes=True, dashboard_address=":0",
                      silence_logs=logging.CRITICAL) as c, Client(c) as client:
        yield c, client


def _values(summary: dict) -> dict:
    return {s["sample"]: {n: (e["value"], e["stderr"]) for n, e in s["parameters"].items()}
            for s in summary["samples"]}


# ---------------------------------------------------------------------------------
# The lot, serially
# ---------------------------------------------------------------------------------
@pytest.mark.slow
def test_lot_recovered_outliers_flagged_corrupt_reported(lot, serial):
    folder, files, truth = lot
    out, batch = serial
    summary = json.loads((out / "summary.json").read_text())
    by = {s["sample"]: s for s in summary["samples"]}
    assert len(by) == 13
    bad = by["strip-13"]
    assert bad["status"] == "error" and "garbage" in bad["message"] and "strip-13_corrupt.csv" in bad["message"]
    assert bad["result"] is None and not (out / "strip-13.json").exists()
    assert batch.exit_status == 1  # one sample failed
    deviations = []
    for t in truth["samples"]:
        s = by[t["sample"]]
        assert s["status"] == "converged", s
        assert s["outlier"] == (t["sample"] in OUTLIERS), (t["sample"], s["outlier_reasons"])
        result = json.loads((out / s["result"]).read_text())
        assert result["sample"] == t["sample"] and len(result["batch"]["hash"]) == 64
        for n, true in t["parameters"].items():
            e = result["parameters"][n]
            deviations.append((e["value"] - true) / e["stderr"])
            lo, hi = e["ci95"]
            assert lo < true < hi or abs(deviations[-1]) < 3.0, (t["sample"], n, e, true)
    deviations = np.array(deviations)
    # 36 estimates: every one within 3 standard errors, and the 95 % intervals cover about 95 %.
    assert np.all(np.abs(deviations) < 3.0), deviations
    assert np.mean(np.abs(deviations) < 1.96) >= 0.85
    assert 0.2 < np.std(deviations) < 1.6  # the standard errors are the right size, not inflated
    # Each outlier is flagged for the parameter that was changed, not another one.
    assert any(r.startswith("c_A ") for r in by["strip-04"]["outlier_reasons"])
    assert any(r.startswith("alpha_0 ") for r in by["strip-09"]["outlier_reasons"])
    pop = summary["population"]
    assert pop["n_samples"] == 13 and pop["n_converged"] == 12 and pop["n_errors"] == 1 and pop["n_outliers"] == 2
    for n in FREE:
        good = [t["parameters"][n] for t in truth["samples"] if t["sample"] not in OUTLIERS]
        assert pop["parameters"][n]["median"] == pytest.approx(np.median(good), rel=0.03)
        assert 0.02 < pop["parameters"][n]["spread"] < 0.12  # population drawn with 6 %
    assert pop["correlation"]["names"] == list(FREE) and pop["correlation"]["n_samples"] == 10
    c = np.array(pop["correlation"]["matrix"])
    assert np.allclose(np.diag(c), 1.0) and np.allclose(c, c.T)
    csv_lines = (out / "summary.csv").read_text().splitlines()
    assert len(csv_lines) == 14 and csv_lines[0].startswith("sample,status,outlier,max_nrmse")
    assert (out / "lot.png").stat().st_size > 5000


# ---------------------------------------------------------------------------------
# Dask: a 2-worker LocalCluster gives the serial results, also when a worker dies
# ---------------------------------------------------------------------------------
@pytest.mark.slow
def test_cluster_equals_serial_and_a_killed_worker_loses_no_sample(lot, serial, cluster, tmp_path, capsys):
    folder, files, _ = lot
    c, client = cluster
    out = tmp_path / "lot"
    killed = []

    def kill_one():
        # Kill a worker process (SIGKILL: no cleanup) once the batch is under way.
        deadline = time.monotonic() + 60
        while time.monotonic() < deadline and not list(out.glob("strip-*.json")):
            time.sleep(0.05)
        pid = sorted(client.run(os.getpid).values())[0]
        os.kill(pid, signal.SIGKILL)
        killed.append(pid)

    thread = threading.Thread(target=kill_one)
    thread.start()
    status = ipmc_cli.main(_cli_args(folder, files, out, "--scheduler", c.scheduler_address))
    thread.join()
    captured = capsys.readouterr()
    assert killed, "no worker was killed"
    assert status == 1, captured.err  # the corrupt sample
    assert "[13/13]" in captured.err  # one progress line per task when not on a terminal
    dask = json.loads((out / "summary.json").read_text())
    ref = json.loads((serial[0] / "summary.json").read_text())
    assert [s["status"] for s in dask["samples"]] == ["converged"] * 12 + ["error"]
    assert _values(dask) == _values(ref)  # bit-identical: per-sample seeds, same code path
    assert [s["outlier"] for s in dask["samples"]] == [s["outlier"] for s in ref["samples"]]
    assert dask["population"] == ref["population"]
    client.wait_for_workers(2, timeout=60)  # the nanny restarted the worker; the cluster stays usable


# ---------------------------------------------------------------------------------
# Resume: Ctrl-C during a LocalCluster batch, then a rerun fits only what is missing
# ---------------------------------------------------------------------------------
def _descendants(pid: int) -> list[int]:
    import psutil

    try:
        return [p.pid for p in psutil.Process(pid).children(recursive=True)]
    except psutil.Error:
        return []


def _alive(pids) -> list[int]:
    import psutil

    alive = []
    for pid in pids:
        try:
            p = psutil.Process(pid)
            if p.status() != psutil.STATUS_ZOMBIE:
                alive.append(pid)
        except psutil.Error:
            pass
    return alive


@pytest.mark.slow
def test_interrupted_batch_resumes_without_refitting(lot, serial, cluster, tmp_path):
    folder, files, _ = lot
    out = tmp_path / "lot"
    cmd = [sys.executable, "-c", "import sys, ipmc_cli; sys.exit(ipmc_cli.main())",
           *_cli_args(folder, files, out, "--scheduler", "local", "--workers", "2")]
    proc = subprocess.Popen(cmd, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True, start_new_session=True)
    deadline = time.monotonic() + 90
    while time.monotonic() < deadline and len(list(out.glob("strip-*.json"))) < 3 and proc.poll() is None:
        time.sleep(0.05)
    children = _descendants(proc.pid)
    assert proc.poll() is None and len(children) >= 2, "the batch ended before it could be interrupted"
    # Ctrl-C on a terminal: SIGINT to the whole foreground process group (the workers too).
    os.killpg(proc.pid, signal.SIGINT)
    try:
        _, err = proc.communicate(timeout=45)
    except subprocess.TimeoutExpired:
        proc.kill()
        raise AssertionError("identify-batch hung after Ctrl-C")
    assert proc.returncode == 130, err
    assert "Traceback" not in err, err
    time.sleep(1.0)
    assert _alive(children) == [], "worker processes left behind after Ctrl-C"
    finished = {p.name: p.stat().st_mtime_ns for p in out.glob("strip-*.json")}
    assert 3 <= len(finished) < 12 and not (out / "summary.json").exists()

    c, _ = cluster
    batch = run_batch(files, out, _options(folder), scheduler=c.scheduler_address)
    resumed = {s["result"] for s in batch.samples if s["resumed"]}
    assert resumed == set(finished)  # every finished sample skipped, none refitted
    assert {p.name: p.stat().st_mtime_ns for p in out.glob("strip-*.json") if p.name in finished} == finished
    ref = json.loads((serial[0] / "summary.json").read_text())
    assert _values(batch.to_dict()) == _values(ref)
    # A third run, without the corrupt file, refits nothing, rebuilds the summary and exits 0.
    good = [f for f in files if "corrupt" not in f]
    again = run_batch(good, out, _options(folder), scheduler="none")
    assert len(again.samples) == 12 and all(s["resumed"] for s in again.samples)
    assert again.exit_status == 0
    assert json.loads((out / "summary.json").read_text())["population"]["n_samples"] == 12


# ---------------------------------------------------------------------------------
# Fast checks: grouping, hashes, outputs, outlier rule, the runner
# ---------------------------------------------------------------------------------
HEADER = "# length_m: 0.030\n# width_m: 0.005\n# thickness_m: 0.0002\n"
ROWS = "time_s,voltage_V,current_A\n0.00,0.0,0.0\n0.01,1.0,0.02\n0.02,1.0,0.019\n0.03,1.0,0.018\n"


def _write(path: Path, sample: str | None = None) -> str:
    path.write_text((f"# sample: {sample}\n" if sample else "") + HEADER + ROWS)
    return str(path)


def test_grouping_by_metadata_with_stem_fallback(tmp_path):
    a1 = _write(tmp_path / "a1.csv", "strip A")
    a2 = _write(tmp_path / "a2.csv", "strip A")
    b = _write(tmp_path / "b.csv")
    groups = group_files([a1, b, a2])
    assert groups == {"strip A": [str(Path(a1).resolve()), str(Path(a2).resolve())], "b": [str(Path(b).resolve())]}
    assert list(group_files([a1, b], key="operator")) == ["a1", "b"]  # key absent: file stems
    from identification.data import read_experiment, write_hdf5

    h5 = tmp_path / "a3.h5"
    write_hdf5(read_experiment(a1), h5)  # binary formats are grouped by their metadata too
    assert list(group_files([a1, str(h5)])) == ["strip A"]
    with pytest.raises(InputError, match="given twice"):
        group_files([a1, a1])
    with pytest.raises(InputError, match="does not exist"):
        group_files([tmp_path / "missing.csv"])


def test_hash_follows_data_and_options(tmp_path):
    f = _write(tmp_path / "a.csv", "s1")
    t1 = plan_batch([f], BatchOptions())[0]
    assert t1.result_name == "s1.json" and plan_batch([f], BatchOptions())[0].hash == t1.hash
    assert plan_batch([f], BatchOptions(max_iter=5))[0].hash != t1.hash
    assert plan_batch([f], BatchOptions(method="ipopt"))[0].hash != t1.hash
    Path(f).write_text(Path(f).read_text().replace("0.018", "0.017"))
    assert plan_batch([f], BatchOptions())[0].hash != t1.hash
    # the seed depends on the sample name only (and the base seed), not on the order
    g = _write(tmp_path / "b.csv", "s2")
    assert {t.sample: t.seed for t in plan_batch([g, f], BatchOptions())}["s1"] == t1.seed


def test_old_option_names_warn_and_mean_the_same():
    with pytest.warns(DeprecationWarning, match=r"BatchOptions\(solver=\.\.\.\) is deprecated; use method="):
        old = BatchOptions(solver="ipopt", max_iter=7)
    with pytest.warns(DeprecationWarning, match=r"max_iterations=\.\.\.\) is deprecated; use max_iter="):
        assert BatchOptions(max_iterations=7, method="ipopt") == old == BatchOptions(method="ipopt", max_iter=7)
    with pytest.warns(DeprecationWarning, match=r"BatchOptions.solver is deprecated; use BatchOptions.method"):
        assert old.solver == "ipopt"
    with pytest.warns(DeprecationWarning, match=r"BatchOptions.max_iterations is deprecated"):
        assert old.max_iterations == 7
    with pytest.raises(TypeError, match="give only method="):
        BatchOptions(solver="lm", method="lm")
    d = old.to_dict()
    assert d["method"] == "ipopt" and d["max_iter"] == 7 and "solver" not in d and "max_iterations" not in d


def test_a_lot_fitted_under_the_old_option_names_resumes(tmp_path, monkeypatch):
    # tests/data/batch_layout1: a result file written before the rename (options stored as
    # solver / max_iterations). The same options under today's names must resume it.
    src = ROOT / "tests" / "data" / "batch_layout1"
    data, out = tmp_path / "data", tmp_path / "lot"
    data.mkdir()
    out.mkdir()
    (data / "strip-01_step.csv").write_bytes((src / "strip-01_step.csv").read_bytes())
    (out / "strip-01.json").write_bytes((src / "strip-01.json").read_bytes())
    old = json.loads((src / "strip-01.json").read_text())
    assert "max_iterations" in old["batch"]["options"] and "max_iter" not in old["batch"]["options"]
    start = json.loads((src / "start.json").read_text())
    options = BatchOptions(free=FREE, start=start, n_segments=6, max_iter=40)
    (task,) = plan_batch([data / "strip-01_step.csv"], options)
    assert task.hash == old["batch"]["hash"]
    # different options (here max_iter) are not a match: the old file is then a conflict
    assert plan_batch([data / "strip-01_step.csv"], BatchOptions(free=FREE, start=start, n_segments=6))[0].hash != task.hash

    def no_fit(*args, **kwargs):
        raise AssertionError("a sample with a matching result file was refitted")

    monkeypatch.setattr("identification.batch.fit_sample", no_fit)
    batch = run_batch([data / "strip-01_step.csv"], out, options, scheduler="none")
    (s,) = batch.samples
    assert s["resumed"] and s["status"] == "converged" and batch.exit_status == 0
    assert s["parameters"]["c_A"]["value"] == old["parameters"]["c_A"]["value"]
    assert (out / "strip-01.json").read_bytes() == (src / "strip-01.json").read_bytes()  # kept, not rewritten
    assert json.loads((out / "summary.json").read_text())["options"]["max_iter"] == 40


def test_conflicting_outputs_refused_without_force(tmp_path, capsys):
    f = _write(tmp_path / "a.csv", "s1")
    out = tmp_path / "lot"
    out.mkdir()
    (out / "s1.json").write_text('{"batch": {"hash": "another"}}\n')
    status = ipmc_cli.main(["identify-batch", f, "--out", str(out), "--free", "c_A", "--scheduler", "none", "--quiet"])
    err = capsys.readouterr().err
    assert status == 2 and "--force" in err and "s1.json" in err
    assert (out / "s1.json").read_text() == '{"batch": {"hash": "another"}}\n'
    assert not (out / "summary.json").exists()
    (out / "s1.json").unlink()
    (out / "summary.json").write_text("{}\n")  # not written by identify-batch: not replaced without --force
    assert ipmc_cli.main(["identify-batch", f, "--out", str(out), "--free", "c_A", "--scheduler", "none", "--quiet"]) == 2
    assert "summary.json" in capsys.readouterr().err and (out / "summary.json").read_text() == "{}\n"
    (tmp_path / "file").write_text("x")
    assert ipmc_cli.main(["identify-batch", f, "--out", str(tmp_path / "file"), "--scheduler", "none"]) == 2
    assert ipmc_cli.main(["identify-batch", f, "--out", str(tmp_path / "no" / "lot"), "--scheduler", "none"]) == 2
    assert ipmc_cli.main(["identify-batch", f, "--out", str(tmp_path / "x"), "--plot", str(tmp_path / "p.xyz"),
                          "--scheduler", "none"]) == 2
    assert not (tmp_path / "x").exists()


@pytest.mark.parametrize("extra, message", [
    (["--workers", "0"], "--workers"),
    (["--workers", "two"], "--workers"),
    (["--scheduler", "nohost"], "scheduler address"),
    (["--free", "c_A,nope"], "unknown parameter"),
    (["--group-by", " "], "--group-by"),
])
def test_bad_command_line_exits_2_and_writes_nothing(tmp_path, capsys, extra, message):
    f = _write(tmp_path / "a.csv", "s1")
    out = tmp_path / "lot"
    args = ["identify-batch", f, "--out", str(out), "--quiet"] + (["--scheduler", "none"] if "--scheduler" not in extra else []) + extra
    assert ipmc_cli.main(args) == 2
    assert message in capsys.readouterr().err
    assert not out.exists()


def _record(name, values, stderr, status="converged", nrmse=0.01):
    params = {n: {"value": values.get(n, 1.0), "stderr": stderr.get(n, 0.01), "unit": "", "ci95": None,
                  "free": n in values} for n in PARAM_NAMES}
    return {"sample": name, "status": status,
            "result": {"parameters": params, "fit": {"f.csv": {"current_A": {"nrmse": nrmse}}}}}


def test_outlier_rule_accounts_for_each_estimates_stderr():
    from scipy.stats import norm

    # a 5 % log-normal lot at its quantiles (no random extreme), NRMSE 1 % +- 10 %
    records = [_record(f"s{k}", {"c_A": 30 * np.exp(0.05 * norm.ppf((k + 0.5) / 10))}, {"c_A": 0.3},
                       nrmse=0.01 * (1 + 0.1 * norm.ppf((k + 0.5) / 10))) for k in range(10)]
    records.append(_record("far", {"c_A": 60.0}, {"c_A": 0.6}))          # well determined and far: outlier
    records.append(_record("vague", {"c_A": 60.0}, {"c_A": 60.0}))       # as far, but undetermined: not an outlier
    records.append(_record("misfit", {"c_A": 30.0}, {"c_A": 0.3}, nrmse=0.2))  # fit far worse than the lot's
    records.append(_record("failed", {}, {}, status="error"))
    pop = population_summary(records)
    flagged = {r["sample"] for r in records if r["outlier"]}
    assert flagged == {"far", "misfit"}
    assert pop["n_outliers"] == 2 and pop["n_errors"] == 1 and pop["n_converged"] == 13
    assert pop["parameters"]["c_A"]["median"] == pytest.approx(30, rel=0.05)
    assert abs(records[11]["z"]["c_A"]) < 1.5 and records[10]["z"]["c_A"] > 3.5
    assert "NRMSE" in records[12]["outlier_reasons"][0]


def test_runner_serial_reports_errors_and_goes_on():
    with Runner(scheduler="none", progress=False) as run:
        outs = sorted(run.map(int, ["1", "x", "3"]), key=lambda o: o.index)
    assert [o.value for o in outs] == [1, None, 3]
    assert isinstance(outs[1].error, ValueError) and not outs[1].ok
    assert worker_cache(("k", 1), lambda: [1]) is worker_cache(("k", 1), lambda: [2])


def test_scheduler_resolution(monkeypatch):
    monkeypatch.delenv("IPMC_DASK_SCHEDULER", raising=False)
    assert resolve_scheduler(None) == "local"
    assert resolve_scheduler("none") == "none"
    assert resolve_scheduler("tcp://10.0.0.5:8786") == "tcp://10.0.0.5:8786"
    monkeypatch.setenv("IPMC_DASK_SCHEDULER", "none")
    assert resolve_scheduler(None) == "none"
    with pytest.raises(InputError, match="not a scheduler address"):
        resolve_scheduler("cluster")


def test_small_lot_with_a_narrow_mad_flags_only_the_real_outlier():
    # c_A of a 9-strip trial lot (6 % population): the MAD of these values is 2.5 %, which made
    # the ordinary strip at 26.8 look like a -4.6 "robust z" outlier; only 52.1 is one.
    values = [29.97, 28.41, 30.10, 52.08, 30.14, 31.31, 26.78, 29.59, 30.28]
    records = [_record(f"s{k}", {"c_A": v}, {"c_A": 0.035}) for k, v in enumerate(values)]
    pop = population_summary(records)
    assert {r["sample"] for r in records if r["outlier"]} == {"s3"}
    assert 0.03 < pop["parameters"]["c_A"]["spread"] < 0.07


@pytest.mark.slow  # the connection attempt times out after 20 s
def test_a_batch_that_cannot_reach_its_scheduler_leaves_no_lot_folder(tmp_path, capsys):
    # exit 2 before any fit, and nothing created: not even the empty output folder
    import ipmc_cli

    data = tmp_path / "d.csv"
    data.write_text((Path(__file__).resolve().parents[1] / "examples" / "data" / "A_step_1V.csv").read_text())
    lot = tmp_path / "lot"
    status = ipmc_cli.main(["identify-batch", str(data), "--out", str(lot), "--scheduler", "tcp://127.0.0.1:9"])
    assert status == 2 and "cannot connect" in capsys.readouterr().err
    assert not lot.exists()
