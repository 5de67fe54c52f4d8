"""Sphinx configuration of jaxba's docs site: the pages in docs/ and the notebooks in
notebooks/, with their stored outputs (nothing is executed), as they read on GitHub.

    pip install -e ".[docs]"
    python -m sphinx -W -b html -c docs . docs/_build/html

The source directory is the repository root so that the notebooks need neither a copy nor a
link; `include_patterns` keeps everything else out. The Markdown pages stay plain Markdown:
the navigation (a toctree, which GitHub would show as a code block) is added to the index page
when Sphinx reads it."""

import importlib.metadata
from pathlib import Path

ROOT = Path(__file__).resolve().parent.parent

project = "jaxba"
author = "the jaxba developers"
copyright = "2026, the jaxba developers"
try:
    release = importlib.metadata.version("jaxba")
except importlib.metadata.PackageNotFoundError:  # a checkout that was never installed
    release = "unreleased"

extensions = ["myst_nb"]
root_doc = "docs/index"
include_patterns = ["docs/*.md", "notebooks/README.md", "notebooks/*.ipynb"]
exclude_patterns = ["docs/_build"]
# Links such as [Solvers](solvers.md#robust-losses-and-weights) resolve as they do on GitHub.
myst_heading_anchors = 4
myst_enable_extensions = ["dollarmath"]
nb_execution_mode = "off"  # the notebooks' stored outputs are shown (tests keep them current)
html_theme = "alabaster"
html_title = f"jaxba {release}"

PAGES = ["getting-started", "concepts", "solvers", "differentiation", "batching", "performance",
         "scaling", "uncertainty", "file-formats", "api"]
NOTEBOOKS = ["/notebooks/README"] + sorted(f"/notebooks/{path.stem}" for path in (ROOT / "notebooks").glob("*.ipynb"))


def _add_navigation(app, docname, source):
    if docname == root_doc:
        entries = "\n".join(PAGES + NOTEBOOKS)
        source[0] += f"\n\n```{{toctree}}\n:hidden:\n:maxdepth: 2\n\n{entries}\n```\n"


def _add_entry_page(app, exception):
    # The root document is docs/index.html; the site's own index.html leads there.
    if exception is None and app.builder.format == "html":
        (Path(app.outdir) / "index.html").write_text(
            '<!DOCTYPE html><meta charset="utf-8"><title>jaxba</title>'
            '<meta http-equiv="refresh" content="0; url=docs/index.html">'
            '<a href="docs/index.html">jaxba documentation</a>\n')


def setup(app):
    app.connect("source-read", _add_navigation)
    app.connect("build-finished", _add_entry_page)
