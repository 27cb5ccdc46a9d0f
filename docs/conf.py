"""Sphinx configuration of the hjb-toolkit documentation site.

Build (warnings are errors): ``bash .ci/docs`` (= ``sphinx-build -W --keep-going -b html docs docs/_build/html``).
Needs the ``[docs]`` extra. The API pages (``docs/api/``) and the CLI reference (``docs/cli/``) are
generated at every build from each package's ``__all__`` and from ``studies.cli.main.build_parser``
(``docs/_ext/``), so neither can drift from the code; the gallery (``docs/gallery/``) is made by
sphinx-gallery from ``examples/plot_*.py``, which it runs.
"""

from __future__ import annotations

import os
import sys
from pathlib import Path

HERE = Path(__file__).resolve().parent
ROOT = HERE.parent
sys.path.insert(0, str(ROOT))
sys.path.insert(0, str(HERE / "_ext"))
os.environ.setdefault("MPLBACKEND", "Agg")

project = "hjb-toolkit"
author = "the hjb-toolkit developers"
copyright = "2026, the hjb-toolkit developers"
release = "0.1.0"

extensions = [
    "myst_parser",
    "sphinx.ext.autodoc",
    "sphinx.ext.napoleon",
    "sphinx.ext.mathjax",
    "sphinx.ext.viewcode",
    "sphinxcontrib.bibtex",
    "sphinx_gallery.gen_gallery",
    "plain_docstrings",
    "api_reference",
    "cli_reference",
]

# No smart quotes: "--out" in a help text or a docstring must not become an en dash.
smartquotes = False

source_suffix = {".rst": "restructuredtext", ".md": "markdown"}
root_doc = "index"
# docs/results/*/runs hold the raw per-run outputs (their own README-less folders); the site links the
# results' README.md pages, and summary.md files are the studies' own reports, linked from them.
exclude_patterns = ["_build", "results/**/superseded-*/**", "results/**/runs/**", "results/**/cells/**", "results/**/summary.md",
                    "results/halfcheetah-ant/ant/**", "results/halfcheetah-ant/halfcheetah/**",
                    "results/halfcheetah-ant/halfcheetah-beta-*/**", "gallery/*.ipynb",
                    "gallery/*.py", "gallery/*.zip", "gallery/*.md5", "gallery/*.json"]

myst_enable_extensions = ["dollarmath", "amsmath", "colon_fence", "deflist"]
myst_heading_anchors = 3

# Google-style sections ("Args:", "Returns:") are what the docstrings use.
napoleon_google_docstring = True
napoleon_numpy_docstring = False
# "Fields:" lists a dataclass's fields in the same "name: description" form as "Args:".
napoleon_custom_sections = [("Fields", "params_style")]
autodoc_member_order = "bysource"
autodoc_typehints = "description"
autodoc_typehints_description_target = "documented"  # types join the Args/Fields entries, no second list
# no-value: a module constant's repr (e.g. rl.losses.LOSSES, a registry) is not documentation
autodoc_default_options = {"no-value": True}

bibtex_bibfiles = ["refs.bib"]
bibtex_default_style = "plain"
bibtex_reference_style = "author_year"

sphinx_gallery_conf = {
    "examples_dirs": str(ROOT / "examples"),
    "gallery_dirs": str(HERE / "gallery"),
    "filename_pattern": r"/plot_",          # run every plot_*.py (each asserts its numbers)
    "ignore_pattern": r"(^|[\\/])your_own_sde\.py$",  # the CLI walk-through of docs/your-own-sde.md, not a gallery page
    "abort_on_example_error": True,
    "download_all_examples": False,
    "remove_config_comments": True,
    "matplotlib_animations": False,
    "within_subsection_order": "FileNameSortKey",
}

html_theme = "furo"
html_title = "hjb-toolkit"
html_static_path: list[str] = []
