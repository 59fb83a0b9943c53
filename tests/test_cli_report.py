"""``ipmc report``: every section is in the page, the page is self-contained, the numbers are the
fit's, the output policy holds, and (with Chromium present) the page renders."""

from __future__ import annotations

import base64
import json
import subprocess
import tempfile
from html.parser import HTMLParser
from pathlib import Path

import numpy as np
import pytest

import ipmc_opt
from identification.data import Experiment, write_csv
from identification.html_report import SECTIONS

from conftest import EXAMPLE_DATA, EXAMPLE_NOISE, REFERENCE_GEOMETRY, TRUE_PARAMETERS, VALIDATION_DATA, find_chromium

TRUE = ipmc_opt.Parameters.reference().replace(c_A=30.0)
PNG = b"\x89PNG\r\n\x1a\n"


class _Page(HTMLParser):
    """Section ids, images, table rows and every external reference of an HTML page."""

    def __init__(self, text: str):
        super().__init__()
        self.sections, self.images, self.external, self.rows = [], [], [], []
        self._section = None
        self.text_by_section: dict[str, list[str]] = {}
        self.feed(text)

    def handle_starttag(self, tag, attrs):
        a = dict(attrs)
        if tag == "section":
            self._section = a.get("id")
            self.sections.append(self._section)
            self.text_by_section[self._section] = []
        if tag == "img":
            self.images.append((self._section, a.get("src", "")))
        if tag == "tr":
            self.rows.append(self._section)
        if tag in ("script", "link", "iframe"):
            self.external.append(tag)
        for key in ("src", "href"):
            value = a.get(key) or ""
            if value and not (value.startswith("data:") or value.startswith("#")):
                self.external.append(value)

    def handle_data(self, data):
        if self._section:
            self.text_by_section[self._section].append(data)

    def text(self, section: str) -> str:
        return " ".join(self.text_by_section.get(section, []))


def _check_page(html: str, held_out: str | None) -> _Page:
    page = _Page(html)
    assert page.sections == list(SECTIONS)
    assert not page.external, f"the report must read offline; it refers to {page.external}"
    for section, src in page.images:
        assert src.startswith("data:image/png;base64,"), section
        assert base64.b64decode(src.split(",", 1)[1])[:8] == PNG, section
    # parameter table: a header, the 13 parameters and the sensing coupling gamma_s (tied to alpha_0)
    assert page.rows.count("parameters") == 1 + len(ipmc_opt.PARAM_NAMES) + 1
    for name in ipmc_opt.PARAM_NAMES + ("gamma_s",):
        assert name in page.text("parameters")
    assert any(s == "correlation" for s, _ in page.images)
    assert "Condition number" in page.text("identifiability")
    if held_out:
        assert held_out in page.text("validation")
        assert any(s == "validation" for s, _ in page.images)
    else:
        assert "No held-out files" in page.text("validation")
    return page


@pytest.fixture(scope="module")
def small_fit(tmp_path_factory):
    """A one-parameter fit of a synthetic step (fast), its data and a held-out file."""
    import ipmc_cli

    folder = tmp_path_factory.mktemp("report")
    t = np.arange(120) * 0.01
    v = np.where(t >= 0.1, 1.5, 0.0)
    res = ipmc_opt.IPMCModel(REFERENCE_GEOMETRY, n_segments=4).simulate(t, v, TRUE)
    rng = np.random.default_rng(1)
    noisy = {c: getattr(res, a) + EXAMPLE_NOISE[c] * rng.standard_normal(t.size)
             for c, a in (("current_A", "current"), ("displacement_m", "displacement"))}
    write_csv(Experiment(REFERENCE_GEOMETRY, t, v, noisy, source="step.csv"), folder / "step.csv")
    held = {"current_A": -res.current + EXAMPLE_NOISE["current_A"] * rng.standard_normal(t.size)}
    write_csv(Experiment(REFERENCE_GEOMETRY, t, -v, held, source="held.csv"), folder / "held.csv")
    code = ipmc_cli.main(["identify", str(folder / "step.csv"), "--out", str(folder / "result.json"), "--free", "c_A,r_c",
                          "--n-segments", "4", "--quiet"])
    assert code == 0
    return folder


def test_report_has_every_section_and_reads_offline(small_fit, run_cli):
    out = small_fit / "report.html"
    code, stdout, err = run_cli(["report", small_fit / "result.json", small_fit / "step.csv", "--validate",
                                 small_fit / "held.csv", "--out", out])
    assert code == 0 and "wrote" in stdout
    # progress without a terminal: one line per stage on stderr
    stages = [ln for ln in err.splitlines() if ln.startswith("ipmc report: stage ")]
    assert len(stages) >= 3 and "covariance and identifiability" in err
    html = out.read_text(encoding="utf-8")
    page = _check_page(html, held_out="held.csv")
    # the table shows the result file's numbers
    result = json.loads((small_fit / "result.json").read_text())
    assert f"{result['parameters']['c_A']['value']:.6g}" in page.text("parameters")
    # the noise-floor column: residual RMS over the fit's weights, about 1 for a correct model
    import re

    fit_html = html.split('id="fit"', 1)[1].split('id="correlation"', 1)[0]
    floors = [float(x) for x in re.findall(r"<td>(\d+\.\d\d)</td></tr>", fit_html)]
    assert len(floors) == 2 and all(0.7 < f < 1.5 for f in floors), floors
    # the recomputed standard errors agree with the fit's own
    assert "agree with the result file within" in html
    note = html.split("agree with the result file within", 1)[1].split("%", 1)[0]
    assert float(note) < 1.0


def test_report_without_held_out_files_says_so(small_fit, run_cli):
    out = small_fit / "no_validation.html"
    code, _, err = run_cli(["report", small_fit / "result.json", small_fit / "step.csv", "--out", out, "--quiet"])
    assert code == 0 and "ipmc report: stage" not in err
    _check_page(out.read_text(encoding="utf-8"), held_out=None)


def test_warnings_are_escaped_not_markup(small_fit, tmp_path, run_cli):
    result = json.loads((small_fit / "result.json").read_text())
    result["warnings"] = ["<script>alert(1)</script> & <b>bold</b>"]
    path = tmp_path / "result.json"
    path.write_text(json.dumps(result))
    code, _, _ = run_cli(["report", path, small_fit / "step.csv", "--out", tmp_path / "r.html"])
    assert code == 0
    html = (tmp_path / "r.html").read_text()
    assert "<script>" not in html and "&lt;script&gt;alert(1)&lt;/script&gt; &amp; &lt;b&gt;bold&lt;/b&gt;" in html


@pytest.mark.parametrize("case", ["exists", "suffix", "missing-data", "not-a-result", "folder"])
def test_bad_input_exits_2_and_writes_nothing(small_fit, tmp_path, run_cli, case):
    out = tmp_path / "report.html"
    result, data = small_fit / "result.json", small_fit / "step.csv"
    if case == "exists":
        out.write_text("keep\n")
    elif case == "suffix":
        out = tmp_path / "report.pdf"
    elif case == "missing-data":
        data = tmp_path / "absent.csv"
    elif case == "not-a-result":
        result = tmp_path / "params.json"
        result.write_text(json.dumps({"c_A": 30.0}))
    elif case == "folder":
        out = tmp_path / "no" / "report.html"
    before = sorted(p.name for p in tmp_path.iterdir())
    code, _, err = run_cli(["report", result, data, "--out", out])
    assert code == 2 and err.startswith("ipmc report: error:")
    assert sorted(p.name for p in tmp_path.iterdir()) == before
    if case == "exists":
        assert out.read_text() == "keep\n"


@pytest.mark.slow
def test_report_on_the_shipped_example(tmp_path, run_cli):
    # a real fit of all 13 parameters on the example files (from the generating values, so it is short)
    files = sorted(EXAMPLE_DATA.glob("*.csv"))
    code, _, _ = run_cli(["identify", *files, "--start", TRUE_PARAMETERS, "--out", tmp_path / "result.json", "--quiet"])
    assert code == 0
    held = sorted(VALIDATION_DATA.glob("*.csv"))
    code, _, _ = run_cli(["report", tmp_path / "result.json", *files, "--validate", *held, "--out", tmp_path / "report.html"])
    assert code == 0
    html = (tmp_path / "report.html").read_text(encoding="utf-8")
    page = _check_page(html, held_out=held[0].name)
    assert page.images.count(("fit", page.images[0][1])) <= 1  # one figure per file, not one repeated
    assert sum(1 for s, _ in page.images if s == "fit") == len(files)
    # the alpha_0 ~ E correlation of the example (separated only by the blocked-force record) is named
    assert "alpha_0 ~ E" in page.text("correlation")


def _screenshot(chromium: str, html: Path, png: Path, height: int) -> None:
    with tempfile.TemporaryDirectory() as profile:
        run = subprocess.run([chromium, "--headless", "--no-sandbox", "--disable-gpu", "--no-first-run",
                              "--disable-background-networking", "--disable-component-update", "--disable-sync",
                              f"--user-data-dir={profile}", "--hide-scrollbars", f"--window-size=1200,{height}",
                              f"--screenshot={png}", html.resolve().as_uri()], capture_output=True, text=True, timeout=120)
    assert run.returncode == 0 and png.is_file(), run.stderr[-2000:]


@pytest.mark.slow
@pytest.mark.skipif(find_chromium() is None, reason="no Chromium on PATH (apt-get install chromium)")
def test_report_renders_in_a_browser(small_fit, tmp_path, run_cli):
    from PIL import Image

    out = small_fit / "browser.html"
    code, _, _ = run_cli(["report", small_fit / "result.json", small_fit / "step.csv", "--validate", small_fit / "held.csv",
                          "--out", out])
    assert code == 0
    png = tmp_path / "report.png"
    _screenshot(find_chromium(), out, png, 4000)
    pixels = np.asarray(Image.open(png).convert("L"), dtype=float)
    assert pixels.shape == (4000, 1200)
    # rendered content, not a blank or error page: dark text and figure pixels spread down the page
    inked = np.flatnonzero((pixels < 128).mean(axis=1) > 0.002)
    assert inked.size > 400 and inked.max() - inked.min() > 2000
