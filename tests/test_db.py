"""Results database: round trip against the JSON, migrations, several writers at once."""

from __future__ import annotations

import multiprocessing as mp
import threading

import pytest
import sqlalchemy as sa

from scanner.selftest.db import SCHEMA_VERSION, ResultsDB, ResultsDBError
from tests.selftest_fakes import make_result


def _compare(row: dict, d: dict) -> None:
    for k in ("run_id", "passed", "started_at", "finished_at", "device_url", "station", "operator",
              "report_path"):
        assert row[k] == d[k], k
    assert row["unit"] == {k: d["unit"][k] for k in ("serial", "model", "hardware_revision", "firmware")}
    assert row["limits"] == {"revision": d["limits"]["revision"], "sha256": d["limits"]["sha256"]}
    assert row["checks"] == d["checks"]
    assert row["result_json"] == d


def test_round_trip_matches_json(tmp_path):
    db = ResultsDB(f"sqlite:///{tmp_path / 'r.sqlite'}")
    assert db.schema_version() == SCHEMA_VERSION
    res = make_result(passed=False)
    db.record_run(res)
    _compare(db.get_run(res.run_id), res.to_dict())
    assert db.list_runs("SN-TEST-1")[0]["passed"] is False
    with pytest.raises(ResultsDBError, match="no run"):
        db.get_run("nope")
    with pytest.raises(ResultsDBError, match="recording run"):
        db.record_run(res)  # same run id twice is refused, not silently duplicated
    assert db.count("runs") == 1 and db.count("checks") == 4


def test_migration_from_v1_keeps_data(tmp_path):
    url = f"sqlite:///{tmp_path / 'old.sqlite'}"
    old = ResultsDB(url, target_version=1)
    assert old.schema_version() == 1
    insp = sa.inspect(old.engine)
    assert "operator" not in {c["name"] for c in insp.get_columns("runs")}
    r1 = make_result("SN-OLD")
    old.record_run(r1)
    old.close()
    new = ResultsDB(url)
    assert new.schema_version() == SCHEMA_VERSION == 2
    got = new.get_run(r1.run_id)
    assert got["operator"] == ""  # column added by migration 2 with its default
    assert [c["id"] for c in got["checks"]] == [c.id for c in r1.checks]
    assert all(c["duration_s"] == 0.0 for c in got["checks"])
    r2 = make_result("SN-OLD")
    new.record_run(r2)
    _compare(new.get_run(r2.run_id), r2.to_dict())
    assert new.count("units") == 1
    with pytest.raises(ResultsDBError, match="newer"):
        ResultsDB(url, target_version=SCHEMA_VERSION + 1)


def test_bad_url_is_a_clear_error():
    with pytest.raises(ResultsDBError, match="not usable"):
        ResultsDB("nosuchdialect://x/y")


def _writer(url: str, serials: list[str], n: int, out: list | None = None) -> list[str]:
    db = ResultsDB(url, busy_timeout_s=5.0)
    ids = []
    for i in range(n):
        r = make_result(serials[i % len(serials)], passed=bool(i % 2), station=f"st-{serials[0]}")
        db.record_run(r)
        ids.append(r.run_id)
    db.close()
    if out is not None:
        out.extend(ids)
    return ids


def test_concurrent_threads_lose_nothing(tmp_path):
    url = f"sqlite:///{tmp_path / 'threads.sqlite'}"
    ids: list[str] = []
    threads = [threading.Thread(target=_writer, args=(url, ["SN-A", "SN-B", f"SN-T{t}"], 15, ids))
               for t in range(8)]
    for t in threads:
        t.start()
    for t in threads:
        t.join()
    db = ResultsDB(url)
    assert len(ids) == 120
    assert db.count("runs") == 120 and db.count("checks") == 480
    assert db.count("units") == 2 + 8
    assert {r["run_id"] for r in db.list_runs()} == set(ids)


def _proc_main(url: str, k: int, q) -> None:
    q.put(_writer(url, ["SN-SHARED", f"SN-P{k}"], 12))


def test_concurrent_processes_lose_nothing(tmp_path):
    url = f"sqlite:///{tmp_path / 'procs.sqlite'}"
    ctx = mp.get_context("fork" if "fork" in mp.get_all_start_methods() else "spawn")
    q = ctx.Queue()
    procs = [ctx.Process(target=_proc_main, args=(url, k, q)) for k in range(4)]
    for p in procs:
        p.start()
    ids = [i for _ in procs for i in q.get(timeout=120)]
    for p in procs:
        p.join(timeout=60)
        assert p.exitcode == 0
    db = ResultsDB(url)
    assert len(ids) == 48
    assert {r["run_id"] for r in db.list_runs()} == set(ids)
    assert db.count("checks") == 48 * 4 and db.count("units") == 5
    got = db.get_run(ids[7])
    assert got["result_json"]["run_id"] == ids[7]
