"""Constants and fixtures shared by the test files.

Paths are resolved from this file, so the suite runs from any working
directory and from a clone with nothing beside it.
"""

from __future__ import annotations

import shutil
from pathlib import Path

import pytest

import ipmc_opt

#: Repository root (the folder holding pyproject.toml).
REPO = Path(__file__).resolve().parents[1]
#: The shipped synthetic example measurements.
EXAMPLE_DATA = REPO / "examples" / "data"
#: Generating parameters of the example data (an identify-compatible parameter file).
TRUE_PARAMETERS = EXAMPLE_DATA / "TRUE_PARAMETERS.json"
#: Held-out example record for validation.
VALIDATION_DATA = EXAMPLE_DATA / "validation"
#: Walk-through notebooks, executed by tests/test_notebooks.py and rendered by the docs.
NOTEBOOKS = sorted((REPO / "notebooks").glob("*.ipynb"))
#: The reference strip of the model documentation [m].
REFERENCE_GEOMETRY = ipmc_opt.Geometry(length=30e-3, width=5e-3, thickness=0.2e-3)
#: White sensor noise of the example data (examples/make_example_data.py) [SI].
EXAMPLE_NOISE = {"current_A": 2e-4, "displacement_m": 1.5e-6, "force_N": 1e-4}


def find_chromium() -> str | None:
    """Path of a headless-capable Chromium, or None (the screenshot tests then skip)."""
    for name in ("chromium", "chromium-browser", "google-chrome", "google-chrome-stable"):
        path = shutil.which(name)
        if path:
            return path
    return None


@pytest.fixture
def run_cli(capsys):
    """Run ``ipmc`` in-process: ``run_cli(argv) -> (exit status, stdout, stderr)``."""
    import ipmc_cli

    def run(argv: list[str]) -> tuple[int, str, str]:
        code = ipmc_cli.main([str(a) for a in argv])
        captured = capsys.readouterr()
        return code, captured.out, captured.err

    return run


@pytest.fixture(scope="session")
def reference_params() -> ipmc_opt.Parameters:
    """The reference strip's parameter set."""
    return ipmc_opt.Parameters.reference()


def _source_tree(dest: Path) -> Path:
    """Copy the files a clone would have (tracked, plus new files not ignored) to ``dest``.

    Building there proves the site needs nothing beside the repository. Outside a git
    checkout (an unpacked archive) the repository itself is used.
    """
    import subprocess

    try:
        listed = subprocess.run(["git", "ls-files", "-z", "--cached", "--others", "--exclude-standard"], cwd=REPO,
                                capture_output=True, check=True, timeout=60).stdout.decode().split("\0")
    except (OSError, subprocess.SubprocessError):
        return REPO
    for name in filter(None, listed):
        src = REPO / name
        if src.is_symlink():
            (dest / name).parent.mkdir(parents=True, exist_ok=True)
            (dest / name).symlink_to(src.readlink())
        elif src.is_file():
            (dest / name).parent.mkdir(parents=True, exist_ok=True)
            shutil.copy2(src, dest / name)
    return dest


@pytest.fixture(scope="session")
def docs_build(tmp_path_factory) -> Path:
    """Build the documentation once per test session, warnings as errors; return the build folder.

    The build executes the notebooks (myst-nb); ``<build>/jupyter_execute`` then holds the
    executed copies, which tests/test_notebooks.py checks instead of running them again.
    Tests that use this fixture carry ``@pytest.mark.xdist_group("docs")``, so under
    ``pytest -n auto`` one worker builds it for all of them.
    """
    import subprocess
    import sys

    root = _source_tree(tmp_path_factory.mktemp("clone"))
    out = tmp_path_factory.mktemp("docs_build")
    env = {k: v for k, v in __import__("os").environ.items() if k != "IPMC_DOCS_EXECUTE"}
    run = subprocess.run([sys.executable, "-m", "sphinx", "-W", "--keep-going", "-q", "-b", "html",
                          str(root / "docs"), str(out / "html")], capture_output=True, text=True, env=env, timeout=1800)
    if run.returncode != 0:
        pytest.fail(f"sphinx-build -W failed (exit {run.returncode}):\n{run.stderr[-6000:]}", pytrace=False)
    return out


@pytest.fixture(scope="session")
def example_fit():
    """The README's main job fitted once (every example record, all 13 parameters free).

    Returns ``(identifier, true parameters, model of strip A)``: the fitted
    `IPMCIdentifier` (``params_``, ``covariance_``, ``free_names_``), the
    generating parameters, and an `IPMCModel` with the geometry of the
    ``A_*`` records. Used by the self-sensing tests to draw parameter errors
    from an identification's covariance.
    """
    import json

    from identification.data import read_experiment
    from identification.fit import IPMCIdentifier

    fit = IPMCIdentifier().fit([read_experiment(f) for f in sorted(EXAMPLE_DATA.glob("*.csv"))])
    assert fit.result_.converged, fit.result_.solver
    truth = ipmc_opt.Parameters.from_dict(json.loads(TRUE_PARAMETERS.read_text()))
    geometry = read_experiment(EXAMPLE_DATA / "A_step_1V.csv").geometry
    return fit, truth, ipmc_opt.IPMCModel(geometry)
