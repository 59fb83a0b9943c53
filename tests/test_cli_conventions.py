"""CLI conventions of issue 12: plain help texts, progress on stderr, human units on screen, tables and --plot."""

import argparse
import io
import json

import numpy as np
import pytest

import ipmc_cli
from ipmc_opt.clihelp import plain
from ipmc_opt.progress import Progress, report_step
from ipmc_opt.units import human


def _parsers(parser):
    yield parser
    for action in parser._actions:
        if isinstance(action, argparse._SubParsersAction):
            for sub in action.choices.values():
                yield from _parsers(sub)


def test_no_subcommand_help_shows_rst_markup(capsys):
    parsers = list(_parsers(ipmc_cli.build_parser()))
    assert {"design", "tune", "simulate"} <= {p.prog.split()[-1] for p in parsers}
    for p in parsers:
        text = p.format_help()
        assert "``" not in text and ":class:" not in text and ":func:" not in text, p.prog
    # the raw docstring does have the markup: the helper is what removes it
    import design.cli
    assert "``" in design.cli.__doc__


def test_plain_strips_literals_roles_links_and_block_markers():
    text = "Use ``--out`` with `Parameters` (:class:`~ipmc_opt.Parameters`), see `docs <https://x.org>`_::\n\n::\n  ipmc x"
    assert plain(text) == "Use --out with Parameters (Parameters), see docs (https://x.org):\n\n  ipmc x"
    assert plain(None) is None


def test_human_units():
    assert human(6.16298e-10, "m^3/s") == "36.98 uL/min"
    assert human(2e-3, "m") == "2 mm" and human(2e-5, "m") == "20 um"
    assert human(5e-4, "N") == "500 uN" and human(2e-3, "N") == "2 mN"
    assert human(0.12217304763960307, "rad") == "7 deg" and human(0.0123, "A") == "12.3 mA"
    assert human(3.0, "V") == "3 V" and human(None, "m") == "-"


def test_progress_writes_one_line_per_step_without_a_terminal_and_nothing_when_quiet():
    out = io.StringIO()  # not a terminal: plain lines
    with Progress("ipmc job", total=2, unit="iteration", stream=out):
        report_step("J = 1")
        report_step("J = 0.5")
    report_step("outside: nobody listens")  # a no-op without an active Progress
    lines = out.getvalue().splitlines()
    assert len(lines) == 2 and lines[0].startswith("ipmc job: iteration 1/2 (") and lines[1].endswith("J = 0.5")
    quiet = io.StringIO()
    with Progress("ipmc job", quiet=True, stream=quiet):
        report_step("J = 1")
    assert quiet.getvalue() == ""
    bar = io.StringIO()
    with Progress("ipmc job", total=3, stream=bar, bar=True):  # a terminal gets the tqdm bar instead
        report_step("J = 1")
    assert "ipmc job" in bar.getvalue() and "1/3" in bar.getvalue()


def test_tune_stability_prints_a_table_writes_a_plot_and_reports_progress(tmp_path, capsys):
    out, fig = tmp_path / "st.json", tmp_path / "st.png"
    assert ipmc_cli.main(["tune", "stability", "--runs", "2", "--scheduler", "none", "--out", str(out),
                          "--plot", str(fig)]) == 0
    captured = capsys.readouterr()
    assert "destabilised runs                0" in captured.out and "improvement J_initial/J_final" in captured.out
    # the runs are tasks of ipmc_opt.parallel's runner: one progress line per finished run, without a terminal
    progress = [ln for ln in captured.err.splitlines() if ln.startswith("ipmc tune stability: [")]
    assert len(progress) == 2 and progress[-1].startswith("ipmc tune stability: [2/2] seed 1: done")
    assert fig.stat().st_size > 10_000 and fig.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    data = json.loads(out.read_text())
    assert len(data["improvement_ratios"]) == 2 and min(data["improvement_ratios"]) > 1
    quiet = tmp_path / "q.json"
    assert ipmc_cli.main(["tune", "stability", "--runs", "1", "--scheduler", "none", "--quiet", "--out", str(quiet)]) == 0
    assert capsys.readouterr().err == ""


def test_tune_case_prints_human_units_and_keeps_si_in_the_file(tmp_path, capsys):
    out = tmp_path / "pos.json"
    assert ipmc_cli.main(["tune", "position", "--out", str(out), "--quiet"]) == 0
    text = capsys.readouterr().out
    assert "rms_error [um]" in text and "um^2" in text and "m^2" not in text.replace("um^2", "")
    data = json.loads(out.read_text())
    assert data["criterion"]["unit"] == "m^2" and "rms_error_m" in data["comparison"]["tuned"]


def test_design_prints_human_units_and_progress(tmp_path, capsys):
    out = tmp_path / "man.json"
    assert ipmc_cli.main(["design", "manipulator", "--out", str(out)]) == 0
    captured = capsys.readouterr()
    assert " mm  (bounds " in captured.out and " deg " in captured.out and " mN " in captured.out
    assert captured.err.startswith("ipmc design manipulator: stage 1 (") and "IPOPT solve" in captured.err
    data = json.loads(out.read_text())
    assert data["variables"]["strip_length"]["unit"] == "m" and data["variables"]["strip_length"]["value"] < 0.1


def test_channel_fit_tells_the_noise_floor_from_a_model_error():
    import numpy as np

    from identification.report import channel_fit, fit_lines

    rng = np.random.default_rng(1)
    t = np.linspace(0.0, 2.0, 2000)
    truth = 1e-3 * np.sin(2 * np.pi * t)
    data = truth + 2e-5 * rng.standard_normal(t.size)
    at_floor = channel_fit(truth, data, sigma=2e-5)
    assert at_floor["rms_over_sigma"] == pytest.approx(1.0, abs=0.05)
    assert channel_fit(truth, data)["rms_over_sigma"] == pytest.approx(1.0, abs=0.1)  # sigma from the record
    # a 10 % gain error: RMS 0.1 * 1 mm / sqrt(2) = 71 um over 20 um of noise, i.e. sqrt(1 + 3.54^2) = 3.7
    missing = channel_fit(0.9 * truth, data, sigma=2e-5)
    assert missing["rms_over_sigma"] == pytest.approx(np.hypot(1.0, 1e-4 / np.sqrt(2) / 2e-5), rel=0.03)
    lines = fit_lines({"a.csv": {"displacement_m": at_floor}})
    assert lines[0] == f"a.csv: displacement_m NRMSE {100 * at_floor['nrmse']:.3f} %, RMS/sigma " \
                       f"{at_floor['rms_over_sigma']:.2f}"
    assert "noise floor" in lines[-1]


def test_simulate_prints_human_units_and_writes_si(tmp_path, capsys):
    out = tmp_path / "sim.csv"
    assert ipmc_cli.main(["simulate", "step", "--duration", "1", "--rate", "200", "--n-segments", "6",
                          "--out", str(out)]) == 0
    text = capsys.readouterr().out
    assert " mA, peak displacement " in text and " mm, peak blocked force " in text and "uN" in text
    assert "displacement_m" in out.read_text()


def test_identify_reports_each_lm_iteration_with_cost_and_step_on_stderr(tmp_path, capsys):
    # Without a terminal: one line per Levenberg-Marquardt iteration (iteration, cost, step), silent with --quiet.
    from conftest import EXAMPLE_DATA

    data = [str(EXAMPLE_DATA / "A_step_1V.csv")]
    out = tmp_path / "r.json"
    ipmc_cli.main(["identify", *data, "--free", "c_A,r_c", "--max-iter", "3", "--out", str(out)])
    err = capsys.readouterr().err
    lines = [ln for ln in err.splitlines() if ln.startswith("ipmc identify: iteration ")]
    assert lines and "LM iteration 1: cost " in lines[0] and ", step " in lines[0]
    costs = [float(ln.split("cost ")[1].split(",")[0]) for ln in lines if "LM iteration" in ln]
    assert all(c > 0 for c in costs)
    quiet = tmp_path / "q.json"
    ipmc_cli.main(["identify", *data, "--free", "c_A,r_c", "--max-iter", "3", "--quiet", "--out", str(quiet)])
    assert "LM iteration" not in capsys.readouterr().err


def test_renamed_identify_options_keep_working_and_say_so(tmp_path, capsys):
    # --solver / --max-iterations are the old spellings of --method / --max-iter: same result, one line each
    from conftest import EXAMPLE_DATA

    data = [str(EXAMPLE_DATA / "A_step_1V.csv")]
    new, old = tmp_path / "new.json", tmp_path / "old.json"
    common = ["--free", "c_A", "--quiet"]
    ipmc_cli.main(["identify", *data, *common, "--method", "lm", "--max-iter", "2", "--out", str(new)])
    assert "deprecated" not in capsys.readouterr().err
    ipmc_cli.main(["identify", *data, *common, "--solver", "lm", "--max-iterations", "2", "--out", str(old)])
    err = capsys.readouterr().err
    assert "--solver is deprecated; use --method" in err and "--max-iterations is deprecated; use --max-iter" in err
    a, b = json.loads(new.read_text()), json.loads(old.read_text())
    assert a["parameters"]["c_A"]["value"] == b["parameters"]["c_A"]["value"]


def test_identifier_old_keywords_warn_and_work():
    import warnings

    from identification import IPMCIdentifier
    from identification.least_squares import levenberg_marquardt

    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always")
        est = IPMCIdentifier(solver="ipopt", max_iterations=7)
    messages = [str(w.message) for w in caught if issubclass(w.category, DeprecationWarning)]
    assert any("use method=" in m for m in messages) and any("use max_iter=" in m for m in messages)
    assert est.method == "ipopt" and est.max_iter == 7
    with pytest.warns(DeprecationWarning, match="IPMCIdentifier.solver is deprecated"):
        assert est.solver == "ipopt"
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        IPMCIdentifier(method="lm", max_iter=3)
    with pytest.warns(DeprecationWarning, match="max_iter"):
        res = levenberg_marquardt(lambda x: (x - 1.0, np.eye(2)), [0.0, 0.0], max_iterations=5)
    assert np.allclose(res.x, 1.0)
