"""Self-test results database (SQLAlchemy Core): units, runs and checks, with migrations.

Any SQLAlchemy URL works (a factory's ``postgresql://...``); the default is a SQLite file.
Tables (schema version :data:`SCHEMA_VERSION`, see docs/selftest.md):

``units``   one row per unit serial (model, hardware revision, last firmware, first/last seen)
``runs``    one row per self-test run (uuid, unit, verdict, station, operator, limits revision
            and SHA-256, software version, report path, the whole result JSON)
``checks``  one row per check of a run (status, numeric or text value, unit, limit, reason,
            details JSON)
``schema_migrations``  the applied migrations (version, description, time)

Several stations writing at once lose nothing: every write is one transaction, taken on SQLite
with ``BEGIN IMMEDIATE`` (one writer at a time, WAL journal so readers never block, a busy
timeout), and a write that still meets a lock or a unique-key race is retried with backoff.
On PostgreSQL (tested against a real server, tests/test_db_postgres.py) migrations are
serialised with an advisory lock, so stations opening a fresh database at once migrate it once.
"""

from __future__ import annotations

import json
import logging
import random
import threading
import time
from collections.abc import Callable
from datetime import UTC, datetime
from pathlib import Path
from typing import Any

import sqlalchemy as sa
from sqlalchemy.engine import Connection, Engine

from scanner.errors import ScannerError
from scanner.selftest.result import SelftestResult

__all__ = ["DEFAULT_DB_URL", "MIGRATIONS", "SCHEMA_VERSION", "ResultsDB", "ResultsDBError", "open_db"]

log = logging.getLogger("scanner.selftest.db")

DEFAULT_DB_URL = "sqlite:///selftest-results.sqlite"


class ResultsDBError(ScannerError):
    """The results database cannot be opened, migrated or written."""

    code = "results_db"
    exit_status = 13


metadata = sa.MetaData()


def _unit_columns() -> list[sa.Column]:
    return [
        sa.Column("id", sa.Integer, primary_key=True, autoincrement=True),
        sa.Column("serial", sa.String(64), nullable=False, unique=True),
        sa.Column("model", sa.String(64), nullable=False, default=""),
        sa.Column("hardware_revision", sa.String(64), nullable=False, default=""),
        sa.Column("firmware", sa.String(64), nullable=False, default=""),
        sa.Column("first_seen", sa.String(40), nullable=False),
        sa.Column("last_seen", sa.String(40), nullable=False),
    ]


def _run_columns(schema: int) -> list[sa.Column]:
    cols = [
        sa.Column("id", sa.Integer, primary_key=True, autoincrement=True),
        sa.Column("run_id", sa.String(64), nullable=False, unique=True),
        sa.Column("unit_id", sa.Integer, sa.ForeignKey("units.id"), nullable=False),
        sa.Column("started_at", sa.String(40), nullable=False),
        sa.Column("finished_at", sa.String(40), nullable=False),
        sa.Column("passed", sa.Boolean, nullable=False),
        sa.Column("device_url", sa.String(512), nullable=False, default=""),
        sa.Column("station", sa.String(128), nullable=False, default=""),
        sa.Column("limits_revision", sa.String(64), nullable=False, default=""),
        sa.Column("limits_sha256", sa.String(64), nullable=False, default=""),
        sa.Column("software_version", sa.String(64), nullable=False, default=""),
        sa.Column("report_path", sa.String(1024), nullable=True),
        sa.Column("result_json", sa.Text, nullable=False),
    ]
    if schema >= 2:  # server-side default only, so inserts into a v1 table never name it
        cols.append(sa.Column("operator", sa.String(128), nullable=False, server_default=""))
    return cols


def _check_columns(schema: int) -> list[sa.Column]:
    cols = [
        sa.Column("id", sa.Integer, primary_key=True, autoincrement=True),
        sa.Column("run_pk", sa.Integer, sa.ForeignKey("runs.id", ondelete="CASCADE"), nullable=False),
        sa.Column("seq", sa.Integer, nullable=False),
        sa.Column("check_id", sa.String(64), nullable=False),
        sa.Column("name", sa.String(128), nullable=False),
        sa.Column("group_name", sa.String(32), nullable=False),
        sa.Column("status", sa.String(16), nullable=False),
        sa.Column("passed", sa.Boolean, nullable=False),
        sa.Column("value_num", sa.Float, nullable=True),
        sa.Column("value_text", sa.String(256), nullable=True),
        sa.Column("unit", sa.String(32), nullable=False, default=""),
        sa.Column("limit_min", sa.Float, nullable=True),
        sa.Column("limit_max", sa.Float, nullable=True),
        sa.Column("limit_text", sa.String(128), nullable=False, default=""),
        sa.Column("reason", sa.Text, nullable=False),
        sa.Column("details_json", sa.Text, nullable=False),
    ]
    if schema >= 2:
        cols.append(sa.Column("duration_s", sa.Float, nullable=False, server_default="0"))
    return cols


units = sa.Table("units", metadata, *_unit_columns())
runs = sa.Table("runs", metadata, *_run_columns(2))
checks = sa.Table("checks", metadata, *_check_columns(2))

migrations_table = sa.Table(
    "schema_migrations", metadata,
    sa.Column("version", sa.Integer, primary_key=True, autoincrement=False),
    sa.Column("description", sa.String(256), nullable=False),
    sa.Column("applied_at", sa.String(40), nullable=False),
)


def _m1(conn: Connection) -> None:
    """Base tables (schema as first released, without the columns of later migrations)."""
    m = sa.MetaData()
    sa.Table("units", m, *_unit_columns())
    sa.Table("runs", m, *_run_columns(1))
    sa.Table("checks", m, *_check_columns(1))
    m.create_all(conn)


def _m2(conn: Connection) -> None:
    """Operator per run, duration per check, indexes for per-unit history and per-check trends."""
    conn.execute(sa.text("ALTER TABLE runs ADD COLUMN operator VARCHAR(128) NOT NULL DEFAULT ''"))
    conn.execute(sa.text("ALTER TABLE checks ADD COLUMN duration_s FLOAT NOT NULL DEFAULT 0"))
    conn.execute(sa.text("CREATE INDEX ix_runs_unit ON runs (unit_id, started_at)"))
    conn.execute(sa.text("CREATE INDEX ix_checks_check ON checks (check_id, status)"))
    conn.execute(sa.text("CREATE INDEX ix_checks_run ON checks (run_pk)"))


#: (version, description, function); append only, never edit a released one
MIGRATIONS: list[tuple[int, str, Callable[[Connection], None]]] = [
    (1, "units, runs and checks tables", _m1),
    (2, "runs.operator, checks.duration_s, history indexes", _m2),
]
SCHEMA_VERSION = MIGRATIONS[-1][0]

#: PostgreSQL advisory lock key taken by every migration transaction ("SLDB" in ASCII)
_MIGRATION_LOCK = 0x534C4442


def _now() -> str:
    return datetime.now(UTC).isoformat(timespec="milliseconds")


def _is_retryable(exc: BaseException) -> bool:
    text = str(exc).lower()
    return isinstance(exc, sa.exc.OperationalError) and any(
        w in text for w in ("locked", "busy", "deadlock", "could not serialize"))


def _make_engine(url: str, busy_timeout_s: float) -> Engine:
    u = sa.engine.make_url(url)
    if u.get_backend_name() != "sqlite":
        return sa.create_engine(url, pool_pre_ping=True, future=True)
    if u.database and u.database != ":memory:":
        Path(u.database).expanduser().parent.mkdir(parents=True, exist_ok=True)
    eng = sa.create_engine(url, connect_args={"timeout": busy_timeout_s, "check_same_thread": False},
                           future=True)

    @sa.event.listens_for(eng, "connect")
    def _on_connect(dbapi_conn: Any, _record: Any) -> None:
        # let SQLAlchemy's "begin" event issue BEGIN itself (pysqlite's own is deferred)
        dbapi_conn.isolation_level = None
        cur = dbapi_conn.cursor()
        cur.execute(f"PRAGMA busy_timeout = {int(busy_timeout_s * 1000)}")
        if u.database and u.database != ":memory:":
            cur.execute("PRAGMA journal_mode = WAL")
            cur.execute("PRAGMA synchronous = NORMAL")
        cur.execute("PRAGMA foreign_keys = ON")
        cur.close()

    @sa.event.listens_for(eng, "begin")
    def _on_begin(conn: Connection) -> None:
        # take the write lock up front: two writers never deadlock upgrading a read lock
        conn.exec_driver_sql("BEGIN IMMEDIATE")

    return eng


class ResultsDB:
    """A results database at ``url`` (migrated to :data:`SCHEMA_VERSION` on open).

    Thread-safe: one engine (connection pool) per object; each public call is one transaction.
    """

    def __init__(self, url: str = DEFAULT_DB_URL, *, busy_timeout_s: float = 30.0, retries: int = 20,
                 migrate: bool = True, target_version: int | None = None) -> None:
        self.url = url
        self.retries = int(retries)
        try:
            self.engine = _make_engine(url, busy_timeout_s)
        except (sa.exc.ArgumentError, sa.exc.NoSuchModuleError, ImportError) as exc:
            raise ResultsDBError(f"results database URL {url!r} is not usable: {exc}") from exc
        self._lock = threading.Lock()
        if migrate:
            self.migrate(target_version)

    def close(self) -> None:
        self.engine.dispose()

    def __enter__(self) -> ResultsDB:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()

    # -- transactions with retry -------------------------------------------------------------
    def _tx(self, fn: Callable[[Connection], Any], what: str) -> Any:
        delay = 0.01
        for attempt in range(self.retries + 1):
            try:
                with self.engine.begin() as conn:
                    return fn(conn)
            except (sa.exc.OperationalError, sa.exc.IntegrityError) as exc:
                # a unique-key race (two stations adding the same unit) resolves on a retry;
                # a lock or busy error may need several
                race = isinstance(exc, sa.exc.IntegrityError) and attempt < 3
                if attempt >= self.retries or not (_is_retryable(exc) or race):
                    raise ResultsDBError(f"{what} failed on {self.url}: {exc.orig}") from exc
                log.debug("%s: retry %d after %s", what, attempt + 1, exc.orig)
                time.sleep(delay * (1.0 + random.random()))
                delay = min(delay * 2.0, 0.5)
            except sa.exc.SQLAlchemyError as exc:
                raise ResultsDBError(f"{what} failed on {self.url}: {exc}") from exc
        raise AssertionError("unreachable")  # pragma: no cover

    # -- schema ------------------------------------------------------------------------------
    def schema_version(self) -> int:
        def q(conn: Connection) -> int:
            if not sa.inspect(conn).has_table("schema_migrations"):
                return 0
            v = conn.execute(sa.select(sa.func.max(migrations_table.c.version))).scalar()
            return int(v or 0)
        return int(self._tx(q, "reading the schema version"))

    def migrate(self, target_version: int | None = None) -> int:
        """Apply the pending migrations (each in its own transaction); returns the new version."""
        target = SCHEMA_VERSION if target_version is None else int(target_version)
        if target > SCHEMA_VERSION:
            raise ResultsDBError(f"schema version {target} is newer than this tool knows ({SCHEMA_VERSION})")
        for version, desc, fn in MIGRATIONS:
            if version > target:
                break

            def apply(conn: Connection, version: int = version, desc: str = desc,
                      fn: Callable[[Connection], None] = fn) -> bool:
                if conn.dialect.name == "postgresql":
                    # stations opening the database at once migrate one after the other (DDL is
                    # transactional there; the lock is released at commit)
                    conn.execute(sa.text("SELECT pg_advisory_xact_lock(:k)"), {"k": _MIGRATION_LOCK})
                migrations_table.create(conn, checkfirst=True)
                done = conn.execute(sa.select(migrations_table.c.version).where(
                    migrations_table.c.version == version)).first()
                if done:
                    return False  # applied (maybe just now by another station)
                fn(conn)
                conn.execute(migrations_table.insert().values(version=version, description=desc,
                                                              applied_at=_now()))
                return True

            if self._tx(apply, f"schema migration {version} ({desc})"):
                log.info("results database %s migrated to schema %d: %s", self.url, version, desc)
        current = self.schema_version()
        if current > SCHEMA_VERSION:
            raise ResultsDBError(f"{self.url} has schema version {current}, newer than this tool "
                                 f"({SCHEMA_VERSION}): update the tool")
        return current

    # -- writes ------------------------------------------------------------------------------
    def record_run(self, result: SelftestResult) -> int:
        """Store a run (unit upserted, run and all its checks) in one transaction; returns its key."""
        d = result.to_dict()
        unit = d["unit"]
        serial = str(unit.get("serial") or "unknown")
        has_v2 = self.schema_version() >= 2

        def write(conn: Connection) -> int:
            now = _now()
            row = conn.execute(sa.select(units.c.id).where(units.c.serial == serial)).first()
            fields = {"model": str(unit.get("model", "")),
                      "hardware_revision": str(unit.get("hardware_revision", "")),
                      "firmware": str(unit.get("firmware", "")), "last_seen": now}
            if row is None:
                unit_pk = conn.execute(units.insert().values(serial=serial, first_seen=now, **fields)
                                       ).inserted_primary_key[0]
            else:
                unit_pk = row[0]
                conn.execute(units.update().where(units.c.id == unit_pk).values(**fields))
            lim = d.get("limits") or {}
            run_vals: dict[str, Any] = {
                "run_id": d["run_id"], "unit_id": unit_pk, "started_at": d["started_at"],
                "finished_at": d["finished_at"], "passed": bool(d["passed"]),
                "device_url": d.get("device_url", ""), "station": d.get("station", ""),
                "limits_revision": str(lim.get("revision", "")), "limits_sha256": str(lim.get("sha256", "")),
                "software_version": str((d.get("software") or {}).get("version", "")),
                "report_path": d.get("report_path"), "result_json": json.dumps(d, sort_keys=True),
            }
            if has_v2:
                run_vals["operator"] = d.get("operator", "")
            run_pk = conn.execute(_insert(runs, run_vals)).inserted_primary_key[0]
            rows = []
            for i, c in enumerate(d["checks"]):
                v = c.get("value")
                is_num = isinstance(v, (int, float)) and not isinstance(v, bool)
                limit = c.get("limit") or {}
                r = {"run_pk": run_pk, "seq": i, "check_id": c["id"], "name": c["name"],
                     "group_name": c["group"], "status": c["status"], "passed": bool(c["passed"]),
                     "value_num": float(v) if is_num else None,
                     "value_text": None if is_num or v is None else str(v)[:256],
                     "unit": c.get("unit", ""), "limit_min": limit.get("min"), "limit_max": limit.get("max"),
                     "limit_text": str(limit.get("text", "")), "reason": c.get("reason", ""),
                     "details_json": json.dumps(c.get("details", {}), sort_keys=True)}
                if has_v2:
                    r["duration_s"] = float(c.get("duration_s", 0.0))
                rows.append(r)
            if rows:
                conn.execute(checks.insert(), [_subset(checks, r) for r in rows])
            return int(run_pk)

        return int(self._tx(write, f"recording run {d['run_id']}"))

    # -- reads -------------------------------------------------------------------------------
    def get_run(self, run_id: str) -> dict[str, Any]:
        """A run rebuilt from the ``runs``/``checks``/``units`` rows (same keys as the JSON)."""
        def q(conn: Connection) -> dict[str, Any]:
            r = conn.execute(sa.select(runs, units.c.serial, units.c.model, units.c.hardware_revision,
                                       units.c.firmware).join(units, runs.c.unit_id == units.c.id)
                             .where(runs.c.run_id == run_id)).mappings().first()
            if r is None:
                raise ResultsDBError(f"no run {run_id!r} in {self.url}")
            rows = conn.execute(sa.select(checks).where(checks.c.run_pk == r["id"]).order_by(checks.c.seq)
                                ).mappings().all()
            out_checks = []
            for c in rows:
                value = c["value_num"] if c["value_num"] is not None else c["value_text"]
                limit = None
                if c["limit_text"] or c["limit_min"] is not None or c["limit_max"] is not None:
                    limit = {"min": c["limit_min"], "max": c["limit_max"], "unit": c["unit"],
                             "text": c["limit_text"]}
                out_checks.append({"id": c["check_id"], "name": c["name"], "group": c["group_name"],
                                   "status": c["status"], "passed": bool(c["passed"]), "value": value,
                                   "unit": c["unit"], "limit": limit, "reason": c["reason"],
                                   "details": json.loads(c["details_json"]),
                                   "duration_s": float(c.get("duration_s", 0.0) or 0.0)})
            return {"run_id": r["run_id"], "passed": bool(r["passed"]), "started_at": r["started_at"],
                    "finished_at": r["finished_at"], "device_url": r["device_url"], "station": r["station"],
                    "operator": r.get("operator", ""), "report_path": r["report_path"],
                    "unit": {"serial": r["serial"], "model": r["model"],
                             "hardware_revision": r["hardware_revision"], "firmware": r["firmware"]},
                    "limits": {"revision": r["limits_revision"], "sha256": r["limits_sha256"]},
                    "software_version": r["software_version"], "checks": out_checks,
                    "result_json": json.loads(r["result_json"])}
        return self._tx(q, f"reading run {run_id}")

    def list_runs(self, serial: str | None = None) -> list[dict[str, Any]]:
        """Runs (newest first): run id, serial, start time, verdict, station."""
        def q(conn: Connection) -> list[dict[str, Any]]:
            s = (sa.select(runs.c.run_id, units.c.serial, runs.c.started_at, runs.c.passed, runs.c.station)
                 .join(units, runs.c.unit_id == units.c.id)
                 .order_by(runs.c.started_at.desc(), runs.c.id.desc()))
            if serial is not None:
                s = s.where(units.c.serial == serial)
            return [dict(m) for m in conn.execute(s).mappings().all()]
        return self._tx(q, "listing runs")

    def count(self, table: str) -> int:
        t = {"units": units, "runs": runs, "checks": checks}[table]
        return int(self._tx(lambda conn: conn.execute(sa.select(sa.func.count()).select_from(t)).scalar(),
                            f"counting {table}"))


def _subset(table: sa.Table, values: dict[str, Any]) -> dict[str, Any]:
    return {k: v for k, v in values.items() if k in table.c}


def _insert(table: sa.Table, values: dict[str, Any]) -> Any:
    return table.insert().values(**_subset(table, values))


def open_db(url: str | None = None) -> ResultsDB:
    """Open (and migrate) the results database at ``url`` (default :data:`DEFAULT_DB_URL`)."""
    return ResultsDB(url or DEFAULT_DB_URL)
