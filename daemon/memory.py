"""glibc malloc tuning for the daemon's footprint on the scanner board (bench/bench_footprint.py).

Two glibc behaviours keep freed memory in the daemon's RSS:

* **the dynamic mmap threshold**: a freed mmapped block raises the threshold (up to 32 MiB on
  64-bit), so the reconstruction's next multi-MB numpy temporaries come from the heap and stay
  there, fragmented, after the scan (``malloc_trim`` gets little back).  A fixed threshold of
  128 KiB keeps every large array in its own mapping, returned to the kernel on free;
* **one arena per thread** (up to 8 x cores): the capture, processing, publisher and numba
  threads each grow their own heap.  Two arenas are enough for the daemon's threads (a 50-scan
  sim:// soak with faults grew +20 % with the default arenas while the Python heap and the live
  objects stayed flat, and held flat with two: bench/mem_daemon.py).

:func:`tune_malloc` sets both with ``mallopt`` at start, before the daemon's threads exist,
unless the environment already chose (``MALLOC_ARENA_MAX`` / ``MALLOC_MMAP_THRESHOLD_``, which
glibc reads itself).  It changes where memory comes from, never a result.  Measured on the
1280x800 18-frame head capture over replay:// (bench/bench_footprint.py, loaded 2-core machine,
numba cache warm): steady RSS 461-473 MB -> 362-366 MB (docs/stream.md).  Not glibc (musl,
macOS): nothing is done.
"""

from __future__ import annotations

import ctypes
import ctypes.util
import logging
import os

__all__ = ["ARENA_MAX", "MMAP_THRESHOLD", "tune_malloc"]

log = logging.getLogger("daemon.memory")

#: glibc arenas for the whole process
ARENA_MAX = 2
#: bytes; allocations at or above go to their own mmap and back to the kernel on free
MMAP_THRESHOLD = 128 * 1024

_M_MMAP_THRESHOLD = -3  # glibc malloc.h
_M_ARENA_MAX = -8


def tune_malloc() -> dict[str, int]:
    """Apply :data:`ARENA_MAX` and :data:`MMAP_THRESHOLD` through glibc ``mallopt``.

    Returns the settings applied (``{}`` when not on glibc or the environment set both).
    """
    name = ctypes.util.find_library("c")
    try:
        libc = ctypes.CDLL(name or "libc.so.6")
        mallopt = libc.mallopt
    except (OSError, AttributeError):
        log.debug("no glibc mallopt: malloc left as it is")
        return {}
    mallopt.argtypes = [ctypes.c_int, ctypes.c_int]
    mallopt.restype = ctypes.c_int
    done: dict[str, int] = {}
    for env, param, value in (("MALLOC_ARENA_MAX", _M_ARENA_MAX, ARENA_MAX),
                              ("MALLOC_MMAP_THRESHOLD_", _M_MMAP_THRESHOLD, MMAP_THRESHOLD)):
        if env in os.environ:
            continue  # the operator chose; glibc already applied it
        if mallopt(param, value) == 1:
            done[env] = value
        else:
            log.warning("mallopt(%d, %d) failed: %s left at glibc's default", param, value, env)
    if done:
        log.debug("malloc tuned: %s", done)
    return done
