import hashlib
import os
from pathlib import Path

# Without XLA's CPU fusion emitters a solver compiles in a third to a half less time but runs
# 20-45 % slower (docs/performance.md). The suite is compile-bound, so it uses the other
# pipeline, set before jax starts so that notebook kernels and command-line subprocesses
# inherit it: 27 % less time on test_solve, test_docs and test_batch. JAXBA_TEST_XLA_DEFAULTS=1
# runs the suite with XLA's defaults, as users' solves and the benchmarks run.
XLA_DEFAULTS = os.environ.get("JAXBA_TEST_XLA_DEFAULTS") == "1"
if not XLA_DEFAULTS:
    os.environ["XLA_FLAGS"] = " ".join(
        filter(None, [os.environ.get("XLA_FLAGS"), "--xla_cpu_use_fusion_emitters=false"]))

import jax  # noqa: E402
import pytest  # noqa: E402

jax.config.update("jax_enable_x64", True)

# Most of the suite's time is XLA compiling programs of small problems that then run for
# milliseconds. With most optimizations off (LLVM at -O0) XLA compiles in half the time and the
# programs run 8-12x slower: a 6-camera solve of 20 iterations compiled in 1.30 s against 2.62 s
# and ran 0.13 s against 0.01 s, but a real BAL problem's solve runs seconds longer
# (bench/optimization_level.py, docs/performance.md). So tests that solve real problems carry
# the `optimized` mark and compile as users do (the fixture below; `fully_optimized` in
# helpers.py for module fixtures). It is jax's own option, read at every compilation, and it
# stays in this process: the command lines, notebooks and scripts that tests start compile as
# users' do unless they choose otherwise. JAXBA_TEST_XLA_DEFAULTS=1 turns this off too.
if not XLA_DEFAULTS:
    jax.config.update("jax_disable_most_optimizations", True)

ROOT = Path(__file__).resolve().parent.parent
SHIPPED_BAL = ROOT / "data" / "problem-49-7776-pre.txt.bz2"
INPUT_DATA = (ROOT / "data", ROOT.parent / "shared" / "data")


def _digests(roots):
    return {path: hashlib.sha256(path.read_bytes()).hexdigest()
            for root in roots if root.is_dir() for path in sorted(root.rglob("*")) if path.is_file()}


@pytest.fixture(scope="session", autouse=True)
def input_files_are_never_changed():
    """No run may change a file it was given: every file of the shipped and the shared data
    (about 20 MB) hashes the same after the suite as before it, and none appears or goes."""
    before = _digests(INPUT_DATA)
    yield
    after = _digests(INPUT_DATA)
    changed = sorted(str(p) for p in before.keys() | after.keys() if before.get(p) != after.get(p))
    assert not changed, f"the suite changed, added or removed input files: {changed}"


@pytest.fixture(autouse=True)
def _optimized_compilation_for_real_problems(request):
    """Tests marked `optimized` compile with XLA's full optimization."""
    if request.node.get_closest_marker("optimized") is None:
        yield
        return
    from helpers import fully_optimized

    with fully_optimized():
        yield
