"""One output policy for every command; NaN never passes; the last line of defence (exit 3).

The commands are run through ``ipmc_cli.main`` (and once through a subprocess);
where a real numerical failure cannot be provoked cheaply the solver is replaced
by one returning NaN, so the test checks the command's handling, not the solver.
"""

from __future__ import annotations

import json
import os
import stat
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

import ipmc_cli
from ipmc_opt import InputError, Parameters
from ipmc_opt.errors import NumericalError
from ipmc_opt.fileio import FIGURE, JSON_SUFFIXES, OutputPlan, json_text, jsonable

GEOMETRY = "# length_m: 0.030\n# width_m: 0.005\n# thickness_m: 0.0002\n"
ROWS = "time_s,voltage_V,current_A\n0.00,0.0,0.0\n0.01,1.0,0.02\n0.02,1.0,0.019\n0.03,1.0,0.018\n"
SIM = ["simulate", "step", "--duration", "0.05", "--rate", "200", "--n-segments", "3"]


def run(argv, capsys):
    status = ipmc_cli.main([str(a) for a in argv])
    out = capsys.readouterr()
    return status, out.out, out.err


def no_temporaries(folder: Path) -> bool:
    return not [p for p in folder.iterdir() if p.name.startswith(".")]


@pytest.fixture()
def files(tmp_path):
    data = tmp_path / "d.csv"
    data.write_text(GEOMETRY + ROWS)
    result = tmp_path / "res.json"
    result.write_text(Parameters.reference().to_json())
    spec = tmp_path / "s.toml"
    spec.write_text("[drive]\nvoltage_max = \"3 V\"\n")
    return {"data": data, "result": result, "spec": spec}


def command(name, files, out, *extra):
    """argv of each command with output ``out`` (the work after the checks is never reached in these tests)."""
    return {
        "simulate": SIM + ["--out", out],
        "identify": ["identify", files["data"], "--out", out, "--quiet"],
        "validate": ["validate", files["result"], files["data"], "--out", out],
        "design": ["design", "pump", "--spec", files["spec"], "--out", out],
        "tune": ["tune", "position", "--out", out],
    }[name] + list(extra)


COMMANDS = ("simulate", "identify", "validate", "design", "tune")


def suffix(name):
    return ".csv" if name == "simulate" else ".json"


# ---------------------------------------------------------------- refused before any work
@pytest.mark.parametrize("name", COMMANDS)
def test_existing_output_refused_without_force(name, files, tmp_path, capsys):
    out = tmp_path / f"r{suffix(name)}"
    out.write_text("keep me")
    status, _, err = run(command(name, files, out), capsys)
    assert status == 2 and "--force" in err and out.name in err, err
    assert out.read_text() == "keep me"


@pytest.mark.parametrize("name", COMMANDS)
def test_existing_plot_refused_without_force(name, files, tmp_path, capsys):
    out, fig = tmp_path / f"r{suffix(name)}", tmp_path / "f.png"
    fig.write_bytes(b"old figure")
    status, _, err = run(command(name, files, out, "--plot", fig), capsys)
    assert status == 2 and "--plot" in err and "--force" in err, err
    assert fig.read_bytes() == b"old figure" and not out.exists()


@pytest.mark.parametrize("name", COMMANDS)
def test_out_equal_to_plot_refused(name, files, tmp_path, capsys):
    out = tmp_path / "r.png"
    status, _, err = run(command(name, files, out, "--plot", out, "--force"), capsys)
    assert status == 2 and "same file" in err, err
    assert not out.exists()


@pytest.mark.parametrize("name, key", [("identify", "data"), ("validate", "result"), ("validate", "data"),
                                       ("design", "spec")])
def test_output_equal_to_an_input_refused_even_with_force(name, key, files, tmp_path, capsys):
    before = files[key].read_text()
    status, _, err = run(command(name, files, files[key], "--force"), capsys)
    assert status == 2 and "input" in err, err
    assert files[key].read_text() == before


def test_simulate_output_equal_to_its_input_refused(tmp_path, capsys):
    wave = tmp_path / "w.csv"
    wave.write_text("time_s,voltage_V\n0,0\n0.01,1\n0.02,1\n")
    status, _, err = run(["simulate", "csv", "--input", wave, "--out", wave, "--force"], capsys)
    assert status == 2 and "input" in err
    assert wave.read_text().startswith("time_s,voltage_V")


@pytest.mark.parametrize("name", COMMANDS)
@pytest.mark.parametrize("bad", ["missing/f.png", "f.xyz", "folder"])
def test_bad_plot_path_means_no_result_either(name, bad, files, tmp_path, capsys):
    (tmp_path / "folder").mkdir()
    out = tmp_path / f"r{suffix(name)}"
    status, _, err = run(command(name, files, out, "--plot", tmp_path / bad), capsys)
    assert status == 2 and "--plot" in err and len(err.strip().splitlines()) == 1, err
    assert not out.exists() and no_temporaries(tmp_path)


@pytest.mark.parametrize("name", COMMANDS)
def test_unknown_result_suffix_refused(name, files, tmp_path, capsys):
    status, _, err = run(command(name, files, tmp_path / "r.txt"), capsys)
    assert status == 2 and "r.txt" in err and "unknown file type" in err, err


@pytest.mark.skipif(os.geteuid() == 0, reason="root may write into read-only folders")
def test_unwritable_folder_refused(tmp_path, capsys):
    ro = tmp_path / "ro"
    ro.mkdir()
    ro.chmod(0o500)
    try:
        status, _, err = run(SIM + ["--out", ro / "r.csv"], capsys)
    finally:
        ro.chmod(0o700)
    assert status == 2 and "not writable" in err


# ---------------------------------------------------------------- written at the end, together
def test_simulate_writes_both_outputs_and_force_keeps_the_mode(tmp_path, capsys):
    out, fig = tmp_path / "r.csv", tmp_path / "f.png"
    status, _, err = run(SIM + ["--out", out, "--plot", fig], capsys)
    assert status == 0, err
    assert out.read_text().count("\n") > 10 and fig.stat().st_size > 1000
    out.chmod(0o600)
    fig.chmod(0o640)
    status, _, err = run(SIM + ["--out", out, "--plot", fig, "--force"], capsys)
    assert status == 0, err
    assert stat.S_IMODE(out.stat().st_mode) == 0o600 and stat.S_IMODE(fig.stat().st_mode) == 0o640
    assert no_temporaries(tmp_path)


def test_failing_figure_leaves_no_result(tmp_path, capsys, monkeypatch):
    import ipmc_opt.cli

    def broken(path, result):
        Path(path).write_bytes(b"half a figure")
        raise RuntimeError("the figure broke")

    monkeypatch.setattr(ipmc_opt.cli, "plot_simulation", broken)
    out, fig = tmp_path / "r.csv", tmp_path / "f.png"
    status, _, err = run(SIM + ["--out", out, "--plot", fig], capsys)
    assert status == 3 and "internal error" in err and "the figure broke" in err
    assert not out.exists() and not fig.exists() and no_temporaries(tmp_path)


def test_path_claimed_by_a_concurrent_run_is_not_overwritten(tmp_path, capsys, monkeypatch):
    """Another run creates --out while this one simulates: this one fails, the other's file stays."""
    import ipmc_opt.cli

    out = tmp_path / "r.csv"
    real = ipmc_opt.model.IPMCModel.simulate

    def simulate_while_another_run_finishes(self, *a, **k):
        out.write_text("the other run's result")
        return real(self, *a, **k)

    monkeypatch.setattr(ipmc_opt.model.IPMCModel, "simulate", simulate_while_another_run_finishes)
    status, _, err = run(SIM + ["--out", out, "--plot", tmp_path / "f.png"], capsys)
    assert status == 2 and "appeared while this command ran" in err, err
    assert out.read_text() == "the other run's result"
    assert not (tmp_path / "f.png").exists() and no_temporaries(tmp_path)


def test_output_plan_two_concurrent_plans_only_one_claims(tmp_path):
    target, fig = tmp_path / "r.json", tmp_path / "f.png"
    a, b = OutputPlan(), OutputPlan()
    for plan in (a, b):
        plan.add(target, "--out", JSON_SUFFIXES)
        plan.add(fig, "--plot", FIGURE)
        plan.check()  # both pass: nothing exists yet
    for plan, who in ((a, "a"), (b, "b")):
        plan.write_json(target, {"run": who})
        plan.write(fig, lambda tmp, who=who: Path(tmp).write_text(who))
    assert a.commit() == [target, fig]
    with pytest.raises(InputError, match="appeared while this command ran"):
        b.commit()
    assert json.loads(target.read_text()) == {"run": "a"} and fig.read_text() == "a"
    assert no_temporaries(tmp_path)


def test_output_plan_rolls_back_its_own_claims(tmp_path):
    """The second of two outputs is taken meanwhile: the first, already linked, is removed again."""
    first, second = tmp_path / "a.json", tmp_path / "b.json"
    plan = OutputPlan()
    plan.add(first)
    plan.add(second)
    plan.check()
    plan.write_json(first, {"x": 1})
    plan.write_json(second, {"x": 2})
    second.write_text("someone else")
    with pytest.raises(InputError):
        plan.commit()
    assert not first.exists() and second.read_text() == "someone else" and no_temporaries(tmp_path)


def test_output_plan_discards_on_garbage_collection_and_context_exit(tmp_path):
    plan = OutputPlan()
    plan.add(tmp_path / "a.json")
    plan.check()
    plan.write_json(tmp_path / "a.json", {"x": 1})
    assert not no_temporaries(tmp_path)
    del plan
    assert no_temporaries(tmp_path) and not (tmp_path / "a.json").exists()
    with pytest.raises(ZeroDivisionError):
        with OutputPlan() as plan:
            plan.add(tmp_path / "b.json")
            plan.check()
            plan.write_json(tmp_path / "b.json", {"x": 1})
            1 / 0
    assert no_temporaries(tmp_path) and not (tmp_path / "b.json").exists()


def test_output_plan_refuses_unregistered_writes(tmp_path):
    plan = OutputPlan()
    plan.check()
    with pytest.raises(RuntimeError, match="not registered"):
        plan.write_text(tmp_path / "x.json", "{}")


# ---------------------------------------------------------------- NaN never passes
@pytest.mark.parametrize("data, where", [
    ({"a": float("nan")}, "result.a"),
    ({"fit": {"f.csv": {"current_A": {"nrmse": np.float64("inf")}}}}, "result.fit.f.csv.current_A.nrmse"),
    ({"x": np.array([1.0, np.nan])}, "result.x[1]"),
    ([1.0, (2.0, -np.inf)], "result[1][1]"),
])
def test_jsonable_refuses_non_finite_numbers(data, where):
    with pytest.raises(NumericalError, match=where.replace(".", r"\.").replace("[", r"\[").replace("]", r"\]")):
        json_text(data)


def test_jsonable_converts_numpy_and_writes_strict_json():
    data = {"a": np.float32(1.5), "b": np.arange(3), "c": (True, None, "s"), "d": np.bool_(True), "e": Path("x")}
    assert jsonable(data) == {"a": 1.5, "b": [0, 1, 2], "c": [True, None, "s"], "d": True, "e": "x"}
    assert json.loads(json_text(data))["b"] == [0, 1, 2]
    with pytest.raises(TypeError):
        jsonable({"z": 1j})


def _nan_simulation(self, t, voltage, params, *a, **k):
    from ipmc_opt.model import SimulationResult

    result = _nan_simulation.real(self, t, voltage, params, *a, **k)
    fields = {f: getattr(result, f) for f in result.__dataclass_fields__}
    fields["displacement"] = np.full_like(result.displacement, np.nan)
    return SimulationResult(**fields)


def test_simulate_with_a_nan_response_exits_1_without_a_file(tmp_path, capsys, monkeypatch):
    import ipmc_opt.cli

    _nan_simulation.real = ipmc_opt.model.IPMCModel.simulate
    monkeypatch.setattr(ipmc_opt.model.IPMCModel, "simulate", _nan_simulation)
    out = tmp_path / "r.csv"
    status, _, err = run(SIM + ["--out", out, "--plot", tmp_path / "f.png"], capsys)
    assert status == 1 and "numerical failure" in err and "displacement" in err and "nan" in err, err
    assert not out.exists() and no_temporaries(tmp_path)


def test_validate_nan_nrmse_fails_max_nrmse_and_writes_no_json(files, tmp_path, capsys, monkeypatch):
    import identification.fit

    monkeypatch.setattr(identification.fit, "validate",
                        lambda params, exps, n_segments: {"d.csv": {"current_A": {"nrmse": float("nan")}}})
    out = tmp_path / "v.json"
    status, _, err = run(["validate", files["result"], files["data"], "--out", out, "--max-nrmse", "0.05"], capsys)
    assert status == 1 and "NRMSE" in err and "nan" in err, err
    assert not out.exists() and no_temporaries(tmp_path)


def test_design_with_a_nan_objective_exits_1_without_a_file(files, tmp_path, capsys, monkeypatch):
    import design.cli

    class Result:
        feasible = converged = True
        objective = {"name": "flow", "value": float("nan")}
        x = np.array([1.0, 2.0])

    # the record is what design_device returns for the optimised devices: (JSON record, (result, device))
    monkeypatch.setattr(design.cli, "design_device", lambda kind, spec, **k: ({"feasible": True}, (Result(), None)))
    out = tmp_path / "r.json"
    status, _, err = run(["design", "pump", "--out", out], capsys)
    assert status == 1 and "objective" in err, err
    assert not out.exists()


def test_tune_with_a_nan_criterion_exits_1_without_a_file(tmp_path, capsys, monkeypatch):
    import tuning.cli

    class Result:
        criterion_initial, criterion_final = 1.0, float("nan")

    monkeypatch.setattr(tuning.cli, "run_case", lambda case, size, random_state, design=None: Result())
    out = tmp_path / "r.json"
    status, _, err = run(["tune", "position", "--out", out], capsys)
    assert status == 1 and "criterion" in err and "diverged" in err, err
    assert not out.exists()


# ---------------------------------------------------------------- the last line of defence
@pytest.fixture()
def failing(monkeypatch):
    """Make ``ipmc simulate`` raise ``exc`` once its checks passed."""
    import ipmc_opt.cli

    def install(exc):
        def raise_it(*a, **k):
            raise exc

        monkeypatch.setattr(ipmc_opt.model.IPMCModel, "simulate", raise_it)

    return install


@pytest.mark.parametrize("exc, status, needles", [
    (TypeError("unsupported operand"), 3, ["internal error: TypeError: unsupported operand", "--debug"]),
    (KeyError("x"), 3, ["internal error: KeyError"]),
    (MemoryError("Unable to allocate 47.7 GiB for an array with shape (80000, 80000)"), 3,
     ["out of memory", "47.7 GiB"]),
    (OverflowError("math range error"), 2, ["too large", "units"]),
    (RecursionError("maximum recursion depth exceeded"), 2, ["nested too deeply"]),
    (NumericalError("x = nan is not finite"), 1, ["numerical failure", "x = nan"]),
])
def test_unexpected_exceptions_become_one_line(exc, status, needles, failing, tmp_path, capsys):
    failing(exc)
    code, _, err = run(SIM + ["--out", tmp_path / "r.csv"], capsys)
    assert code == status, err
    assert len(err.strip().splitlines()) == 1 and "Traceback" not in err, err
    for needle in needles:
        assert needle in err
    assert not (tmp_path / "r.csv").exists()


def test_real_memory_error_reports_the_size(monkeypatch, tmp_path, capsys):
    import ipmc_opt.cli

    monkeypatch.setattr(ipmc_opt.model.IPMCModel, "simulate", lambda *a, **k: np.ones((10**7, 10**7)))
    code, _, err = run(SIM + ["--out", tmp_path / "r.csv"], capsys)
    assert code == 3 and "out of memory" in err and "TiB" in err, err


@pytest.mark.parametrize("how", ["flag-before", "flag-after", "env"])
def test_debug_shows_the_traceback(how, failing, tmp_path, capsys, monkeypatch):
    failing(TypeError("boom"))
    argv = SIM + ["--out", tmp_path / "r.csv"]
    if how == "flag-before":
        argv = ["--debug"] + argv
    elif how == "flag-after":
        argv = argv + ["--debug"]
    else:
        monkeypatch.setenv("IPMC_DEBUG", "1")
    code, _, err = run(argv, capsys)
    assert code == 3 and "Traceback" in err and "TypeError: boom" in err


def test_entry_point_in_a_subprocess(tmp_path):
    """The real interpreter entry: bad input is one line and exit 2, a hostile params file too."""
    params = tmp_path / "p.json"
    params.write_text("[" * 100000 + "]" * 100000)
    env = dict(os.environ, PYTHONPATH=str(Path(__file__).resolve().parents[1]))
    for extra, needle in ((["--rate", "nan"], "rate"), (["--params", str(params)], "nested too deeply")):
        proc = subprocess.run([sys.executable, "-m", "ipmc_cli"] + SIM + ["--out", str(tmp_path / "r.csv")] + extra,
                              capture_output=True, text=True, env=env, timeout=120)
        assert proc.returncode == 2, proc.stderr
        assert needle in proc.stderr and len(proc.stderr.strip().splitlines()) == 1, proc.stderr
    assert not (tmp_path / "r.csv").exists()


def test_two_concurrent_processes_cannot_both_claim_an_output(tmp_path):
    """Two ``ipmc simulate`` processes with the same --out: exactly one succeeds, the file is whole."""
    out = tmp_path / "r.csv"
    env = dict(os.environ, PYTHONPATH=str(Path(__file__).resolve().parents[1]))
    argv = [sys.executable, "-m", "ipmc_cli"] + SIM + ["--out", str(out)]
    procs = [subprocess.Popen(argv + ["--amplitude", a], stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True,
                              env=env) for a in ("1", "2")]
    results = [(p.wait(timeout=300), p.stderr.read()) for p in procs]
    codes = sorted(code for code, _ in results)
    assert codes == [0, 2], results
    loser = next(err for code, err in results if code == 2)
    assert "exists" in loser or "appeared while this command ran" in loser
    text = out.read_text()
    assert text.startswith("# sample: simulated") and text.endswith("\n")
    assert no_temporaries(tmp_path)


def test_real_divergence_is_exit_1_for_simulate_and_validate(tmp_path, capsys):
    """V_0 = 1 uV is admissible but sinh(3 V / 1 uV) overflows: the model returns NaN, nothing is written."""
    data = tmp_path / "d.csv"
    assert run(SIM + ["--out", data], capsys)[0] == 0
    status, _, err = run(SIM + ["--set", "V_0=1e-6", "--amplitude", "3", "--out", tmp_path / "n.csv",
                                "--plot", tmp_path / "n.png"], capsys)
    assert status == 1 and "numerical failure" in err and "current" in err and "nan" in err, err
    assert not (tmp_path / "n.csv").exists() and not (tmp_path / "n.png").exists()
    params = tmp_path / "p.json"
    Parameters.reference().replace(V_0=1e-6).to_json(params)
    out = tmp_path / "v.json"
    status, _, err = run(["validate", params, data, "--n-segments", "3", "--max-nrmse", "0.05", "--out", out], capsys)
    assert status == 1 and "NRMSE" in err and "nan" in err, err
    assert not out.exists() and no_temporaries(tmp_path)


def test_a_subcommand_module_that_does_not_import_is_exit_3(monkeypatch, capsys):
    def broken():
        raise AttributeError("module 'x' has no attribute 'y'")

    monkeypatch.setattr(ipmc_cli, "build_parser", broken)
    status = ipmc_cli.main(["simulate", "step", "--out", "x.csv"])
    err = capsys.readouterr().err
    assert status == 3 and "internal error: AttributeError" in err and len(err.strip().splitlines()) == 1


def test_identify_with_a_nan_in_its_result_exits_1_without_files(tmp_path, capsys, monkeypatch):
    """A NaN anywhere in the result (here an NRMSE) is refused by the strict writer: exit 1, no JSON, no figure."""
    import identification.fit

    data = tmp_path / "d.csv"
    assert run(SIM + ["--duration", "0.3", "--out", data], capsys)[0] == 0
    real_fit = identification.fit.IPMCIdentifier.fit

    def fit_then_spoil(self, experiments):
        out = real_fit(self, experiments)
        channel = next(iter(self.result_.fit["d.csv"]))
        self.result_.fit["d.csv"][channel]["nrmse"] = float("nan")
        return out

    monkeypatch.setattr(identification.fit.IPMCIdentifier, "fit", fit_then_spoil)
    out, fig = tmp_path / "r.json", tmp_path / "r.png"
    status, _, err = run(["identify", data, "--out", out, "--plot", fig, "--free", "c_A", "--n-segments", "3",
                          "--quiet"], capsys)
    assert status == 1 and "numerical failure" in err and "nrmse = nan" in err, err
    assert not out.exists() and not fig.exists() and no_temporaries(tmp_path)


@pytest.mark.slow
@pytest.mark.parametrize("signame, status, word", [("SIGINT", 130, "interrupted"), ("SIGTERM", 143, "terminated")])
def test_interrupt_or_terminate_during_the_work_writes_nothing(signame, status, word, tmp_path):
    """SIGINT / SIGTERM to a running ``ipmc simulate``: exit 130 / 143, no result, no figure, no temporary file.

    The child says "ready" once every module is imported; from then on a signal
    anywhere (parsing, checking, simulating, staging) must end the run. CasADi
    finishes its current call before Python sees the signal, so the run can last
    until the simulation returns (a few seconds). The record (10^6 samples) is
    long enough that the compiled model cannot finish before the signal.
    """
    import signal
    import time

    out, fig = tmp_path / "r.csv", tmp_path / "r.png"
    env = dict(os.environ, PYTHONPATH=str(Path(__file__).resolve().parents[1]))
    argv = ["simulate", "step", "--duration", "1000", "--n-segments", "10", "--out", str(out), "--plot", str(fig)]
    # everything imported first: Python drops a KeyboardInterrupt raised inside an import lock callback
    code = ("import sys, ipmc_cli, matplotlib.figure; ipmc_cli.build_parser(); print('ready', flush=True); "
            f"sys.exit(ipmc_cli.main({argv!r}))")
    proc = subprocess.Popen([sys.executable, "-c", code], stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True,
                            env=env)
    assert proc.stdout.readline().strip() == "ready"
    time.sleep(0.5)
    proc.send_signal(getattr(signal, signame))
    _, err = proc.communicate(timeout=240)
    assert proc.returncode == status and word in err, err
    assert not out.exists() and not fig.exists() and no_temporaries(tmp_path)


def test_special_files_are_never_replaced(tmp_path, capsys):
    status, _, err = run(SIM + ["--out", tmp_path / "r.csv", "--plot", "/dev/null",
                                "--force"], capsys)
    assert status == 2 and "/dev/null" in err, err
    assert not (tmp_path / "r.csv").exists()


def test_library_writers_are_atomic_strict_and_keep_the_mode(tmp_path):
    from ipmc_opt.fileio import write_json_atomic

    path = tmp_path / "p.json"
    path.write_text("{}")
    path.chmod(0o640)
    Parameters.reference().to_json(path)
    assert stat.S_IMODE(path.stat().st_mode) == 0o640
    assert Parameters.from_json(path)["c_A"] == Parameters.reference()["c_A"]
    with pytest.raises(NumericalError):
        write_json_atomic(path, {"x": float("nan")})
    assert Parameters.from_json(path)["c_A"] == Parameters.reference()["c_A"]  # untouched by the failed write
    assert no_temporaries(tmp_path)


def test_design_of_an_evaluated_device_with_a_nan_performance_exits_1_without_a_file(tmp_path, capsys, monkeypatch):
    # an infinity in a design record means "unbounded" (written as null); a NaN is a failed evaluation
    import design.cli
    import design.pipeline

    real = design.pipeline._BUILDERS["finger"]

    def spoiled(spec, **kw):
        record, native = real(spec, **kw)
        record["performance"] = {**record.get("performance", {}), "spoiled": float("nan")}
        return record, native

    monkeypatch.setitem(design.pipeline._BUILDERS, "finger", spoiled)
    out = tmp_path / "f.json"
    status, _, err = run(["design", "finger", "--out", out], capsys)
    assert status == 1 and "nan" in err.lower(), err
    assert not out.exists() and no_temporaries(tmp_path)
