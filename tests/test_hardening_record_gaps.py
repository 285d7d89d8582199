"""Issue 15 follow-up: ``scanner record`` keeps one subscription for the whole run.

The former recorder closed its stream socket after every quiet second and subscribed again; a
cloud the daemon published between the close and the new subscription's ``hello`` was lost (one
in a 3-minute soak).  Here the switch is made certain to coincide with a publication: the
recorder's client publishes a scan (and waits until the daemon has sent it) every time it opens
a stream socket after its first.  A recorder that re-subscribes therefore misses those clouds;
one that keeps its subscription never opens a second socket and records every cloud.
"""

from __future__ import annotations

import threading
import time

import pytest

from scanner.client import ScannerClient
from scanner.commands.record import record
from tests.daemon_fakes import FakeDevice

pytestmark = pytest.mark.timeout(120)


def test_record_loses_nothing_across_quiet_periods(tmp_path, make_daemon) -> None:
    d = make_daemon(FakeDevice(fps=2000.0))
    out = tmp_path / "rec"
    result: dict = {}
    with ScannerClient(d.control_endpoint) as rec_client, ScannerClient(d.control_endpoint) as hook, \
            ScannerClient(d.control_endpoint) as driver:
        opened = []
        real_open = rec_client._open_sub

        def open_sub(*a, **kw):
            opened.append(time.monotonic())
            if len(opened) > 1:  # a second stream socket: a cloud is published during the switch
                hook.scan(timeout_s=30.0)
            return real_open(*a, **kw)

        rec_client._open_sub = open_sub  # type: ignore[method-assign]

        def run() -> None:
            result.update(record(rec_client, out, count=None, duration_s=7.0, request=None, quiet=True))

        t = threading.Thread(target=run)
        t.start()
        for _ in range(3):  # quiet spells longer than the recorder's 1 s poll, then a scan
            time.sleep(1.5)
            driver.scan(timeout_s=30.0)
        t.join(60)
        assert not t.is_alive()
        published = driver.status()["counters"]["scans_published"]
    ids = sorted(int(p.stem.rsplit("_", 1)[1]) for p in out.glob("scan_*.json"))
    assert published >= 3
    assert ids == list(range(1, published + 1)), f"recorded {ids} of {published} published"
    assert result["missing"] == 0 and result["missing_ids"] == [] and result["reconnects"] == 0
    assert len(opened) == 1  # one subscription for the whole run


def test_scan_gaps_by_id() -> None:
    from scanner.commands.record import ScanGaps, _ranges

    g = ScanGaps()
    for i in (1, 2, 5, 6, 9):
        g.see("a" * 16, i)
    g.failed("a" * 16, 4)  # a processing failure names its id: not a loss
    g.failed("a" * 16, None)  # a capture failure has none
    g.see("b" * 16, 3)  # a new session (daemon restarted) numbers from its own start
    g.see("b" * 16, 5)
    assert g.missing() == [3, 7, 8, 4]
    assert _ranges([3, 7, 8], 10) == ["3", "7-8"]
    assert _ranges(list(range(0, 20, 2)), 3) == ["0", "2", "4", "..."]
