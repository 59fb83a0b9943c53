"""The documentation site builds from the repository alone with no warnings, has every page,
renders its equations offline, and (with Chromium present) looks like a page in a browser."""

from __future__ import annotations

import re
import subprocess
import tempfile

import numpy as np
import pytest

from conftest import NOTEBOOKS, REPO, find_chromium

pytestmark = [pytest.mark.slow, pytest.mark.xdist_group("docs")]

PAGES = ("index", "install", "quickstart", "data-formats", "cli", "model", "sensing", "devices", "tuning", "benchmarks", "api")


def test_every_page_is_built(docs_build):
    html = docs_build / "html"
    for page in PAGES:
        assert (html / f"{page}.html").is_file(), page
    for nb in NOTEBOOKS:
        assert (html / "notebooks" / f"{nb.stem}.html").is_file(), nb.name
    # the API reference is generated from the docstrings, module by module
    for module in ("ipmc_opt.model", "ipmc_opt.linear", "identification.fit", "design.micropump", "tuning.ift"):
        page = html / "api" / "generated" / f"{module}.html"
        assert page.is_file(), module
    assert "IPMCModel.simulate" in (html / "api" / "generated" / "ipmc_opt.model.html").read_text(encoding="utf-8")


def test_command_line_page_lists_every_subcommand(docs_build):
    import ipmc_cli

    text = (docs_build / "html" / "cli.html").read_text(encoding="utf-8")
    parser = ipmc_cli.build_parser()
    commands = next(a for a in parser._actions if a.dest == "command").choices
    assert {"simulate", "linearize", "identify", "validate", "report"} <= set(commands)
    for name in commands:
        assert re.search(rf">\s*{re.escape(name)}\b", text), f"ipmc {name} is missing from cli.html"


def test_math_is_served_with_the_site(docs_build):
    html = docs_build / "html"
    page = (html / "model.html").read_text(encoding="utf-8")
    src = re.search(r'<script[^>]+src="([^"]*mathjax[^"]*)"', page)
    assert src and not src.group(1).startswith("http"), "MathJax must load from the site, not a CDN"
    assert (html / src.group(1)).is_file()


def _chromium(args: list[str], timeout: int = 120) -> subprocess.CompletedProcess:
    with tempfile.TemporaryDirectory() as profile:
        return subprocess.run([find_chromium(), "--headless", "--no-sandbox", "--disable-gpu", "--no-first-run",
                               "--disable-background-networking", "--disable-component-update", "--disable-sync",
                               f"--user-data-dir={profile}", "--hide-scrollbars", "--virtual-time-budget=8000", *args],
                              capture_output=True, text=True, timeout=timeout)


@pytest.mark.skipif(find_chromium() is None, reason="no Chromium on PATH (apt-get install chromium)")
def test_pages_render_in_a_browser(docs_build, tmp_path):
    from PIL import Image

    html = docs_build / "html"
    # the equations are typeset (MathJax ran, from the local copy, with the network unused)
    dom = _chromium(["--dump-dom", (html / "model.html").as_uri()]).stdout
    assert dom.count("<mjx-container") > 20, "MathJax did not typeset the model page"
    for page in ("index", "model"):
        png = tmp_path / f"{page}.png"
        run = _chromium(["--window-size=1280,1600", f"--screenshot={png}", (html / f"{page}.html").as_uri()])
        assert run.returncode == 0 and png.is_file(), run.stderr[-2000:]
        pixels = np.asarray(Image.open(png).convert("L"), dtype=float)
        inked = np.flatnonzero((pixels < 128).mean(axis=1) > 0.002)
        assert inked.size > 300 and inked.max() - inked.min() > 1000, f"{page}.html rendered (nearly) blank"
