"""The notebooks are stored with current outputs (their plots visible where the repository is
browsed), and they still run top to bottom and draw the same plots (on small sizes).

A stored output is stale when its cell's source changed after it was produced (each code cell
records the SHA-256 of the source its outputs came from), or when a run of the notebook now
draws a plot where none is stored, or no longer draws one that is. Refresh them with
``python notebooks/execute.py``."""

import base64
import importlib.util

import pytest

from conftest import ROOT, XLA_DEFAULTS

NOTEBOOKS = sorted((ROOT / "notebooks").glob("*.ipynb"))
REFRESH = "run `python notebooks/execute.py` and commit the result"


def _execute_module():
    spec = importlib.util.spec_from_file_location("notebooks_execute", ROOT / "notebooks" / "execute.py")
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    return module


def _draws(cell) -> bool:
    return any("image/png" in output.get("data", {}) for output in cell.get("outputs", []))


def test_there_are_notebooks():
    assert [p.stem for p in NOTEBOOKS] == ["01_quickstart", "02_custom_model", "03_differentiable_ba", "04_batches",
                                       "05_pose_graph", "06_uncertainty"]


@pytest.mark.parametrize("path", NOTEBOOKS, ids=lambda p: p.stem)
def test_notebook_is_stored_with_current_outputs(path):
    nbformat = pytest.importorskip("nbformat")
    execute = _execute_module()
    book = nbformat.read(path, as_version=4)
    code = [(k, cell) for k, cell in enumerate(book.cells) if cell.cell_type == "code"]
    for k, cell in code:
        stamp = cell.metadata.get("jaxba", {}).get("source_sha256")
        assert stamp is not None and cell.execution_count is not None, (
            f"{path.name} cell {k} was never run with notebooks/execute.py: {REFRESH}")
        assert stamp == execute.source_sha256(cell), (
            f"{path.name} cell {k} was edited after its outputs were stored: {REFRESH}")
        errors = [o for o in cell.outputs if o.output_type == "error"]
        assert not errors, f"{path.name} cell {k} stored an error: {errors[0].get('ename')}"
    images = [o["data"]["image/png"] for _, cell in code for o in cell.outputs if "image/png" in o.get("data", {})]
    assert images, f"{path.name} stores no plot: {REFRESH}"
    for image in images:
        assert base64.b64decode(image)[:8] == b"\x89PNG\r\n\x1a\n"


@pytest.mark.slow
@pytest.mark.parametrize("path", NOTEBOOKS, ids=lambda p: p.stem)
def test_notebook_runs_and_draws_what_it_stores(path, monkeypatch):
    nbformat = pytest.importorskip("nbformat")
    pytest.importorskip("nbclient")
    if path.stem != "01_quickstart" and not XLA_DEFAULTS:
        # Small problems: the kernel compiles them with most optimizations off, as the suite's
        # own process does (conftest.py). The quickstart solves the shipped Ladybug problem.
        monkeypatch.setenv("JAX_DISABLE_MOST_OPTIMIZATIONS", "1")
    stored = nbformat.read(path, as_version=4)
    # Raises CellExecutionError naming the cell on any failure. The inline backend (not Agg)
    # turns every plt.show() into an image output, so a plot that stops appearing is seen.
    rerun = _execute_module().execute(path, small=True)
    assert [c.source for c in rerun.cells] == [c.source for c in stored.cells]
    for k, (old, new) in enumerate(zip(stored.cells, rerun.cells)):
        if old.cell_type == "code":
            assert _draws(new) == _draws(old), (
                f"{path.name} cell {k} {'now draws a plot that is not stored' if _draws(new) else 'no longer draws its stored plot'}: {REFRESH}")
