"""``ipmc tune``: exit codes, JSON keys, figures and bad input."""

import json

import pytest

import ipmc_cli


def _run(argv, capsys):
    code = ipmc_cli.main(argv)
    out = capsys.readouterr()
    return code, out.out, out.err


def test_case_writes_json_and_figure(tmp_path, capsys):
    out, fig = tmp_path / "m.json", tmp_path / "m.png"
    code, stdout, err = _run(["tune", "manipulator", "--out", str(out), "--plot", str(fig), "--seed", "1"], capsys)
    assert code == 0, err
    d = json.loads(out.read_text())
    assert d["case"] == "manipulator" and d["seed"] == 1 and d["size"] == "ci"
    assert {"initial", "final", "improvement_ratio"} <= set(d["criterion"])
    assert d["criterion"]["final"] < d["criterion"]["initial"]
    assert {"closed_loop_stable_on_model", "rejected_iterations", "unstable_iterations"} <= set(d["stability"])
    assert {"any", "iterations"} == set(d["saturation"])
    assert d["controller"]["final"]["parameters"] and isinstance(d["experiments"], int)
    assert fig.stat().st_size > 1000
    assert "case manipulator" in stdout
    assert [p.name for p in tmp_path.iterdir() if p.name.startswith(".")] == []  # no temp files left


@pytest.mark.parametrize("argv, needle", [
    (["tune", "teleporter"], "unknown case 'teleporter'"),
    (["tune", "position", "--size", "huge"], "--size 'huge'"),
    (["tune", "position", "--seed", "x"], "--seed = 'x' is not an integer"),
    (["tune", "position", "--seed", "-3"], "--seed = -3 is out of range"),
    (["tune", "crosscheck", "--plot", "f.png"], "--plot is only available"),
    (["tune", "stability", "--runs", "0"], "--runs = 0 is out of range"),
])
def test_bad_input_exits_2_with_one_line(tmp_path, capsys, argv, needle):
    out = tmp_path / "r.json"
    code, _, err = _run(argv + ["--out", str(out)], capsys)
    assert code == 2
    assert needle in err and err.startswith("ipmc tune: error:") and err.count("\n") == 1
    assert not out.exists()


def test_missing_output_folder_exits_2(tmp_path, capsys):
    code, _, err = _run(["tune", "position", "--out", str(tmp_path / "no" / "r.json")], capsys)
    assert code == 2 and "does not exist" in err


def test_out_is_required(capsys):
    with pytest.raises(SystemExit) as exc:
        ipmc_cli.main(["tune", "position"])
    assert exc.value.code == 2


def test_stability_subcommand(tmp_path, capsys, monkeypatch):
    # A short study through the CLI (the 50-run study is the same call with the default --runs).
    import tuning.cases.position as pos

    real = pos.stability_study
    monkeypatch.setattr(pos, "stability_study", lambda n_runs, seed, **kw: real(n_runs=n_runs, seed=seed, seconds=2.5,
                                                                                iterations=2))
    out = tmp_path / "s.json"
    code, stdout, err = _run(["tune", "stability", "--out", str(out), "--runs", "2"], capsys)
    assert code == 0, err
    d = json.loads(out.read_text())
    assert d["runs"] == 2 and d["destabilised_runs"] == 0 and "0 of 2" in stdout


@pytest.mark.slow
def test_crosscheck_subcommand(tmp_path, capsys):
    out = tmp_path / "crosscheck.json"
    code, _, err = _run(["tune", "crosscheck", "--out", str(out)], capsys)
    assert code == 0, err
    d = json.loads(out.read_text())
    assert "max_rel_diff_ift_vs_ad" in d["lti_noise_free"] and "max_rel_diff_ift_vs_ad" in d["ipmc_model"]
    assert {"classical", "algorithmic"} <= set(d["experiments_to_target"])


def test_a_stalled_tuning_exits_1_with_one_line(tmp_path, capsys, monkeypatch):
    # A case whose tuner stalled: the result is written, the table printed, and the exit status is 1
    # with a one-line message naming the cause.
    import tuning.cli as cli
    from tuning.cases import CaseResult

    res = CaseResult(case="position", size="ci", seed=0, criterion_initial=1.0, criterion_final=0.5, experiments=3,
                     closed_loop_stable=True, applied_stable=True, rejected_iterations=5, unstable_iterations=0,
                     saturated=False, saturated_iterations=[], controller_initial={}, controller_final={},
                     history=[], status="stalled",
                     status_message="IFTTuner stalled: the measured criterion rose after every step (5 rejections)",
                     comparison={"tuned": {"name": "PID", "J": 0.5}, "alternative": {"name": "PI", "J": 0.6},
                                 "start": {"name": "start", "J": 1.0}})
    monkeypatch.setattr(cli, "run_case", lambda case, size, seed, design=None: res)  # the CLI passes --design
    out = tmp_path / "r.json"
    code, stdout, err = _run(["tune", "position", "--out", str(out)], capsys)
    assert code == 1
    assert err.count("\n") == 1 and "stalled: the measured criterion rose" in err
    d = json.loads(out.read_text())
    assert d["status"] == "stalled" and set(d["comparison"]) == {"tuned", "alternative", "start"}
    assert "alternative / tuned: J x1.2" in stdout
