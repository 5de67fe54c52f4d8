"""Run the notebooks top to bottom at full size and store their outputs, so that their plots show
where the repository is browsed (and on the docs site).

    python notebooks/execute.py                  # all notebooks
    python notebooks/execute.py 01_quickstart    # one

Each code cell's metadata records the SHA-256 of the source its outputs came from
(``metadata.jaxba.source_sha256``); `tests/test_notebooks.py` fails when a cell's source no
longer matches, so an edited notebook must be run again before it is committed. Plots are
stored as PNG images through matplotlib's inline backend. The notebook is written only after a
run without errors (to a temporary file first, then renamed over it), so a failing cell leaves
the stored notebook as it was.
"""

import hashlib
import os
import sys
import time
from pathlib import Path

HERE = Path(__file__).resolve().parent
# The backend that IPython kernels use for inline figures: each plt.show() becomes a PNG output.
INLINE_BACKEND = "module://matplotlib_inline.backend_inline"


def source_sha256(cell) -> str:
    return hashlib.sha256(cell.source.encode()).hexdigest()


def execute(path: Path, *, small: bool = False, timeout: int = 1200):
    """Run the notebook at `path` in its own directory and return it with its outputs (the file
    is not touched). `small`: the suite's reduced sizes (``JAXBA_NOTEBOOK_SMALL=1``)."""
    import nbclient
    import nbformat

    book = nbformat.read(path, as_version=4)
    saved = {name: os.environ.get(name) for name in ("JAXBA_NOTEBOOK_SMALL", "MPLBACKEND")}
    os.environ["MPLBACKEND"] = INLINE_BACKEND
    if small:
        os.environ["JAXBA_NOTEBOOK_SMALL"] = "1"
    else:
        os.environ.pop("JAXBA_NOTEBOOK_SMALL", None)
    try:
        client = nbclient.NotebookClient(book, timeout=timeout, kernel_name="python3",
                                         resources={"metadata": {"path": str(path.parent)}})
        client.execute()  # raises CellExecutionError naming the cell on any failure
    finally:
        for name, value in saved.items():
            if value is None:
                os.environ.pop(name, None)
            else:
                os.environ[name] = value
    return book


def store(path: Path) -> None:
    import nbformat

    t0 = time.perf_counter()
    book = execute(path)
    for cell in book.cells:
        if cell.cell_type == "code":
            cell.metadata["jaxba"] = {"source_sha256": source_sha256(cell)}
    temporary = path.with_name(f".{path.name}.{os.getpid()}.tmp")
    try:
        nbformat.write(book, temporary)
        os.replace(temporary, path)
    finally:
        temporary.unlink(missing_ok=True)
    print(f"{path.name}: executed and stored in {time.perf_counter() - t0:.1f} s")


def main(names) -> int:
    paths = sorted(HERE.glob("*.ipynb"))
    if names:
        wanted = {Path(name).stem for name in names}
        unknown = wanted - {p.stem for p in paths}
        if unknown:
            print(f"execute.py: no notebook named {sorted(unknown)} in {HERE}", file=sys.stderr)
            return 2
        paths = [p for p in paths if p.stem in wanted]
    for path in paths:
        store(path)
    return 0


if __name__ == "__main__":
    sys.exit(main(sys.argv[1:]))
