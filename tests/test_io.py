"""Atomic writes: whole files only, with the permissions any other new file would get."""

import os
import stat

import pytest

from amodjax import io


def test_an_atomic_write_gets_the_permissions_of_the_umask_not_private_ones(tmp_path):
    path = tmp_path / "run" / "summary.json"
    io.atomic_write_text(path, "{}")
    assert path.read_text() == "{}"
    assert stat.S_IMODE(path.stat().st_mode) == 0o666 & ~io.UMASK
    assert io.UMASK == os.umask(io.UMASK)  # the umask read at import is this process's own (and left as it was)


def test_a_failed_write_leaves_the_old_file_and_no_temporary_file(tmp_path, monkeypatch):
    path = tmp_path / "checkpoint_last.msgpack"
    io.atomic_write_bytes(path, b"old")

    def broken_fsync(fd):
        raise OSError("disk full")

    monkeypatch.setattr(io.os, "fsync", broken_fsync)
    with pytest.raises(OSError, match="disk full"):
        io.atomic_write_bytes(path, b"new")
    assert path.read_bytes() == b"old"
    assert [p.name for p in tmp_path.iterdir()] == [path.name]


def test_a_path_is_checked_writable_by_writing_there_not_by_permission_bits(tmp_path):
    # root passes os.access on /proc, where no file can be created: the check now tries one (and removes it)
    io.check_writable(tmp_path / "new" / "out.json", "--out")
    io.check_directory_writable(tmp_path / "run", "--out")
    assert list(tmp_path.iterdir()) == []
    if os.path.isdir("/proc"):
        with pytest.raises(ValueError, match="--out /proc/x.json: /proc is not writable"):
            io.check_writable("/proc/x.json", "--out")
