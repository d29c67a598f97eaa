"""core.io.atomic: whole files or none, with the mode open() would give them."""

from __future__ import annotations

import os
import stat
import threading
from collections.abc import Iterator
from pathlib import Path

import pytest

from core.io.atomic import atomic_path, atomic_write_bytes, current_umask


@pytest.fixture
def umask() -> Iterator[None]:
    """Restore the process's umask whatever a test sets."""
    before = os.umask(0o022)
    os.umask(before)
    yield
    os.umask(before)


def _mode(path: Path) -> int:
    return stat.S_IMODE(path.stat().st_mode)


@pytest.mark.parametrize("mask", [0o022, 0o027, 0o002, 0o077])
def test_files_get_the_mode_open_would_give(tmp_path: Path, umask: None, mask: int) -> None:
    os.umask(mask)
    assert current_umask() == mask
    atomic_write_bytes(tmp_path / "a.bin", b"abc")
    with atomic_path(tmp_path / "b.stl") as tmp:
        tmp.write_bytes(b"solid x\nendsolid x\n")
    with open(tmp_path / "c.bin", "wb") as fh:  # what the atomic writes must match
        fh.write(b"abc")
    assert _mode(tmp_path / "a.bin") == _mode(tmp_path / "b.stl") == _mode(tmp_path / "c.bin")
    assert _mode(tmp_path / "a.bin") == 0o666 & ~mask


def test_umask_022_makes_files_readable_by_others(tmp_path: Path, umask: None) -> None:
    os.umask(0o022)
    atomic_write_bytes(tmp_path / "model.stl", b"x")
    assert _mode(tmp_path / "model.stl") == 0o644


def test_a_writer_that_replaces_the_file_still_gets_the_mode(tmp_path: Path, umask: None) -> None:
    os.umask(0o022)
    with atomic_path(tmp_path / "m.ply") as tmp:
        tmp.unlink()
        fd = os.open(tmp, os.O_WRONLY | os.O_CREAT, 0o600)  # a library that asks for private mode
        os.write(fd, b"ply\n")
        os.close(fd)
    assert _mode(tmp_path / "m.ply") == 0o644


def test_failed_write_leaves_nothing(tmp_path: Path) -> None:
    (tmp_path / "keep.bin").write_bytes(b"old")
    with pytest.raises(RuntimeError), atomic_path(tmp_path / "keep.bin") as tmp:
        tmp.write_bytes(b"half")
        raise RuntimeError("writer failed")
    assert (tmp_path / "keep.bin").read_bytes() == b"old"
    assert sorted(p.name for p in tmp_path.iterdir()) == ["keep.bin"]


def test_reading_the_umask_does_not_change_it_for_other_threads(umask: None) -> None:
    os.umask(0o027)
    seen: list[int] = []

    def watch() -> None:
        for _ in range(200):
            mask = os.umask(0o027)  # reads and restores at once: 0o027 unless a reader changed it
            os.umask(mask)
            seen.append(mask)

    watcher = threading.Thread(target=watch)
    watcher.start()
    for _ in range(200):
        assert current_umask() == 0o027
    watcher.join()
    assert set(seen) == {0o027}
