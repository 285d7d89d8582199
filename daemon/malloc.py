"""Bound glibc's malloc arenas in the daemon process (its memory must stay flat over days).

glibc gives threads up to 8 x cores arenas of their own and keeps what a thread freed in its
arena for reuse; the daemon's capture, processing, USB reader, firmware and publisher threads
each allocate and free frame-sized buffers, so its resident memory crept up as arenas filled
(``bench/mem_daemon.py``: +20 % in 50 scans of ``sim://`` with faults while the Python heap and
the live objects stayed flat).  Two arenas hold it flat.  ``MALLOC_ARENA_MAX`` in the
environment, when set, wins (it is read at the process start; this call changes nothing then).
"""

from __future__ import annotations

import ctypes
import ctypes.util
import logging
import os

__all__ = ["ARENA_MAX", "limit_arenas"]

log = logging.getLogger("daemon.malloc")

#: arenas allowed when the environment does not say
ARENA_MAX = 2
_M_ARENA_MAX = -8  # glibc malloc.h


def limit_arenas(n: int = ARENA_MAX) -> bool:
    """``mallopt(M_ARENA_MAX, n)`` unless ``MALLOC_ARENA_MAX`` is set; True if it was applied.

    Call before the daemon starts its threads (arenas already made stay).  A no-op returning
    False where the C library is not glibc.
    """
    if "MALLOC_ARENA_MAX" in os.environ:
        return False
    name = ctypes.util.find_library("c")
    try:
        libc = ctypes.CDLL(name or "libc.so.6")
        mallopt = libc.mallopt
    except (OSError, AttributeError):
        return False
    ok = bool(mallopt(_M_ARENA_MAX, int(n)))
    if not ok:
        log.debug("mallopt(M_ARENA_MAX, %d) refused", n)
    return ok
