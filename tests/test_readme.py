"""Every Python block of the README runs, in order, in one namespace (so examples cannot rot)."""

import re

import pytest

from conftest import ROOT
from helpers import non_finite_names


@pytest.mark.slow
@pytest.mark.optimized
def test_readme_python_blocks_run(monkeypatch):
    text = (ROOT / "README.md").read_text()
    blocks = re.findall(r"```python\n(.*?)```", text, flags=re.S)
    assert len(blocks) >= 5
    monkeypatch.chdir(ROOT)
    namespace = {}
    for k, block in enumerate(blocks):
        try:
            exec(compile(block, f"README.md python block {k}", "exec"), namespace)
        except Exception as error:  # say which block failed
            raise AssertionError(f"README python block {k} failed:\n{block}") from error
    # Every result is finite: among them the derivative of a 10-iteration solve's cost, short of
    # the optimum (taken through the solution's derivative, not the envelope's, it was NaN).
    assert "d_cost_d_intrinsics" in namespace
    assert not non_finite_names(namespace), f"README results with NaN or inf: {non_finite_names(namespace)}"
