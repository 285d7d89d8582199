"""The self-test results database on a real PostgreSQL server (the ``pg_server`` fixture starts
one from Debian's binaries), plus ``scanner selftest history`` on PostgreSQL and SQLite."""

from __future__ import annotations

import json
import multiprocessing as mp
import threading
import uuid
from dataclasses import replace
from datetime import UTC, datetime, timedelta

import pytest
import sqlalchemy as sa

from scanner.cli import main
from scanner.selftest.db import SCHEMA_VERSION, ResultsDB
from scanner.selftest.history import history, parse_since
from scanner.selftest.result import CheckResult
from tests.selftest_fakes import make_result

_counter = iter(range(10**6))


@pytest.fixture
def pg_url(pg_server):
    """A fresh, empty database on the session's server."""
    return pg_server.createdb(f"t{next(_counter)}_{uuid.uuid4().hex[:8]}")


def test_round_trip_on_postgres(pg_url):
    db = ResultsDB(pg_url)
    assert db.engine.dialect.name == "postgresql"
    assert db.schema_version() == SCHEMA_VERSION
    res = make_result(passed=False)
    db.record_run(res)
    got = db.get_run(res.run_id)
    assert got["result_json"] == res.to_dict()
    assert got["checks"] == res.to_dict()["checks"]
    assert db.list_runs("SN-TEST-1")[0]["passed"] is False
    db.close()


def _station(url: str, station: str, serials: list[str], n: int, out: list[str], errors: list) -> None:
    try:
        db = ResultsDB(url)  # every station opens (and migrates) the database itself
        for i in range(n):
            r = make_result(serials[i % len(serials)], passed=bool(i % 3), station=station)
            db.record_run(r)
            out.append(r.run_id)
        db.close()
    except BaseException as exc:  # reported to the parent
        errors.append(repr(exc))


def _process(url: str, k: int, q) -> None:
    ids: list[str] = []
    errors: list = []
    threads = [threading.Thread(target=_station, args=(url, f"p{k}-st{j}", ["SN-SHARED", f"SN-P{k}",
                                                                           f"SN-P{k}-{j}"], 10, ids, errors))
               for j in range(2)]
    for t in threads:
        t.start()
    for t in threads:
        t.join()
    q.put((ids, errors))


def test_eight_stations_four_processes_lose_nothing(pg_url):
    # a fresh database: the 8 stations also race to create the schema
    ctx = mp.get_context("fork" if "fork" in mp.get_all_start_methods() else "spawn")
    q = ctx.Queue()
    procs = [ctx.Process(target=_process, args=(pg_url, k, q)) for k in range(4)]
    for p in procs:
        p.start()
    results = [q.get(timeout=180) for _ in procs]
    for p in procs:
        p.join(timeout=60)
        assert p.exitcode == 0
    errors = [e for _, errs in results for e in errs]
    assert errors == []
    ids = [i for got, _ in results for i in got]
    assert len(ids) == len(set(ids)) == 8 * 10
    db = ResultsDB(pg_url)
    assert db.schema_version() == SCHEMA_VERSION
    with db.engine.connect() as c:  # each migration applied exactly once
        q = sa.text("SELECT version FROM schema_migrations ORDER BY version")
        versions = [r[0] for r in c.execute(q)]
    assert versions == list(range(1, SCHEMA_VERSION + 1))
    assert {r["run_id"] for r in db.list_runs()} == set(ids)
    assert db.count("runs") == 80 and db.count("checks") == 80 * 4
    assert db.count("units") == 1 + 4 + 8  # the shared unit once, despite 8 stations adding it
    stations = {r["station"] for r in db.list_runs()}
    assert stations == {f"p{k}-st{j}" for k in range(4) for j in range(2)}
    sample = db.get_run(ids[37])
    assert sample["result_json"]["run_id"] == ids[37] and len(sample["checks"]) == 4
    db.close()


def test_migration_of_an_existing_postgres_database(pg_url):
    old = ResultsDB(pg_url, target_version=1)  # the schema as first released
    assert old.schema_version() == 1
    cols = {c["name"] for c in sa.inspect(old.engine).get_columns("runs")}
    assert "operator" not in cols
    r1 = make_result("SN-OLD")
    old.record_run(r1)
    old.close()

    new = ResultsDB(pg_url)  # the current code migrates it
    assert new.schema_version() == SCHEMA_VERSION
    insp = sa.inspect(new.engine)
    assert "operator" in {c["name"] for c in insp.get_columns("runs")}
    assert "duration_s" in {c["name"] for c in insp.get_columns("checks")}
    assert "ix_runs_unit" in {i["name"] for i in insp.get_indexes("runs")}
    got = new.get_run(r1.run_id)
    assert got["operator"] == "" and all(c["duration_s"] == 0.0 for c in got["checks"])
    r2 = make_result("SN-OLD")
    new.record_run(r2)
    assert new.get_run(r2.run_id)["result_json"] == r2.to_dict()
    assert new.count("units") == 1 and new.count("runs") == 2
    new.close()


# -- history ---------------------------------------------------------------------------------------
T0 = datetime(2026, 1, 1, tzinfo=UTC)


def _trend_run(serial: str, day: float, ps: float, f: float, ok: bool = True, interlock: str = "pass"):
    t = (T0 + timedelta(days=day)).isoformat(timespec="milliseconds")
    lim = {"min": None, "max": 0.05, "unit": "mm", "text": "<= 0.05 mm"}
    cs = [CheckResult("probing_size", "Probing error size PS", "metrology", "pass" if ok else "fail", ps,
                      "mm", lim, "r"),
          CheckResult("flatness", "Flatness measurement error F", "metrology", "pass", f, "mm", lim, "r"),
          CheckResult("interlock", "Interlock", "device", interlock, None, "", None, "r")]
    return replace(make_result(serial, passed=ok), run_id=str(uuid.uuid4()), started_at=t, finished_at=t,
                   checks=cs)


def _fill(db: ResultsDB) -> None:
    # SN-A: PS grows 0.003 mm per 30 days (0.0001 mm/day) from 0.010, F constant; the last run fails
    for day in range(0, 61, 10):
        db.record_run(_trend_run("SN-A", day, 0.010 + 0.0001 * day, 0.02, ok=day != 60))
    db.record_run(_trend_run("SN-B", 5, 0.02, 0.03, interlock="skipped"))


def _check_history(h: dict) -> None:
    a = next(u for u in h["units"] if u["serial"] == "SN-A")
    assert a["runs"] == 7 and a["passed_runs"] == 6 and a["pass_rate"] == pytest.approx(6 / 7)
    assert a["last_passed"] is False
    ps = next(c for c in a["checks"] if c["id"] == "probing_size")
    assert ps["pass_rate"] == pytest.approx(6 / 7) and ps["statuses"] == {"fail": 1, "pass": 6}
    assert ps["slope_per_30d"] == pytest.approx(0.003, rel=1e-6)
    assert ps["last_value"] == pytest.approx(0.016) and ps["trend_span_days"] == pytest.approx(60.0)
    f = next(c for c in a["checks"] if c["id"] == "flatness")
    assert f["slope_per_30d"] == pytest.approx(0.0, abs=1e-12) and f["pass_rate"] == 1.0
    lock = next(c for c in a["checks"] if c["id"] == "interlock")
    assert lock["pass_rate"] == 1.0 and lock["values"] == 0 and lock["slope_per_30d"] is None
    b = next(u for u in h["units"] if u["serial"] == "SN-B")
    assert b["runs"] == 1 and b["pass_rate"] == 0.0  # a skipped check fails the run
    skip = next(c for c in b["checks"] if c["id"] == "interlock")
    assert skip["pass_rate"] is None and skip["statuses"] == {"skipped": 1}  # skipped is not judged
    assert next(c for c in b["checks"] if c["id"] == "probing_size")["slope_per_30d"] is None  # one value


def test_history_sqlite(tmp_path):
    db = ResultsDB(f"sqlite:///{tmp_path / 'h.sqlite'}")
    _fill(db)
    _check_history(history(db))
    only = history(db, serial="SN-A", since=parse_since("2026-01-31"))
    assert [u["serial"] for u in only["units"]] == ["SN-A"] and only["units"][0]["runs"] == 4
    ps = next(c for c in only["units"][0]["checks"] if c["id"] == "probing_size")
    assert ps["slope_per_30d"] == pytest.approx(0.003, rel=1e-6)
    assert ps["trend_span_days"] == pytest.approx(30.0)
    assert history(db, serial="SN-NONE")["units"] == []


def test_history_cli_on_postgres(pg_url, capsys):
    db = ResultsDB(pg_url)
    _fill(db)
    db.close()
    assert main(["selftest", "history", "--db", pg_url, "--json"]) == 0
    h = json.loads(capsys.readouterr().out)
    assert h["ok"] is True and h["format"] == "sl-selftest-history"
    _check_history(h)
    assert main(["selftest", "history", "--db", pg_url, "--serial", "SN-A", "--since", "2026-02-01"]) == 0
    text = capsys.readouterr().out
    assert text.startswith("SN-A (sl-face-scanner): 3 runs, 2 passed (67 %)")
    assert "Probing error size PS" in text and "+0.003 mm/30 d" in text and "SN-B" not in text


def test_history_cli_errors(tmp_path, capsys):
    missing = tmp_path / "nope.sqlite"
    assert main(["selftest", "history", "--db", f"sqlite:///{missing}"]) == 13
    assert "no results database" in capsys.readouterr().err and not missing.exists()
    db = ResultsDB(f"sqlite:///{tmp_path / 'ok.sqlite'}")
    db.close()
    ok = f"sqlite:///{tmp_path / 'ok.sqlite'}"
    assert main(["selftest", "history", "--db", ok, "--since", "soon"]) == 2
    assert "--since 'soon'" in capsys.readouterr().err
    assert main(["selftest"]) == 2
    assert "needs --device" in capsys.readouterr().err
