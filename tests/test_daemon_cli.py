"""``scanner daemon`` as a process: READY over sd_notify, control, shutdown, refusals; the unit."""

from __future__ import annotations

import configparser
import os
import signal
import socket
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from scanner.calib import StereoCalibration
from scanner.capture import Capture, write_capture
from scanner.client import ScannerClient
from scanner.patterns import default_pattern_set

pytestmark = pytest.mark.timeout(180)
ROOT = Path(__file__).resolve().parents[1]


def _folder(tmp_path) -> Path:
    seq = default_pattern_set().sequence()
    K = np.array([[30.0, 0, 16], [0, 30.0, 12], [0, 0, 1]])
    cal = StereoCalibration(32, 24, K, np.zeros(5), K, np.zeros(5), np.eye(3), np.array([-60.0, 0, 0]))
    f = np.zeros((len(seq), 24, 32), np.uint16)
    return write_capture(tmp_path / "cap", Capture(seq, f, f.copy(), cal, 10))


def _spawn(tmp_path, *extra: str, env_extra: dict | None = None) -> subprocess.Popen:
    env = dict(os.environ, PYTHONPATH=str(ROOT), **(env_extra or {}))
    return subprocess.Popen([sys.executable, "-m", "scanner.cli", "daemon", *extra], env=env, cwd=ROOT,
                            stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)


def test_daemon_process_ready_status_shutdown(tmp_path) -> None:
    ns = socket.socket(socket.AF_UNIX, socket.SOCK_DGRAM)
    ns.bind(str(tmp_path / "notify"))
    ns.settimeout(60)
    ctl = f"ipc://{tmp_path}/c"
    p = _spawn(tmp_path, "--device", f"replay://{_folder(tmp_path)}?rate=0", "--control", ctl,
               "--stream", f"ipc://{tmp_path}/s", "--log-format", "json",
               env_extra={"NOTIFY_SOCKET": str(tmp_path / "notify")})
    try:
        msg = b""
        while not msg.startswith(b"READY=1"):
            msg = ns.recv(4096)
        with ScannerClient(ctl, timeout_s=10) as c:
            st = c.status()
            assert st["device"]["url"].startswith("replay://") and st["stream_endpoint"].endswith("/s")
            assert c.shutdown()["shutting_down"]
        _out, err = p.communicate(timeout=60)
        assert p.returncode == 0, err[-2000:]
        assert '"logger":"scanner.daemon"' in err  # structured (JSON) log lines
    finally:
        if p.poll() is None:
            p.kill()
        ns.close()


def test_daemon_process_stops_on_sigterm(tmp_path) -> None:
    ctl = f"ipc://{tmp_path}/c"
    p = _spawn(tmp_path, "--device", f"replay://{_folder(tmp_path)}?rate=0", "--control", ctl,
               "--stream", f"ipc://{tmp_path}/s")
    try:
        with ScannerClient(ctl, timeout_s=60) as c:
            c.ping()
        p.send_signal(signal.SIGTERM)
        p.communicate(timeout=60)
        assert p.returncode == 0
    finally:
        if p.poll() is None:
            p.kill()


def test_daemon_refuses_public_bind_without_curve(tmp_path) -> None:
    p = _spawn(tmp_path, "--device", "sim://", "--control", "tcp://0.0.0.0:5999")
    _out, err = p.communicate(timeout=60)
    assert p.returncode == 2 and "needs CURVE" in err


def test_systemd_unit_has_notify_watchdog_restart_and_hardening() -> None:
    cp = configparser.ConfigParser(strict=False, interpolation=None)
    cp.optionxform = str  # keep key case
    cp.read(ROOT / "udev" / "sl-scanner-daemon.service")
    svc = cp["Service"]
    assert svc["Type"] == "notify" and svc["Restart"] == "on-failure"
    assert svc["WatchdogSec"].rstrip("s").isdigit()
    assert "scanner daemon" in svc["ExecStart"]
    for key in ("NoNewPrivileges", "ProtectSystem", "PrivateTmp", "ProtectHome"):
        assert key in svc
