"""The repository stands on its own: a clone with nothing beside it has its data and its docs."""

from __future__ import annotations

import re

from conftest import REPO

NIST = REPO / "tests" / "data" / "nist"
# Paths that climb out of the repository (the former layout kept data and specifications there).
OUTSIDE = re.compile(r"\.\./shared|shared/(docs|data)|parents\[1\]\.parent|parents\[2\]")


def test_nist_reference_data_ship_with_the_repository():
    files = sorted(NIST.glob("*.dat"))
    assert len(files) == 27, [f.name for f in files]
    for f in files:
        head = f.read_text(encoding="ascii", errors="replace").splitlines()[0]
        assert head.startswith("NIST/ITL StRD"), f.name
    assert "public domain" in (NIST / "README.md").read_text(encoding="utf-8")


def test_tests_and_benchmarks_read_nothing_outside_the_repository():
    offenders = []
    for folder in ("tests", "benchmarks", "examples"):
        for path in sorted((REPO / folder).rglob("*.py")):
            if path.name == "test_repository.py":
                continue
            for k, line in enumerate(path.read_text(encoding="utf-8").splitlines(), 1):
                if OUTSIDE.search(line):
                    offenders.append(f"{path.relative_to(REPO)}:{k}: {line.strip()}")
    assert not offenders, "\n".join(offenders)


def test_readme_and_docs_point_into_the_repository():
    pages = [REPO / "README.md", *sorted((REPO / "docs").rglob("*.md")), *sorted((REPO / "docs").glob("*.rst"))]
    pages = [p for p in pages if "_build" not in p.parts and "generated" not in p.parts and "notebooks" not in p.parts]
    assert len(pages) >= 10
    for path in pages:
        text = path.read_text(encoding="utf-8")
        assert not OUTSIDE.search(text), f"{path.relative_to(REPO)} refers to a folder outside the repository"
    assert "docs/" in (REPO / "README.md").read_text(encoding="utf-8")
