"""The daemon over the simulated unit (sim://): unplug during continuous scanning."""

from __future__ import annotations

import threading
import time
import zlib

import numpy as np
import pytest

from daemon import Daemon
from hil_sim.stripes import open_test_sim
from scanner.client import ScannerClient
from scanner.errors import DeviceDisconnectedError
from scanner.pointcloud import PointCloud
from scanner.stream import CloudMessage
from tests.daemon_fakes import ipc_config

pytestmark = pytest.mark.timeout(240)


class _Unit:
    """One physical simulated unit: the daemon may close and reopen it, the unit persists
    (as hardware does) and stays unplugged until it is plugged back in."""

    def __init__(self, query: str) -> None:
        self.scanner = open_test_sim(query)
        self.opens = 0
        self.lock = threading.Lock()

    def opener(self, url: str):
        with self.lock:
            if not self.scanner.sim.plugged:
                raise DeviceDisconnectedError(f"{url}: unit unplugged")
            self.opens += 1
            return _Handle(self.scanner)


class _Handle:
    def __init__(self, s) -> None:
        self._s = s

    def __getattr__(self, name):
        return getattr(self._s, name)

    def close(self) -> None:  # the daemon's close on a fault; the unit itself stays
        pass


def _crc(capture) -> int:
    return zlib.crc32(capture.left.tobytes()) ^ zlib.crc32(capture.right.tobytes())


def test_unplug_during_continuous_scanning_recovers(tmp_path) -> None:
    with open_test_sim() as clean:
        ref = _crc(clean.capture())  # noise-free source: every good capture is bit-identical

    def processor(scanner, capture):
        return PointCloud(np.zeros((100, 3), np.float32)), {"crc": _crc(capture)}

    unit = _Unit("faults=unplug:60,replug:0.5")  # vanishes after 60 frames, back 0.5 s later
    cfg = ipc_config(tmp_path, device="sim://?scene=testcard")
    try:
        with Daemon(cfg, opener=unit.opener, processor=processor) as d, \
                ScannerClient(d.control_endpoint) as c:
            sub = c.subscribe(events=True, timeout_s=30)
            c.start_continuous(rate_hz=0)
            clouds, events = [], []
            end = time.monotonic() + 120
            for m in sub:
                if isinstance(m, CloudMessage):
                    clouds.append(m)
                else:
                    events.append(m)
                types = [e["type"] for e in events]
                if "recovered" in types:
                    t_back = events[types.index("recovered")]["time_us"]
                    if sum(1 for x in clouds if x.header["capture_start_us"] > t_back) >= 3:
                        break  # scanning resumed by itself after the re-plug
                if time.monotonic() > end:
                    break
            c.stop()
            st = c.status()
    finally:
        unit.scanner.close()
    types = [e["type"] for e in events]
    assert "fault" in types, types
    assert "recovered" in types, types
    fault = events[types.index("fault")]
    assert fault["code"] == "disconnected"
    assert [m.header["crc"] for m in clouds] == [ref] * len(clouds), "a corrupt capture was published"
    ids = [m.scan_id for m in clouds]
    assert ids == sorted(set(ids))
    assert unit.scanner.sim.unplugs == 1 and st["counters"]["recoveries"] >= 1
