"""Atomic file output: nothing half-written is ever left behind."""

from __future__ import annotations

import contextlib
import os
import tempfile
from collections.abc import Iterator
from pathlib import Path


def _umask_mode() -> int:
    """The mode a plain ``open()`` would give a new file (mkstemp's 0600 ignores the umask)."""
    mask = os.umask(0)
    os.umask(mask)
    return 0o666 & ~mask


@contextlib.contextmanager
def atomic_path(path: str | os.PathLike, suffix: str | None = None) -> Iterator[Path]:
    """Yield a temporary path beside ``path`` for writers that want a file name (video, PNG).

    The temporary name keeps ``path``'s suffix (or ``suffix``) so that writers choosing a format
    by extension still work; it replaces ``path`` only when the block succeeds. On any exception
    (KeyboardInterrupt included) the temporary file is removed and ``path`` is left as it was.
    """
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    suffix = path.suffix if suffix is None else suffix
    try:
        fd, tmp = tempfile.mkstemp(prefix=f".{path.stem}.", suffix=f".tmp{suffix}",
                                   dir=path.parent)
    except OSError as exc:  # named by the file asked for, not by the hidden temporary one
        raise type(exc)(exc.errno, exc.strerror, str(path)) from None
    os.close(fd)
    try:
        yield Path(tmp)
        os.chmod(tmp, _umask_mode())
        os.replace(tmp, path)
    except BaseException:
        with contextlib.suppress(FileNotFoundError):
            os.unlink(tmp)
        raise


@contextlib.contextmanager
def atomic_write(path: str | os.PathLike, mode: str = "w", **kwargs) -> Iterator:
    """Open a temporary file beside ``path`` (``open``'s mode and keywords); on success it
    replaces ``path``, flushed to disk first."""
    with atomic_path(path) as tmp, open(tmp, mode, **kwargs) as fh:
        yield fh
        fh.flush()
        os.fsync(fh.fileno())


def writable_folder(path: str | os.PathLike) -> Path:
    """``path``, once files can be written into it (or, if it does not exist yet, folders
    into its nearest existing parent: nothing is created here); else the file-system error
    naming that folder (read-only, foreign, or a file), raised before any long work whose
    results could not be saved."""
    path = Path(path)
    folder = path.absolute()
    while not folder.exists() and folder != folder.parent:
        folder = folder.parent
    if not folder.is_dir():
        raise NotADirectoryError(20, "Not a directory (on the output path)", str(folder))
    try:
        fd, probe = tempfile.mkstemp(prefix=".slowkinks-", dir=folder)
    except OSError as exc:
        raise type(exc)(exc.errno, f"{exc.strerror} (on the output path)", str(folder)) from None
    os.close(fd)
    os.unlink(probe)
    return path
