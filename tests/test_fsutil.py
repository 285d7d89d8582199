"""scanner.fsutil: atomic files leave the destination complete or untouched, and no temporary."""

from __future__ import annotations

import os
import stat

import pytest

from scanner import fsutil


def _hidden(folder):
    return sorted(p.name for p in folder.iterdir() if p.name.startswith("."))


def test_atomic_path_replaces_only_on_success(tmp_path) -> None:
    dest = tmp_path / "a.bin"
    dest.write_bytes(b"old")
    with pytest.raises(RuntimeError), fsutil.atomic_path(dest) as tmp:
        tmp.write_bytes(b"half")
        raise RuntimeError("writer failed")
    assert dest.read_bytes() == b"old"
    assert _hidden(tmp_path) == []
    with fsutil.atomic_path(dest) as tmp:
        tmp.write_bytes(b"new")
    assert dest.read_bytes() == b"new"
    assert _hidden(tmp_path) == []


def test_an_interrupt_right_after_the_temporary_exists_leaves_nothing(tmp_path, monkeypatch) -> None:
    """A SIGTERM mapped to an exception (or Ctrl-C) may arrive the moment the temporary is
    created, before any code of the writer runs: the temporary must still be removed."""
    real_open = os.open

    def open_then_interrupt(path, flags, mode=0o777):
        fd = real_open(path, flags, mode)
        if flags & os.O_CREAT:
            os.close(fd)
            raise KeyboardInterrupt
        return fd

    monkeypatch.setattr(fsutil.os, "open", open_then_interrupt)
    with pytest.raises(KeyboardInterrupt):
        fsutil.atomic_write_bytes(tmp_path / "b.json", b"{}")
    assert list(tmp_path.iterdir()) == []


def test_mcap_recorder_interrupted_while_starting_leaves_nothing(tmp_path, monkeypatch) -> None:
    from scanner import mcap_io

    pytest.importorskip("mcap")

    def interrupted_start(self, *a, **k):
        raise KeyboardInterrupt

    w = mcap_io._need()[0][0]
    monkeypatch.setattr(w, "start", interrupted_start)
    with pytest.raises(KeyboardInterrupt):
        mcap_io.McapRecorder(tmp_path / "r.mcap")
    assert list(tmp_path.iterdir()) == []


def test_atomic_files_get_the_umask_mode(tmp_path) -> None:
    old = os.umask(0o027)
    try:
        fsutil.atomic_write_text(tmp_path / "c.txt", "x")
    finally:
        os.umask(old)
    assert stat.S_IMODE((tmp_path / "c.txt").stat().st_mode) == 0o640
