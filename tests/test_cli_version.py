"""``ipmc --version`` prints the installed distribution's version and exits 0."""

from __future__ import annotations

import subprocess
import sys
from importlib.metadata import version

import pytest

import ipmc_cli


def test_version_flag_prints_distribution_version(capsys):
    with pytest.raises(SystemExit) as exc:
        ipmc_cli.main(["--version"])
    assert exc.value.code == 0
    out = capsys.readouterr().out.strip()
    assert out == f"ipmc {version('ipmc-opt')}"
    # the version is the one in pyproject.toml, a dotted release number
    assert out.split()[1].count(".") >= 1 and out.split()[1][0].isdigit()


def test_version_flag_from_a_fresh_process():
    # the console script path: a subprocess sees the same metadata as pip
    run = subprocess.run([sys.executable, "-c", "import sys, ipmc_cli; sys.exit(ipmc_cli.main(['--version']))"],
                         capture_output=True, text=True, timeout=120)
    assert run.returncode == 0, run.stderr
    assert run.stdout.strip() == f"ipmc {version('ipmc-opt')}"
