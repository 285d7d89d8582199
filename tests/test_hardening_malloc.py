"""Issue 15 soak: the daemon bounds glibc's malloc arenas (RSS growth came from arena retention)."""

from __future__ import annotations

import platform

import pytest

from daemon.malloc import limit_arenas


@pytest.mark.skipif(platform.libc_ver()[0] != "glibc", reason="glibc only")
def test_limit_arenas_applies_unless_the_environment_says(monkeypatch) -> None:
    monkeypatch.delenv("MALLOC_ARENA_MAX", raising=False)
    assert limit_arenas(2) is True
    monkeypatch.setenv("MALLOC_ARENA_MAX", "4")
    assert limit_arenas(2) is False  # the operator's setting (read at process start) wins
