"""A COLMAP model directory: finding its three files (five with COLMAP 3.12's rigs and frames),
reading them in either format (then checking the model), and writing them all or nothing."""

import os
from pathlib import Path
from typing import Optional

from .._files import write_all_atomically
from . import _binary, _text
from ._checks import Locator, check, check_located
from ._model import KINDS, RIG_KINDS, Reconstruction


def _paths(directory: Path, suffix: str, kinds=KINDS) -> dict:
    return {kind: directory / f"{kind}{suffix}" for kind in kinds}


def holds_model_files(directory) -> bool:
    """Whether `directory` holds any of a model's files (``cameras``, ``images``,
    ``points3D`` as ``.bin`` or ``.txt``); `read` says which are missing."""
    return any(p.exists() for suffix in (".bin", ".txt") for p in _paths(Path(directory), suffix).values())


def read(path, format: Optional[str] = None) -> Reconstruction:
    """Read a COLMAP model from a directory holding ``cameras``, ``images`` and ``points3D``
    as ``.bin`` or ``.txt``, and ``rigs`` and ``frames`` where it has them (COLMAP 3.12+; a
    model without them reads with empty `Reconstruction.rigs` and `frames`). `format` is
    ``"binary"``, ``"text"`` or ``None`` (detect; binary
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
    return read_binary(directory) if model_format(directory) == "binary" else read_text(directory)


def model_format(directory) -> str:
    """``"binary"`` or ``"text"``: the format `read` reads `directory`'s model in (binary where
    both are complete), so that a result is written back in the format that was read."""
    directory = Path(directory)
    have = {suffix: [p.exists() for p in _paths(directory, suffix).values()] for suffix in (".bin", ".txt")}
    if all(have[".bin"]):
        return "binary"
    if all(have[".txt"]):
        return "text"
    found = [f"{kind}{suffix}" for suffix in (".bin", ".txt")
             for kind, ok in zip(KINDS, have[suffix]) if ok]
    raise FileNotFoundError(
        f"{directory}: no complete COLMAP model: need cameras, images and points3D, all .bin or "
        f"all .txt; found {', '.join(found) if found else 'none of them'}."
    )


def read_text(path) -> Reconstruction:
    """Read ``cameras.txt``, ``images.txt`` and ``points3D.txt`` from a directory, with
    ``rigs.txt`` and ``frames.txt`` where present."""
    return _read(path, ".txt", _text.READERS, _text.RIG_READERS)


def read_binary(path) -> Reconstruction:
    """Read ``cameras.bin``, ``images.bin`` and ``points3D.bin`` from a directory, with
    ``rigs.bin`` and ``frames.bin`` where present."""
    return _read(path, ".bin", _binary.READERS, _binary.RIG_READERS)


def _read(path, suffix, readers, rig_readers) -> Reconstruction:
    """Read the three files with `readers` (cameras, images, points3D), and rigs and frames with
    `rig_readers` where both are present, then check the model."""
    paths = _paths(Path(path), suffix)
    for file in paths.values():
        if not file.is_file():
            raise FileNotFoundError(f"{file}: no such file (a COLMAP model needs cameras, images and points3D).")
    rig_paths = _paths(Path(path), suffix, RIG_KINDS)
    present = [kind for kind, file in rig_paths.items() if file.is_file()]
    if len(present) == 1:
        (only,) = present
        other = next(kind for kind in RIG_KINDS if kind != only)
        raise FileNotFoundError(f"{rig_paths[other]}: no such file, but {rig_paths[only].name} is there; "
                                f"a COLMAP 3.12+ model has both rigs and frames (or, before 3.12, neither).")
    if not present:
        rig_paths = {}
    locate = Locator({**paths, **rig_paths}, binary=suffix == ".bin")
    parts = [reader(paths[kind], locate) for kind, reader in zip(KINDS, readers)]
    parts += [reader(rig_paths[kind], locate) for kind, reader in zip(RIG_KINDS, rig_readers) if rig_paths]
    rec = Reconstruction(*parts)
    check_located(rec, locate)
    return rec


def write_text(path, rec: Reconstruction, overwrite: bool = False) -> Path:
    """Write `rec` as ``cameras.txt``, ``images.txt`` and ``points3D.txt`` in directory `path`
    (created if needed), and ``rigs.txt`` and ``frames.txt`` when it has rigs or frames. Floats
    are written with ``repr``, so reading back is exact. Records go in the dicts' order (a model
    read from disk keeps its file order). Refuses to replace existing files unless `overwrite`;
    `rec` is checked before anything is written."""
    return _write(path, rec, (_text.contents, _text.rig_contents), ".txt", overwrite)


def write_binary(path, rec: Reconstruction, overwrite: bool = False) -> Path:
    """Write `rec` as ``cameras.bin``, ``images.bin`` and ``points3D.bin`` in directory `path`
    (created if needed), and ``rigs.bin`` and ``frames.bin`` when it has rigs or frames.
    Records go in the dicts' order, so a model read from binary files is written back byte for
    byte. Refuses to replace existing files unless `overwrite`; `rec` is checked before anything
    is written."""
    return _write(path, rec, (_binary.contents, _binary.rig_contents), ".bin", overwrite)


def _write(path, rec: Reconstruction, contents, suffix: str, overwrite: bool) -> Path:
    """Check `rec`, then write its files all or nothing: none is written unless every one may
    be (see `jaxba._files.write_all_atomically`). `contents` makes the three files' bytes and
    the rigs' and frames'. A model without rigs is never written next to another's rigs and
    frames files, which would pair them on reading: those are refused, or with `overwrite`
    removed."""
    check(rec)
    directory = Path(path)
    if directory.exists() and not directory.is_dir():
        raise NotADirectoryError(f"{directory}: exists and is not a directory; a COLMAP model is written "
                                 f"as files in a directory.")
    blocker = next((p for p in directory.parents if p.exists()), None)
    if blocker is not None and not blocker.is_dir():
        raise NotADirectoryError(f"{directory}: cannot be created, {blocker} is a file, not a directory.")
    make_contents, make_rig_contents = contents
    data = make_contents(rec)
    paths = _paths(directory, suffix)
    rig_paths = _paths(directory, suffix, RIG_KINDS)
    files = {paths[kind]: data[kind] for kind in KINDS}
    stale = []
    if rec.rigs or rec.frames:
        rig_data = make_rig_contents(rec)
        files.update({rig_paths[kind]: rig_data[kind] for kind in RIG_KINDS})
    else:
        stale = [file for file in rig_paths.values() if os.path.lexists(file)]
        if stale and not overwrite:
            raise FileExistsError(f"{stale[0]}: already exists, and this model has no rigs or frames; "
                                  f"it would be read with them. Choose another directory, or overwrite=True "
                                  f"(which removes it).")
    directory.mkdir(parents=True, exist_ok=True)
    write_all_atomically(files, overwrite)
    for file in stale:
        os.remove(file)
    return directory
