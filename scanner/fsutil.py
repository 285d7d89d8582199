"""File-system helpers shared by the writers: atomic files, the user's umask, stale temporaries.

Every file the tools write appears complete or not at all: it is written under a hidden
temporary name in the destination folder, fsync'ed and renamed over the final name
(:func:`atomic_write_bytes`).  Temporaries made by :mod:`tempfile` are mode 0600 / 0700;
:func:`apply_umask` gives the final file or folder the mode any other tool would (0666 / 0777
less the process umask).
"""

from __future__ import annotations

import contextlib
import logging
import os
import secrets
import shutil
import tempfile
import time
from collections.abc import Iterator
from pathlib import Path

__all__ = [
    "apply_umask",
    "atomic_path",
    "atomic_write_bytes",
    "atomic_write_text",
    "check_writable_file",
    "current_umask",
    "hidden_temp_path",
    "pid_alive",
    "sweep_dead_writers",
    "sweep_stale",
]

log = logging.getLogger("scanner.fsutil")


def current_umask() -> int:
    """The process umask (read from /proc where possible: os.umask() must set it to read it)."""
    try:
        for line in Path("/proc/self/status").read_text().splitlines():
            if line.startswith("Umask:"):
                return int(line.split()[1], 8)
    except (OSError, ValueError, IndexError):
        pass
    old = os.umask(0o022)
    os.umask(old)
    return old


def apply_umask(path: str | os.PathLike[str]) -> None:
    """Give ``path`` (file or folder, recursively for folders) the mode the umask asks for."""
    mask = current_umask()
    p = Path(path)
    if p.is_dir():
        p.chmod(0o777 & ~mask)
        for sub in p.rglob("*"):
            sub.chmod((0o777 if sub.is_dir() else 0o666) & ~mask)
    else:
        p.chmod(0o666 & ~mask)


def check_writable_file(path: str | os.PathLike[str], what: str = "") -> Path:
    """Make sure ``path`` can be written (its folder made if missing), before any long work.

    Creates and removes a hidden probe file next to it, so a parent that is a file, a
    read-only or virtual file system or a missing permission shows up now, as a
    :class:`~scanner.errors.FileAccessError` naming the path and the reason.
    """
    from scanner.errors import FileAccessError

    path = Path(path)
    label = what or str(path)
    if path.is_dir():
        raise FileAccessError(f"{label}: is a folder, expected a file path")
    try:
        path.parent.mkdir(parents=True, exist_ok=True)
        fd, probe = tempfile.mkstemp(prefix=f".{path.name}.", suffix=".probe", dir=path.parent)
        os.close(fd)
        os.unlink(probe)
    except FileExistsError as exc:
        raise FileAccessError(f"{label}: a part of the folder path is a file ({exc.filename})") from exc
    except OSError as exc:
        raise FileAccessError.from_os_error(exc, f"{label}: cannot write in {path.parent}") from exc
    return path


def hidden_temp_path(path: str | os.PathLike[str], suffix: str = ".part") -> Path:
    """A fresh hidden name ``.<name>.<12 hex><suffix>`` next to ``path`` (nothing is created).

    Writers take the name first and create the file with ``O_EXCL`` after, inside the block
    that removes it on failure, so no interruption can leave a temporary nobody knows of.
    """
    path = Path(path)
    return path.parent / f".{path.name}.{secrets.token_hex(6)}{suffix}"


@contextlib.contextmanager
def atomic_path(path: str | os.PathLike[str], suffix: str = ".part") -> Iterator[Path]:
    """A hidden temporary next to ``path`` to write; renamed over ``path`` when the block ends.

    The temporary (``.<name>.<random><suffix>`` in the destination folder, so the rename is
    atomic) exists, empty, with the mode a plain ``open()`` gives (0666 less the umask), when
    the block starts; the block writes it by name (a library that takes a path: open3d,
    OpenCV) or opens it.  On a normal exit it is fsync'ed and renamed over ``path``; on any
    exception, ``KeyboardInterrupt`` and the signals turned into exceptions included, it is
    removed and the exception goes on, so ``path`` is complete or untouched.  The name is
    chosen before the file is created, so an interruption at any point leaves no temporary
    behind.  The destination folder is created if missing.
    """
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = hidden_temp_path(path, suffix)
    try:
        os.close(os.open(tmp, os.O_WRONLY | os.O_CREAT | os.O_EXCL, 0o666))
        yield tmp
        fd = os.open(tmp, os.O_RDONLY)
        try:
            os.fsync(fd)
        finally:
            os.close(fd)
        os.replace(tmp, path)
    except BaseException:
        tmp.unlink(missing_ok=True)
        raise


def atomic_write_bytes(path: str | os.PathLike[str], data: bytes) -> Path:
    """Write ``data`` to ``path`` atomically (:func:`atomic_path`); umask mode."""
    path = Path(path)
    with atomic_path(path) as tmp:
        tmp.write_bytes(data)
    return path


def atomic_write_text(path: str | os.PathLike[str], text: str) -> Path:
    """:func:`atomic_write_bytes` of UTF-8 ``text``."""
    return atomic_write_bytes(path, text.encode("utf-8"))


def sweep_stale(folder: str | os.PathLike[str], prefix: str, *, older_than_s: float = 600.0) -> int:
    """Remove hidden temporaries ``folder/<prefix>*`` left by a killed writer; returns how many.

    Only entries not modified for ``older_than_s`` seconds are removed, so a writer running
    right now in the same folder keeps its temporary.
    """
    n = 0
    now = time.time()
    try:
        entries = list(Path(folder).glob(f"{prefix}*"))
    except OSError:
        return 0
    for p in entries:
        try:
            if now - p.lstat().st_mtime < older_than_s:
                continue
            if p.is_dir() and not p.is_symlink():
                shutil.rmtree(p)
            else:
                p.unlink()
            n += 1
            log.info("removed a stale temporary %s (left by an interrupted writer)", p)
        except OSError as exc:
            log.warning("cannot remove stale temporary %s: %s", p, exc)
    return n


def pid_alive(pid: int) -> bool:
    """True if a process ``pid`` exists (on this host)."""
    if pid <= 0:
        return False
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    except PermissionError:
        return True  # someone else's process
    return True


def sweep_dead_writers(folder: str | os.PathLike[str], prefix: str) -> int:
    """Remove temporaries ``folder/<prefix><pid>.*`` whose writing process is gone.

    Writers name their temporary ``<prefix><pid>.<random>`` (:func:`write_capture`), so one
    killed mid-write (SIGKILL, power loss) is recognised and swept by the next writer at once,
    while a writer still running keeps its own.
    """
    n = 0
    try:
        entries = list(Path(folder).glob(f"{prefix}*"))
    except OSError:
        return 0
    for p in entries:
        pid_text = p.name[len(prefix):].split(".", 1)[0]
        if not pid_text.isdigit() or pid_alive(int(pid_text)):
            continue
        try:
            if p.is_dir() and not p.is_symlink():
                shutil.rmtree(p)
            else:
                p.unlink()
            n += 1
            log.warning("removed %s, left by an interrupted writer (process %s)", p, pid_text)
        except OSError as exc:
            log.warning("cannot remove stale temporary %s: %s", p, exc)
    return n
