"""The documentation cannot rot: every Python block of every page in docs/ runs, and the API
reference names every public name with its current signature.

Each page's ```python blocks run in order in one fresh namespace, from the repository root
(as a reader would run them). ```bash blocks are not run. Blocks that need the shared data
(`../shared/data`) guard themselves and do nothing when it is absent.
"""

import inspect
import re

import pytest

import jaxba
from jaxba import bal, colmap, g2o, ply, synthetic
from conftest import ROOT
from helpers import non_finite_names

DOCS = ROOT / "docs"
PAGES = sorted(DOCS.glob("*.md"))
# Pages whose blocks take more than ~10 s on two cores (compilation of their solves).
SLOW = {"getting-started", "concepts", "solvers", "differentiation", "batching", "performance",
        "file-formats", "uncertainty"}
EXPECTED = {"index", "getting-started", "concepts", "solvers", "differentiation", "batching",
            "performance", "scaling", "file-formats", "api", "uncertainty"}


def python_blocks(text):
    return re.findall(r"^```python\n(.*?)^```", text, flags=re.S | re.M)


def test_every_page_is_there_and_linked_from_the_index():
    assert {p.stem for p in PAGES} == EXPECTED
    index = (DOCS / "index.md").read_text()
    for name in EXPECTED - {"index"}:
        assert f"({name}.md)" in index, f"docs/index.md does not link {name}.md"
    assert "(docs/" in (ROOT / "README.md").read_text(), "README.md does not link docs/"


def _anchors(page):
    """GitHub's heading anchors: lower case, punctuation dropped, spaces to hyphens."""
    text = re.sub(r"^```.*?^```", "", page.read_text(), flags=re.S | re.M)
    headings = re.findall(r"^#+ (.*)$", text, flags=re.M)
    return {re.sub(r"[^\w\- ]", "", h.strip().lower()).replace(" ", "-") for h in headings}


def test_relative_links_resolve():
    for page in PAGES:
        for target, anchor in re.findall(r"\]\(([^)#:]*\.md|)(?:#([^)]*))?\)", page.read_text()):
            linked = DOCS / target if target else page
            assert linked.is_file(), f"{page.name} links {target}, which does not exist"
            if anchor:
                assert anchor in _anchors(linked), f"{page.name} links {target}#{anchor}, no such heading"


# Pages that solve the shipped Ladybug problem to convergence.
OPTIMIZED = {"getting-started", "scaling"}


def _params(page):
    marks = ([pytest.mark.slow] if page.stem in SLOW else []) + ([pytest.mark.optimized] if page.stem in OPTIMIZED else [])
    return pytest.param(page, id=page.stem, marks=marks)


@pytest.mark.parametrize("page", [_params(p) for p in PAGES])
def test_page_python_blocks_run(page, monkeypatch):
    blocks = python_blocks(page.read_text())
    monkeypatch.chdir(ROOT)
    namespace = {"__name__": f"docs_{page.stem.replace('-', '_')}"}
    for k, block in enumerate(blocks):
        try:
            exec(compile(block, f"docs/{page.name} python block {k}", "exec"), namespace)
        except Exception as error:  # say which page and block failed, and show it
            raise AssertionError(f"docs/{page.name}: python block {k} failed:\n{block}") from error
    assert not non_finite_names(namespace), f"docs/{page.name}: results with NaN or inf: {non_finite_names(namespace)}"


# ---------------------------------------------------------------------------------------
# The API reference
# ---------------------------------------------------------------------------------------

MODULES = {"jaxba": jaxba, "jaxba.bal": bal, "jaxba.colmap": colmap, "jaxba.g2o": g2o, "jaxba.ply": ply,
           "jaxba.synthetic": synthetic}


def public_names():
    """Every public name: those `jaxba/__init__.py` exports, and the functions and classes
    defined in each of the bal, colmap, ply and synthetic modules (and their __all__)."""
    names = set()
    for prefix, module in MODULES.items():
        for name in dir(module):
            obj = getattr(module, name)
            if name.startswith("_") or inspect.ismodule(obj):
                continue
            if module is jaxba or getattr(obj, "__module__", None) == module.__name__:
                names.add(f"{prefix}.{name}")
        names |= {f"{prefix}.{name}" for name in getattr(module, "__all__", ())}
    return names


def _resolve(qualified):
    prefix, _, name = qualified.rpartition(".")
    if prefix in MODULES:
        return getattr(MODULES[prefix], name)
    owner = _resolve(prefix)  # a method such as jaxba.Problem.build
    return getattr(owner, name)


def _signature(obj):
    signature = inspect.signature(obj)
    params = [p.replace(annotation=inspect.Parameter.empty) for p in signature.parameters.values()]
    return str(signature.replace(parameters=params, return_annotation=inspect.Signature.empty))


def documented_entries():
    """``{qualified name: signature text or None}`` from the headings of docs/api.md."""
    text = (DOCS / "api.md").read_text()
    entries = {}
    for heading in re.findall(r"^#{3,4} `([^`]+)`", text, flags=re.M):
        name, paren, rest = heading.partition("(")
        entries[name] = "(" + rest if paren else None
    return entries


def test_api_reference_names_every_public_name():
    documented = documented_entries()
    missing = sorted(public_names() - set(documented))
    assert not missing, f"docs/api.md does not document: {missing}"


def test_api_reference_signatures_match_the_code():
    wrong = []
    for name, documented in documented_entries().items():
        obj = _resolve(name)  # raises if docs/api.md names something that does not exist
        if documented is None:
            continue
        actual = _signature(obj)
        if documented != actual:
            wrong.append(f"{name}: docs say {documented}, the code has {actual}")
    assert not wrong, "\n".join(wrong)


@pytest.mark.slow
def test_docs_site_builds_with_every_page_and_the_notebooks_plots(tmp_path):
    """The Sphinx site (docs/conf.py) builds with warnings as errors, so a broken link or an
    unreadable page fails here; every page and notebook is in it, and the notebooks' stored
    plots are shown."""
    import subprocess
    import sys

    pytest.importorskip("sphinx")
    pytest.importorskip("myst_nb")
    out = tmp_path / "html"
    done = subprocess.run([sys.executable, "-m", "sphinx", "-W", "--keep-going", "-q", "-b", "html",
                           "-c", "docs", ".", str(out)], cwd=ROOT, capture_output=True, text=True, timeout=600)
    assert done.returncode == 0, done.stdout + done.stderr
    assert 'url=docs/index.html' in (out / "index.html").read_text()
    index = (out / "docs" / "index.html").read_text()
    for page in sorted(EXPECTED - {"index"}):
        assert (out / "docs" / f"{page}.html").is_file() and f'href="{page}.html' in index, page
    for notebook in sorted((ROOT / "notebooks").glob("*.ipynb")):
        html = (out / "notebooks" / f"{notebook.stem}.html").read_text()
        assert "<img" in html and "_images/" in html, f"{notebook.name}: no plot on the site"
