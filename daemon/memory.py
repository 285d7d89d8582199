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

The fixed 128 KiB threshold has a price while scanning: every frame-sized temporary of every
reconstruction is a fresh mapping, page-faulted in (zeroed by the kernel) and unmapped again
(a TLB shootdown on every core running the scan's threads) - about 15,900 page faults and
60 ms of a full-frame scan's 300 ms CPU.  :class:`HeapKeeper` therefore lets a scanning daemon
keep its heap: from the first scan on, large arrays come from the heap and are reused by the
next scan (no faults), and once the daemon is idle again (no scan asked for, none in flight)
the threshold goes back to 128 KiB and ``malloc_trim(0)`` returns every free page, so the idle
RSS is what it was with the fixed threshold alone.  The peak inside a scan is about the same
either way (the scan's temporaries are resident while it runs).
"""

from __future__ import annotations

import ctypes
import ctypes.util
import gc
import logging
import os
import threading
import time

__all__ = ["ARENA_MAX", "COLLECT_INTERVAL_S", "HOLD_MMAP_THRESHOLD", "MMAP_THRESHOLD", "CycleCollector",
           "HeapKeeper", "tune_malloc"]

log = logging.getLogger("daemon.memory")

#: glibc arenas for the whole process
ARENA_MAX = 2
#: bytes; allocations at or above go to their own mmap and back to the kernel on free
MMAP_THRESHOLD = 128 * 1024
#: bytes; the mmap threshold while the daemon scans (glibc's largest, 32 MiB on 64-bit: below it a
#: reconstruction's temporaries come from the heap and the next scan reuses them)
HOLD_MMAP_THRESHOLD = 32 * 1024 * 1024
#: bytes; free memory at the heap's top that glibc keeps while scanning (default 128 KiB)
HOLD_TRIM_THRESHOLD = 1 << 30
DEFAULT_TRIM_THRESHOLD = 128 * 1024
#: seconds between the daemon's own full collections of reference cycles (CycleCollector)
COLLECT_INTERVAL_S = 2.0

_M_TRIM_THRESHOLD = -1  # glibc malloc.h
_M_MMAP_THRESHOLD = -3
_M_ARENA_MAX = -8

#: glibc's libc once :func:`tune_malloc` fixed the mmap threshold (HeapKeeper acts only then)
_tuned_libc: ctypes.CDLL | None = None


def _libc() -> ctypes.CDLL | None:
    name = ctypes.util.find_library("c")
    try:
        libc = ctypes.CDLL(name or "libc.so.6")
        libc.mallopt.argtypes = [ctypes.c_int, ctypes.c_int]
        libc.mallopt.restype = ctypes.c_int
        libc.malloc_trim.argtypes = [ctypes.c_size_t]
        libc.malloc_trim.restype = ctypes.c_int
    except (OSError, AttributeError):
        return None
    return libc


def tune_malloc() -> dict[str, int]:
    """Apply :data:`ARENA_MAX` and :data:`MMAP_THRESHOLD` through glibc ``mallopt``.

    Returns the settings applied (``{}`` when not on glibc or the environment set both).
    """
    global _tuned_libc
    libc = _libc()
    if libc is None:
        log.debug("no glibc mallopt: malloc left as it is")
        return {}
    mallopt = libc.mallopt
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
    if "MALLOC_MMAP_THRESHOLD_" in done and "MALLOC_TRIM_THRESHOLD_" not in os.environ:
        _tuned_libc = libc
    return done


class HeapKeeper:
    """Keeps the reconstruction's large arrays in the heap while the daemon scans (see the
    module docstring); a no-op unless :func:`tune_malloc` fixed the mmap threshold - so not in
    an embedding app or a test that did not call it, nor when the operator's environment set
    ``MALLOC_MMAP_THRESHOLD_`` or ``MALLOC_TRIM_THRESHOLD_``.

    :meth:`hold` before a scan, :meth:`release` once idle; both are cheap when there is nothing
    to change, and safe from any thread (glibc's ``mallopt`` and ``malloc_trim`` lock the arenas).
    It changes where memory comes from and when it is returned, never a result.
    """

    def __init__(self) -> None:
        self.held = False
        self.releases = 0
        #: ms the last release took (``malloc_trim`` walks every free chunk)
        self.last_release_ms = 0.0
        self._lock = threading.Lock()

    def hold(self) -> bool:
        """Large arrays from the heap, the heap's top kept; True if this call changed it."""
        libc = _tuned_libc
        if libc is None or self.held:
            return False
        with self._lock:
            if self.held:
                return False
            libc.mallopt(_M_TRIM_THRESHOLD, HOLD_TRIM_THRESHOLD)
            libc.mallopt(_M_MMAP_THRESHOLD, HOLD_MMAP_THRESHOLD)
            self.held = True
        return True

    def release(self) -> bool:
        """Back to the fixed 128 KiB threshold, every free heap page returned to the kernel;
        True if this call changed it."""
        libc = _tuned_libc
        if libc is None or not self.held:
            return False
        with self._lock:
            if not self.held:
                return False
            t0 = time.perf_counter()
            libc.mallopt(_M_MMAP_THRESHOLD, MMAP_THRESHOLD)
            libc.mallopt(_M_TRIM_THRESHOLD, DEFAULT_TRIM_THRESHOLD)
            libc.malloc_trim(0)
            self.held = False
            self.releases += 1
            self.last_release_ms = (time.perf_counter() - t0) * 1e3
        log.debug("heap released to the kernel in %.1f ms", self.last_release_ms)
        return True


class CycleCollector:
    """Frees reference cycles that hold frame-sized arrays, on the daemon's schedule.

    Python frees most objects by reference count, but not cycles, and an exception raised
    while another is handled makes one: the exception's traceback holds its frames, a frame
    holds the exception (``except ... as exc: raise Other from exc``), and every frame on the
    traceback - ``_run_frames`` with the capture's 36 raw frames, the reconstruction's maps -
    stays until the cyclic collector's oldest generation runs.  That generation runs after a
    number of *objects* survive, blind to their size: with ~165,000 long-lived objects after
    the imports, a daemon that allocates few objects per scan went minutes between full
    collections, and a faulty unit's retries and unplugs left 2 MB frames behind by the
    hundred (a 30-min fault soak grew from 950 to 1360 MB, falling back at each full
    collection).

    :meth:`freeze` moves what exists after start-up (modules, classes, kernels: the bulk of
    the objects, never garbage) out of the collector's sight, so a full collection scans only
    what the daemon made since - a few ms; :meth:`maybe_collect` then runs one at most every
    ``interval_s`` seconds (after each scan and each recovery), and no more than ``time_share``
    of the time (a collection holds every thread: one in a process that froze nothing, a test
    run or an embedding app, takes far longer).  It changes when memory is
    freed, never a result.
    """

    def __init__(self, interval_s: float = COLLECT_INTERVAL_S, time_share: float = 0.01) -> None:
        self.interval_s = float(interval_s)
        #: most of the time spent collecting (0.01: the next collection waits 100 x the last one)
        self.time_share = float(time_share)
        self.collections = 0
        self.freed = 0  # unreachable objects found, over the collector's life
        self.last_ms = 0.0
        self._last = time.monotonic()
        self._lock = threading.Lock()

    @staticmethod
    def freeze() -> None:
        """Collect once, then exclude every object alive now from later collections.

        Process-wide: the ``scanner daemon`` command calls it once, after its imports and
        before the unit is opened (objects frozen are never collected, so a unit's objects
        must not be among them); a library user embedding :class:`daemon.Daemon` may too."""
        gc.collect()
        gc.freeze()
        log.debug("gc: %d objects frozen after start-up", gc.get_freeze_count())

    def maybe_collect(self, force: bool = False) -> int | None:
        """A full collection unless one ran in the last ``interval_s`` s (``force``: now);
        returns the unreachable objects found, or None when it was not time."""
        now = time.monotonic()
        # at least interval_s apart, and at most ~1 % of the time in collections: a process that
        # did not freeze its start-up objects (a test run, an embedding app) pays far more per
        # collection, and a long one holds every thread (the GIL)
        if not force and now - self._last < max(self.interval_s, self.last_ms / 1e3 / self.time_share):
            return None
        if not self._lock.acquire(blocking=False):
            return None  # another thread is collecting right now
        try:
            t0 = time.perf_counter()
            n = gc.collect()
            self.last_ms = (time.perf_counter() - t0) * 1e3
            self._last = time.monotonic()
            self.collections += 1
            self.freed += n
        finally:
            self._lock.release()
        if n:
            log.debug("gc: %d unreachable objects freed in %.1f ms", n, self.last_ms)
        return n
