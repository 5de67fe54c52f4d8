"""A COLMAP model directory: finding its three files, reading them in either format (then
checking the model), and writing them all or nothing."""

from pathlib import Path
from typing import Optional

from .._files import write_all_atomically
from . import _binary, _text
from ._checks import Locator, check, check_located
from ._model import KINDS, Reconstruction


def _paths(directory: Path, suffix: str) -> dict:
    return {kind: directory / f"{kind}{suffix}" for kind in KINDS}


def holds_model_files(directory) -> bool:
    """Whether `directory` holds any of a model's files (``cameras``, ``images``,
    ``points3D`` as ``.bin`` or ``.txt``); `read` says which are missing."""
    return any(p.exists() for suffix in (".bin", ".txt") for p in _paths(Path(directory), suffix).values())


def read(path, format: Optional[str] = None) -> Reconstruction:
    """Read a COLMAP model from a directory holding ``cameras``, ``images`` and ``points3D``
    as ``.bin`` or ``.txt``. `format` is ``"binary"``, ``"text"`` or ``None`` (detect; binary
    is preferred when both are complete)."""
    directory = Path(path)
    if not directory.is_dir():
        raise FileNotFoundError(f"{directory}: not a directory holding a COLMAP model "
                                f"(cameras, images, points3D as .bin or .txt).")
    if format == "binary":
        return read_binary(directory)
    if format == "text":
        return read_text(directory)
    if format is not None:
        raise ValueError(f"format must be 'binary', 'text' or None, got {format!r}.")
    have = {suffix: [p.exists() for p in _paths(directory, suffix).values()] for suffix in (".bin", ".txt")}
    if all(have[".bin"]):
        return read_binary(directory)
    if all(have[".txt"]):
        return read_text(directory)
    found = [f"{kind}{suffix}" for suffix in (".bin", ".txt")
             for kind, ok in zip(KINDS, have[suffix]) if ok]
    raise FileNotFoundError(
        f"{directory}: no complete COLMAP model: need cameras, images and points3D, all .bin or "
        f"all .txt; found {', '.join(found) if found else 'none of them'}."
    )


def read_text(path) -> Reconstruction:
    """Read ``cameras.txt``, ``images.txt`` and ``points3D.txt`` from a directory."""
    return _read(path, ".txt", _text.READERS)


def read_binary(path) -> Reconstruction:
    """Read ``cameras.bin``, ``images.bin`` and ``points3D.bin`` from a directory."""
    return _read(path, ".bin", _binary.READERS)


def _read(path, suffix, readers) -> Reconstruction:
    """Read the three files with `readers` (cameras, images, points3D), then check the model."""
    paths = _paths(Path(path), suffix)
    for file in paths.values():
        if not file.is_file():
            raise FileNotFoundError(f"{file}: no such file (a COLMAP model needs cameras, images and points3D).")
    locate = Locator(paths, binary=suffix == ".bin")
    rec = Reconstruction(*(reader(paths[kind], locate) for kind, reader in zip(KINDS, readers)))
    check_located(rec, locate)
    return rec


def write_text(path, rec: Reconstruction, overwrite: bool = False) -> Path:
    """Write `rec` as ``cameras.txt``, ``images.txt`` and ``points3D.txt`` in directory `path`
    (created if needed). Floats are written with ``repr``, so reading back is exact. Records go
    in the dicts' order (a model read from disk keeps its file order). Refuses to replace
    existing files unless `overwrite`; `rec` is checked before anything is written."""
    return _write(path, rec, _text.contents, ".txt", overwrite)


def write_binary(path, rec: Reconstruction, overwrite: bool = False) -> Path:
    """Write `rec` as ``cameras.bin``, ``images.bin`` and ``points3D.bin`` in directory `path`
    (created if needed). Records go in the dicts' order, so a model read from binary files is
    written back byte for byte. Refuses to replace existing files unless `overwrite`; `rec` is
    checked before anything is written."""
    return _write(path, rec, _binary.contents, ".bin", overwrite)


def _write(path, rec: Reconstruction, contents, suffix: str, overwrite: bool) -> Path:
    """Check `rec`, then write its three files all or nothing: none is written unless every
    one may be (see `jaxba._files.write_all_atomically`)."""
    check(rec)
    data = contents(rec)
    directory = Path(path)
    directory.mkdir(parents=True, exist_ok=True)
    paths = _paths(directory, suffix)
    write_all_atomically({paths[kind]: data[kind] for kind in KINDS}, overwrite)
    return directory
