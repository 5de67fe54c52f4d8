from pathlib import Path

import jax

jax.config.update("jax_enable_x64", True)

ROOT = Path(__file__).resolve().parent.parent
SHIPPED_BAL = ROOT / "data" / "problem-49-7776-pre.txt.bz2"
