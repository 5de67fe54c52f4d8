"""Writing files all or nothing, never through a symbolic link: the one writer of BAL, PLY and
COLMAP files.

Each file is written to a temporary name in its target's directory, created exclusively
(``O_CREAT | O_EXCL | O_NOFOLLOW``, a random name), flushed and fsynced, and only then given
its real name. Without ``overwrite`` it is given the name with ``link(2)``, which fails when
anything (a file, a directory, a dangling symbolic link) holds the name, so the check and the
write are one atomic step; with ``overwrite`` it is renamed over the old file with
``rename(2)``, which replaces the *name*: a symbolic link planted there is replaced, never
written through. A target that is a symbolic link or a directory is refused before anything is
written. On any failure, ``KeyboardInterrupt`` included, the temporaries are removed.
"""

import bz2
import contextlib
import errno
import gzip
import io
import os
import threading
import secrets
import stat
import zlib
from pathlib import Path

# The temporary: created here or not at all, and never opened through a symbolic link.
_CREATE = os.O_WRONLY | os.O_CREAT | os.O_EXCL | getattr(os, "O_NOFOLLOW", 0) | getattr(os, "O_BINARY", 0)
# link(2) errors of file systems without hard links (FAT, some network and FUSE mounts).
_NO_HARD_LINKS = {errno.EPERM, errno.ENOTSUP, errno.EOPNOTSUPP, errno.ENOSYS}


def write_atomically(path, data, overwrite: bool = False, *, encoding: str = "utf-8") -> Path:
    """Write `data` to `path`, all or nothing (see the module's docstring).

    `data` is ``bytes``, a ``str`` (encoded with `encoding`), or a function that writes the
    contents to the text file (in `encoding`) it is given, for contents too large to build in
    memory first. Raises `FileExistsError` when `path` exists and not `overwrite`, or is a
    symbolic link; `IsADirectoryError` when it is a directory."""
    path = Path(path)
    write_all_atomically({path: data}, overwrite, encoding=encoding)
    return path


_transaction = threading.local()


@contextlib.contextmanager
def transaction():
    """Group the writes made inside the block into one all-or-nothing write at its end.

    Inside it, `write_atomically` and `write_all_atomically` check their targets at once (so a
    bad destination is reported before anything is written) but only stage the files; when the
    block ends normally every staged file is written in one go (as `write_all_atomically`
    does), and when it raises (or is interrupted) none is. The command line writes ``--output``
    this way, so that a failure of its last file does not leave the first ones behind. Nested
    blocks join the outermost one."""
    if getattr(_transaction, "staged", None) is not None:
        yield
        return
    _transaction.staged = {}
    try:
        yield
        staged = _transaction.staged
    finally:
        _transaction.staged = None
    _write_all(staged)


def write_all_atomically(files: dict, overwrite: bool = False, *, encoding: str = "utf-8") -> None:
    """Write ``{path: data}`` (`data` as for `write_atomically`) all or nothing: every target is
    checked before anything is written, every temporary is written and fsynced before any is
    renamed, and a failure while naming them removes those already named that did not replace
    an old file. (With `overwrite` the files already renamed stay: the old contents are gone.)
    Inside a `transaction` the files are only checked and staged."""
    entries = {Path(path): (data, encoding, overwrite) for path, data in files.items()}
    for path in entries:
        _check_target(path, overwrite)
    staged = getattr(_transaction, "staged", None)
    if staged is None:
        _write_all(entries)
        return
    for path, entry in entries.items():
        if path in staged:
            raise FileExistsError(f"{path}: written twice in one transaction.")
        staged[path] = entry


def _write_all(entries: dict) -> None:
    """Write ``{path: (data, encoding, overwrite)}``, all or nothing (targets already checked)."""
    temporaries = {}  # target -> its temporary
    placed = {}  # target -> (st_dev, st_ino) of the new file this call gave that name
    try:
        for path, (data, encoding, _) in entries.items():
            tmp = path.with_name(f".{path.name[:100]}.{secrets.token_hex(8)}.partial")
            fd = os.open(tmp, _CREATE, 0o666)
            temporaries[path] = tmp
            try:
                _write(fd, data, encoding)
            except OSError as e:
                # A full disk or a file-size limit (EFBIG, with SIGXFSZ ignored as Python does)
                # names no file by itself; say which one, and that nothing was left behind.
                raise type(e)(e.errno, f"{path}: could not be written ({e.strerror or e}); "
                                       f"nothing was written") from e
        for path, tmp in temporaries.items():
            overwrite = entries[path][2]
            st = os.lstat(tmp)
            _place(tmp, path, overwrite)
            if not overwrite:
                placed[path] = (st.st_dev, st.st_ino)
        for directory in {path.parent for path in temporaries}:
            _fsync_directory(directory)
    except BaseException:
        # Remove the new names this call created, and only those: the name must still hold our
        # file (a file replaced with overwrite=True cannot be given back).
        for path, identity in placed.items():
            try:
                st = os.lstat(path)
            except OSError:
                continue
            if (st.st_dev, st.st_ino) == identity:
                _remove(path)
        raise
    finally:
        for tmp in temporaries.values():
            _remove(tmp)


def _check_target(path: Path, overwrite: bool) -> None:
    """Refuse a target that cannot be written, before anything is: a symbolic link (even with
    `overwrite`), a directory, or (without `overwrite`) an existing file. The write itself does
    not rely on this check (see `_place`), which only gives clear errors, all at once."""
    try:
        st = os.lstat(path)
    except FileNotFoundError:
        return
    if stat.S_ISLNK(st.st_mode):
        raise FileExistsError(f"{path}: is a symbolic link; jaxba neither writes through nor replaces links.")
    if stat.S_ISDIR(st.st_mode):
        raise IsADirectoryError(f"{path}: is a directory; cannot write a file there.")
    if not overwrite:
        raise _exists(path)


def _exists(path: Path) -> FileExistsError:
    return FileExistsError(f"{path}: already exists; pass overwrite=True to replace it "
                           f"(jaxba does not overwrite files by default).")


def _write(fd: int, data, encoding: str) -> None:
    """Write `data` to the new file `fd`, flush and fsync it, and close it."""
    try:
        if callable(data):
            fh = os.fdopen(fd, "w", encoding=encoding)
        else:
            if isinstance(data, str):
                data = data.encode(encoding)
            fh = os.fdopen(fd, "wb")
    except BaseException:
        os.close(fd)
        raise
    with fh:
        if callable(data):
            data(fh)
        else:
            fh.write(data)
        fh.flush()
        os.fsync(fh.fileno())


def _place(tmp: Path, path: Path, overwrite: bool) -> None:
    """Give the written temporary `tmp` the name `path`."""
    if overwrite:
        # rename(2) atomically replaces the name: a file there is replaced whole, and a symbolic
        # link planted there after `_check_target` is replaced too, never followed.
        os.replace(tmp, path)
        return
    try:
        # link(2) creates the name or fails if anything holds it: exclusive, with no window
        # between a check and the write (os.replace would silently replace a file created in
        # that window). The temporary is removed afterwards by the caller.
        if os.link in os.supports_follow_symlinks:
            os.link(tmp, path, follow_symlinks=False)
        else:
            os.link(tmp, path)
    except FileExistsError:
        raise _exists(path) from None
    except OSError as e:
        if e.errno not in _NO_HARD_LINKS:
            raise
        # No hard links here: check, then rename. Only on such file systems is there a window
        # in which a file created at `path` by someone else would be replaced.
        if os.path.lexists(path):
            raise _exists(path) from None
        os.replace(tmp, path)


def _fsync_directory(directory: Path) -> None:
    """Make the new names durable. Best effort: some systems (Windows) cannot open directories."""
    try:
        fd = os.open(directory, os.O_RDONLY | getattr(os, "O_DIRECTORY", 0))
    except OSError:
        return
    try:
        os.fsync(fd)
    except OSError:
        pass
    finally:
        os.close(fd)


def _remove(path: Path) -> None:
    try:
        os.unlink(path)
    except FileNotFoundError:
        pass


def read_text(path: Path, what: str = "file") -> str:
    """The text of `path`, plain, bzip2 or gzip (sniffed from its first bytes, one handle read
    once, so that a pipe works); `FileNotFoundError` or `ValueError` saying which `what` could
    not be read (see `text_lines`)."""
    return "".join(text_lines(path, what))


def odd_number_token(tokens):
    """The first of `tokens` that Python's or numpy's number parsing accepts but no file format
    writes, or ``None``: digit separators (``float("1e5_0")`` is 1e50) and non-ASCII digits
    (``int("١")`` is 1)."""
    joined = "".join(tokens)  # one C-speed test for the common case, where every token is plain
    if "_" not in joined and joined.isascii():
        return None
    for token in tokens:
        if "_" in token or not token.isascii():
            return token
    return None


def text_lines(path, what: str = "file"):
    """The lines of `path` (plain, bzip2 or gzip, sniffed from its first bytes), read as a
    stream: only a buffer of the decompressed text is held at a time, so that a file larger than
    the memory it would take as one string can be parsed. Works on a pipe (one pass).
    `FileNotFoundError` for a missing `path`; `ValueError` saying which `what` could not be read
    for a directory, an unreadable file, or (where the damage is met) a damaged compressed
    stream or bytes that are not ASCII."""
    path = Path(path)
    if not path.exists():
        raise FileNotFoundError(f"{path}: no such {what}.")
    if path.is_dir():
        raise ValueError(f"{path}: is a directory, not a {what}.")
    # One read from one handle: a pipe or FIFO (`jaxba solve <(bzcat f)`) can be read only once,
    # so the compression is sniffed from the bytes already read, not by opening the file again.
    try:
        f = open(path, "rb")
    except OSError as e:
        raise ValueError(f"{path}: cannot be read: {e.strerror or e}.") from e
    return _lines_of(f, path)


def _lines_of(f, path: Path):
    with f:
        try:
            head = f.read(3)
            raw = _Prefixed(head, f)
            if head[:3] == b"BZh":
                raw = bz2.BZ2File(raw)
            elif head[:2] == b"\x1f\x8b":
                raw = gzip.GzipFile(fileobj=raw)
            # Blocks of text split into lines as `str.splitlines` splits the whole text (a line
            # per 1.2 µs less than a TextIOWrapper's, and the same line numbers); a block's last
            # line waits for the next block unless it is complete, and one ending in "\r" may be
            # the first half of "\r\n".
            tail = ""
            while True:
                block = raw.read(_BLOCK)
                if not block:
                    break
                lines = (tail + block.decode("ascii")).splitlines(keepends=True)
                tail = lines.pop() if lines[-1][-1] not in _COMPLETE else ""
                yield from lines
            if tail:
                yield tail
        except (OSError, EOFError, UnicodeDecodeError, zlib.error) as e:
            # zlib.error is no OSError: a damaged .gz body would otherwise escape as an internal error.
            raise ValueError(f"{path}: cannot be read as a (possibly compressed) text file: {e}") from e


_BLOCK = 1 << 20  # decompressed bytes parsed at a time
_COMPLETE = "\n\v\f\x1c\x1d\x1e"  # the ASCII line breaks of str.splitlines but "\r"


class _Prefixed(io.RawIOBase):
    """The bytes `head` already read from `f`, then the rest of `f`."""

    def __init__(self, head: bytes, f):
        self._head, self._f = head, f

    def readable(self):
        return True

    def readinto(self, buffer):
        if self._head:
            n = min(len(buffer), len(self._head))
            buffer[:n], self._head = self._head[:n], self._head[n:]
            return n
        data = self._f.read(len(buffer))
        buffer[:len(data)] = data
        return len(data)
