"""Every Python block of the README runs, in order, in one namespace (so examples cannot rot)."""

import os
import re

import numpy as np
import pytest

from conftest import ROOT


@pytest.mark.slow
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
    # The derivative of a 10-iteration solve's cost, short of the optimum: the envelope
    # derivative is finite there (taken through the solution's derivative it was NaN).
    assert np.all(np.isfinite(np.asarray(namespace["d_cost_d_intrinsics"]))), namespace["d_cost_d_intrinsics"]
