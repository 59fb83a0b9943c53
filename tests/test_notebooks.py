"""Every notebook in notebooks/ runs from a fresh kernel without error.

The documentation build (tests/conftest.py ``docs_build``) executes each notebook once,
raising on any cell error, and keeps the executed copy in ``<build>/jupyter_execute``;
these tests check those copies instead of running the notebooks a second time.
"""

from __future__ import annotations

import pytest

from conftest import NOTEBOOKS

nbformat = pytest.importorskip("nbformat")


def test_notebooks_exist():
    assert len(NOTEBOOKS) >= 3, [p.name for p in NOTEBOOKS]


@pytest.mark.slow
@pytest.mark.xdist_group("docs")
@pytest.mark.parametrize("path", NOTEBOOKS, ids=[p.stem for p in NOTEBOOKS])
def test_notebook_executes(path, docs_build):
    executed = docs_build / "jupyter_execute" / "notebooks" / path.name
    assert executed.is_file(), f"the docs build did not execute {path.name}"
    nb = nbformat.read(executed, as_version=4)
    code = [c for c in nb.cells if c.cell_type == "code" and c.source.strip()]
    source = nbformat.read(path, as_version=4)
    assert len(code) == sum(1 for c in source.cells if c.cell_type == "code" and c.source.strip())
    assert all(c.get("execution_count") for c in code), "every code cell ran"
    errors = [o for c in code for o in c.get("outputs", []) if o.get("output_type") == "error"]
    assert not errors
    figures = sum(1 for c in code for o in c.get("outputs", []) if "image/png" in o.get("data", {}))
    assert figures >= 1, "a walk-through should show at least one figure"
    page = (docs_build / "html" / "notebooks" / f"{path.stem}.html").read_text(encoding="utf-8")
    assert page.count("<img") >= figures, "the rendered page shows the notebook's figures"
