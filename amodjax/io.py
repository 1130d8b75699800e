"""Files that are never half-written: atomic writes (temporary file, fsync, rename) and early path checks."""

from __future__ import annotations

import os
import tempfile
from pathlib import Path


def _read_umask() -> int:
    mask = os.umask(0)  # reading the umask means setting it: put it straight back (once, at import, before threads)
    os.umask(mask)
    return mask


UMASK = _read_umask()


def atomic_write_bytes(path: Path, data: bytes) -> None:
    """Write ``data`` to ``path`` atomically, with the permissions ``open`` would give it (0666 less the umask,
    not ``mkstemp``'s private 0600: runs on a shared machine stay readable to others as any file would)."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    fd, tmp = tempfile.mkstemp(dir=path.parent, prefix=f".{path.name}.", suffix=".tmp")
    try:
        os.fchmod(fd, 0o666 & ~UMASK)
        with os.fdopen(fd, "wb") as f:
            f.write(data)
            f.flush()
            os.fsync(f.fileno())
        os.replace(tmp, path)
    except BaseException:
        if os.path.exists(tmp):
            os.unlink(tmp)
        raise


def atomic_write_text(path: Path, text: str) -> None:
    atomic_write_bytes(path, text.encode())


def check_writable(path: Path, what: str) -> None:
    """Raise ``ValueError`` naming ``what`` now if the file ``path`` cannot be written later (before any computing)."""
    path = Path(path)
    if path.is_dir():
        raise ValueError(f"{what} {path} is a directory, not a file")
    check_creatable(path.parent, what, path)


def check_directory_writable(path: Path, what: str) -> None:
    """Raise ``ValueError`` naming ``what`` now if files cannot be written in the directory ``path`` later
    (it is a file, lies under one, or is not writable)."""
    path = Path(path)
    if path.exists() and not path.is_dir():
        raise ValueError(f"{what} {path} is a file; it must be a directory")
    check_creatable(path, what, path)


def check_creatable(directory: Path, what: str, path: Path) -> None:
    """``directory`` exists as a writable directory or can be created in the nearest one that does."""
    while not directory.exists():
        directory = directory.parent
    if not directory.is_dir():
        raise ValueError(f"{what} {path}: {directory} is a file, not a directory")
    try:  # a real (deleted) temporary file: os.access says yes to root on /proc or a read-only mount
        tempfile.TemporaryFile(dir=directory).close()
    except OSError as e:
        raise ValueError(f"{what} {path}: {directory} is not writable ({e.strerror})") from None
