"""Footprint on the board: ``scanner daemon`` on replay:// imports only what it uses (no open3d,
matplotlib, SQLAlchemy, depthai, mcap: their backends and commands are not in play)."""

from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from scanner.calib import StereoCalibration
from scanner.capture import Capture, write_capture
from scanner.patterns import default_pattern_set

pytestmark = pytest.mark.timeout(600)

ROOT = Path(__file__).resolve().parents[1]

#: modules a replay:// daemon must not load (each belongs to a backend or command not in use)
NOT_NEEDED = ("open3d", "matplotlib", "sqlalchemy", "psycopg", "depthai", "mcap", "mcap_ros2", "rosbags",
              "usb", "scanner.selftest", "scanner.fusion", "calibration.charuco", "hil_sim.render")

# runs the real CLI (scanner daemon ...) in a thread of a fresh interpreter, scans through the
# client, shuts the daemon down and prints the loaded modules
_SCRIPT = """
import json, sys, threading
from scanner.cli import main
from scanner.client import ScannerClient
ctl, stream, device, n = sys.argv[1:5]
rc = []
t = threading.Thread(target=lambda: rc.append(main(["daemon", "--device", device, "--control", ctl,
                                                    "--stream", stream])), daemon=True)
t.start()
with ScannerClient(ctl, stream, timeout_s=60) as c:
    points = [len(c.scan(timeout_s=300)) for _ in range(int(n))]
    c.shutdown()
t.join(60)
print(json.dumps({"rc": rc, "points": points, "modules": sorted(sys.modules)}))
"""


def _replay_folder(tmp_path: Path) -> Path:
    w, h = 64, 48
    K = np.array([[60.0, 0, w / 2], [0, 60.0, h / 2], [0, 0, 1]])
    cal = StereoCalibration(w, h, K, np.zeros(5), K, np.zeros(5), np.eye(3), np.array([-60.0, 0, 0]),
                            metadata={"device_serial": "REC-FOOT"})
    seq = default_pattern_set().sequence()
    left = np.random.default_rng(5).integers(0, 1024, (len(seq), h, w)).astype(np.uint16)
    return write_capture(tmp_path / "take", Capture(seq, left, left[:, :, ::-1].copy(), cal, 10, {}))


def test_replay_daemon_imports_only_what_it_uses(tmp_path):
    folder = _replay_folder(tmp_path)
    r = subprocess.run([sys.executable, "-c", _SCRIPT, f"ipc://{tmp_path}/c", f"ipc://{tmp_path}/s",
                        f"replay://{folder}?rate=0", "3"], cwd=ROOT, capture_output=True, text=True,
                       timeout=540)
    assert r.returncode == 0, r.stderr[-3000:]
    out = json.loads(r.stdout.strip().splitlines()[-1])
    assert out["rc"] == [0] and len(out["points"]) == 3
    mods = set(out["modules"])
    assert "daemon.core" in mods and "scanner.backends.replay" in mods  # it did run the replay daemon
    loaded = [m for m in NOT_NEEDED if m in mods or any(x.startswith(m + ".") for x in mods)]
    assert loaded == []
