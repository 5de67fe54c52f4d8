import os
from pathlib import Path

import jax
import pytest

jax.config.update("jax_enable_x64", True)

ROOT = Path(__file__).resolve().parent.parent
SHARED_BAL = ROOT.parent / "shared" / "data" / "bal"
SHIPPED_BAL = ROOT / "data" / "problem-49-7776-pre.txt.bz2"


def shared_bal(name):
    """A file from ../shared/data/bal, or a skip that says where it was looked for."""
    path = SHARED_BAL / name
    if not path.exists():
        pytest.skip(f"{path} is not present (the shared BAL data sits beside the clone)")
    return path


@pytest.fixture
def tmp_dir(tmp_path):
    return tmp_path
