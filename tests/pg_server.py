"""A throw-away PostgreSQL server for the tests: initdb into a temporary folder, ``postgres`` on
a unix socket in that folder (no TCP), stopped and removed at the end.

The binaries come from Debian's ``postgresql`` package (``./run`` installs it when missing),
found under ``/usr/lib/postgresql/*/bin`` (the newest version) or on ``PATH``.  PostgreSQL
refuses to run as root, so when the tests run as root (CI) the folder is handed to the
``postgres`` system user and both programs run through ``runuser -u postgres --``.
"""

from __future__ import annotations

import glob
import os
import pwd
import shutil
import socket
import subprocess
import tempfile
import time
from pathlib import Path

__all__ = ["PgServer", "find_pg_bin"]


def find_pg_bin() -> Path | None:
    """The folder holding ``initdb`` and ``postgres`` (newest major version), or None."""
    cands = sorted(glob.glob("/usr/lib/postgresql/*/bin"), key=lambda p: int(Path(p).parent.name)
                   if Path(p).parent.name.isdigit() else 0)
    for d in reversed(cands):
        if (Path(d) / "initdb").exists() and (Path(d) / "postgres").exists():
            return Path(d)
    exe = shutil.which("initdb")
    if exe and shutil.which("postgres"):
        return Path(exe).parent
    return None


def _free_port() -> int:
    # the port only names the socket file (.s.PGSQL.PORT); a free TCP port keeps it unique anyway
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return int(s.getsockname()[1])


class PgServer:
    """One server: ``start()``, :meth:`url` per database, :meth:`createdb`, ``stop()``."""

    def __init__(self, bin_dir: Path) -> None:
        self.bin_dir = bin_dir
        self.root = Path(tempfile.mkdtemp(prefix="sl-pg-"))
        self.data = self.root / "data"
        self.port = _free_port()
        self.proc: subprocess.Popen[bytes] | None = None
        self._as_postgres = os.geteuid() == 0
        self.user = "postgres"
        if self._as_postgres:
            pw = pwd.getpwnam("postgres")
            os.chown(self.root, pw.pw_uid, pw.pw_gid)
            self.root.chmod(0o700)

    def _cmd(self, *argv: str) -> list[str]:
        return (["runuser", "-u", "postgres", "--"] if self._as_postgres else []) + list(argv)

    def start(self, timeout_s: float = 60.0) -> PgServer:
        log = self.root / "initdb.log"
        with open(log, "wb") as f:
            r = subprocess.run(self._cmd(str(self.bin_dir / "initdb"), "-D", str(self.data), "-U", self.user,
                                         "--auth=trust", "-E", "UTF8", "--no-sync"),
                               stdout=f, stderr=subprocess.STDOUT, timeout=timeout_s)
        if r.returncode != 0:
            raise RuntimeError(f"initdb failed ({r.returncode}): {log.read_text()[-2000:]}")
        self._server_log = open(self.root / "server.log", "wb")  # noqa: SIM115 - closed in stop()
        self.proc = subprocess.Popen(
            self._cmd(str(self.bin_dir / "postgres"), "-D", str(self.data), "-p", str(self.port),
                      "-k", str(self.root), "-c", "listen_addresses=", "-c", "fsync=off",
                      "-c", "max_connections=100", "-c", "shared_buffers=16MB"),
            stdout=self._server_log, stderr=subprocess.STDOUT)
        sock = self.root / f".s.PGSQL.{self.port}"
        deadline = time.monotonic() + timeout_s
        while time.monotonic() < deadline:
            if self.proc.poll() is not None:
                raise RuntimeError(f"postgres exited ({self.proc.returncode}): "
                                   f"{(self.root / 'server.log').read_text()[-2000:]}")
            if sock.exists() and self._ready():
                return self
            time.sleep(0.1)
        self.stop()
        raise RuntimeError(f"postgres did not accept connections within {timeout_s} s")

    def _ready(self) -> bool:
        import psycopg

        try:
            with psycopg.connect(host=str(self.root), port=self.port, user=self.user, dbname="postgres",
                                 connect_timeout=2):
                return True
        except psycopg.OperationalError:
            return False

    def createdb(self, name: str) -> str:
        """Create database ``name``; returns its SQLAlchemy URL."""
        import psycopg

        with psycopg.connect(host=str(self.root), port=self.port, user=self.user, dbname="postgres",
                             autocommit=True) as c:
            c.execute(f'CREATE DATABASE "{name}"')
        return self.url(name)

    def url(self, dbname: str) -> str:
        """The SQLAlchemy URL (psycopg 3 driver, unix socket in :attr:`root`)."""
        return f"postgresql+psycopg://{self.user}@/{dbname}?host={self.root}&port={self.port}"

    def stop(self) -> None:
        if self.proc is not None and self.proc.poll() is None:
            self.proc.terminate()  # runuser passes SIGTERM on: postgres' "smart" shutdown
            try:
                self.proc.wait(timeout=30)
            except subprocess.TimeoutExpired:
                self.proc.kill()
                self.proc.wait(timeout=10)
        self.proc = None
        if getattr(self, "_server_log", None) is not None:
            self._server_log.close()
            self._server_log = None
        shutil.rmtree(self.root, ignore_errors=True)
