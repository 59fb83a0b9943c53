"""Sphinx configuration of the ipmc-opt documentation site.

Build from the repository root with ``sphinx-build -W -b html docs docs/_build/html``
(the test suite does the same in tests/test_docs.py). The notebooks in
``notebooks/`` (linked here as ``docs/notebooks``) are executed once by the build
(myst-nb, cached per build folder) and rendered with their outputs; the executed
copies land in ``<build>/jupyter_execute`` and tests/test_notebooks.py checks those
instead of running the notebooks a second time.
"""

from __future__ import annotations

import os
import re
import sys
from importlib.metadata import PackageNotFoundError, version as _version
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))  # ipmc_cli (a top-level module) for sphinx-argparse and autodoc

project = "ipmc-opt"
author = "the ipmc-opt developers"
copyright = "ipmc-opt developers, MIT licence"
try:
    release = _version("ipmc-opt")
except PackageNotFoundError:  # building from a source tree that is not pip-installed
    release = "0.1.0"
version = release

extensions = [
    "myst_nb",
    "numpydoc",
    "sphinx.ext.autodoc",
    "sphinx.ext.autosummary",
    "sphinx.ext.mathjax",
    "sphinxarg.ext",
    # MathJax copied into the site (_static/mathjax), so the equations render offline
    "sphinx-mathjax-offline",
]

exclude_patterns = ["_build", "**/.ipynb_checkpoints", "api/generated/*.rst.tmp"]
source_suffix = {".rst": "restructuredtext", ".md": "myst-nb", ".ipynb": "myst-nb"}
root_doc = "index"

# ---- MyST / notebooks ----------------------------------------------------------------
myst_enable_extensions = ["dollarmath", "amsmath", "colon_fence", "deflist"]
myst_heading_anchors = 3
# Executed once per build folder ("cache": a rebuild only re-runs changed notebooks);
# IPMC_DOCS_EXECUTE=off renders them without outputs for a quick look at the text.
nb_execution_mode = os.environ.get("IPMC_DOCS_EXECUTE", "cache")
nb_execution_timeout = 600
nb_execution_raise_on_error = True
nb_execution_in_temp = True  # notebooks that write files do it in a temporary folder, not in the repository
nb_merge_streams = True

# ---- API reference -------------------------------------------------------------------
autosummary_generate = True
autosummary_imported_members = False
# Package pages document only what the package itself defines: a package re-exports names
# such as identification.curve_fit that are also the names of its submodules.
autodoc_default_options = {"members": True, "show-inheritance": False, "ignore-module-all": True}
autodoc_typehints = "none"  # numpydoc sections carry the types
numpydoc_show_class_members = False
numpydoc_class_members_toctree = False
numpydoc_xref_param_type = False

# ---- HTML ----------------------------------------------------------------------------
html_theme = "pydata_sphinx_theme"
html_title = f"ipmc-opt {release}"
html_static_path: list[str] = []
html_theme_options = {
    "navigation_with_keys": False,
    "show_toc_level": 2,
    "header_links_before_dropdown": 5,
}
# The guide pages have no sub-pages: no empty "section navigation" column beside them.
html_sidebars = {"*": [], "notebooks/*": []}


# ---- docstrings written for help() as well -------------------------------------------
# Docstrings use |x| for absolute values (readable in help()); in reStructuredText that is a
# substitution reference. Outside inline literals, show the bars as text instead.
_ABS = re.compile(r"(?<![|`\\])\|([^|`\n]{1,40})\|(?![|`_])")


def _literal_bars(app, what, name, obj, options, lines):
    for i, line in enumerate(lines):
        parts = line.split("``")
        # even parts are outside ``inline literals``
        lines[i] = "``".join(_ABS.sub(r"\\|\1\\|", p) if k % 2 == 0 else p for k, p in enumerate(parts))


def setup(app):
    app.connect("autodoc-process-docstring", _literal_bars, priority=100)
