"""Issue 15 regression suite, command line and files: reconstruct errors, capture folders, keys,
fault URLs, interrupted writers, daemon bind failures as a process."""

from __future__ import annotations

import contextlib
import json
import os
import shutil
import signal
import socket
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from scanner.calib import StereoCalibration, load_calibration
from scanner.capture import Capture, read_capture, write_capture
from scanner.cli import main
from scanner.errors import CalibrationError, CaptureFormatError, ParameterError
from scanner.patterns import default_pattern_set

pytestmark = pytest.mark.timeout(180)
ROOT = Path(__file__).resolve().parents[1]


def _capture(tmp_path: Path, name: str = "cap") -> Path:
    seq = default_pattern_set().sequence()
    K = np.array([[30.0, 0, 16], [0, 30.0, 12], [0, 0, 1]])
    cal = StereoCalibration(32, 24, K, np.zeros(5), K, np.zeros(5), np.eye(3), np.array([-60.0, 0, 0]))
    f = np.zeros((len(seq), 24, 32), np.uint16)
    return write_capture(tmp_path / name, Capture(seq, f, f.copy(), cal, 10))


# -- 5. calibration files that are not YAML -------------------------------------------------------
@pytest.mark.parametrize("content", [b"foo: [", bytes(range(256)) * 4,
                                     b"%YAML:1.0\n---\nK1: !!opencv-matrix\n", b"\x00\x01\x02garbage",
                                     b"<?xml version='1.0'?><opencv_storage><a>"])
def test_calibration_not_yaml_is_calibration_error(tmp_path, content) -> None:
    p = tmp_path / "c.yaml"
    p.write_bytes(content)
    with pytest.raises(CalibrationError):
        load_calibration(p)


@settings(max_examples=40, deadline=None, suppress_health_check=[HealthCheck.function_scoped_fixture])
@given(data=st.binary(min_size=1, max_size=300))
def test_any_bytes_as_calibration_give_calibration_error(tmp_path, data) -> None:
    p = tmp_path / "fuzz.yaml"
    p.write_bytes(data)
    with contextlib.suppress(CalibrationError):  # anything else (SystemError, cv2.error) fails
        load_calibration(p)


# -- 5. reconstruct: output checked first, OS errors as messages ----------------------------------
def _no_work(monkeypatch) -> None:
    import scanner.reconstruct as rec

    def boom(*a, **k):
        raise AssertionError("reconstruction ran although the output cannot be written")

    monkeypatch.setattr(rec, "reconstruct_capture", boom)


def test_reconstruct_output_parent_is_a_file(tmp_path, monkeypatch, capsys) -> None:
    cap = _capture(tmp_path)
    (tmp_path / "afile").write_text("x")
    _no_work(monkeypatch)
    rc = main(["reconstruct", str(cap), "--out", str(tmp_path / "afile" / "c.ply")])
    err = capsys.readouterr().err
    assert rc == 14 and "[io_error]" in err and "afile" in err and "Traceback" not in err


@pytest.mark.skipif(os.geteuid() == 0, reason="root writes into read-only folders")
def test_reconstruct_output_folder_read_only(tmp_path, monkeypatch, capsys) -> None:
    cap = _capture(tmp_path)
    ro = tmp_path / "ro"
    ro.mkdir()
    ro.chmod(0o500)
    _no_work(monkeypatch)
    try:
        rc = main(["reconstruct", str(cap), "--out", str(ro / "c.ply")])
    finally:
        ro.chmod(0o700)
    assert rc == 14 and "[io_error]" in capsys.readouterr().err


def test_reconstruct_output_on_a_virtual_file_system(tmp_path, monkeypatch, capsys) -> None:
    cap = _capture(tmp_path)
    _no_work(monkeypatch)
    rc = main(["reconstruct", str(cap), "--out", "/proc/self/c.ply"])
    err = capsys.readouterr().err
    assert rc == 14 and "/proc/self" in err and "Traceback" not in err


def test_reconstruct_full_disk_is_a_message(tmp_path, monkeypatch, capsys) -> None:
    """ENOSPC while writing the PLY (after the work): a message and status 14, no traceback."""
    import errno

    import scanner.pointcloud as pc

    cap = _capture(tmp_path)

    def full(*a, **k):
        raise OSError(errno.ENOSPC, "No space left on device", str(tmp_path / "c.ply"))

    monkeypatch.setattr(pc, "write_ply", full)
    rc = main(["reconstruct", str(cap), "--out", str(tmp_path / "c.ply")])
    err = capsys.readouterr().err
    assert rc == 14 and "No space left on device" in err


def test_exit_statuses_are_documented() -> None:
    from daemon.publisher import BindError
    from scanner import errors

    doc = (ROOT / "docs" / "cli.md").read_text()
    from scanner.selftest.db import ResultsDBError

    classes = [getattr(errors, n) for n in errors.__all__] + [BindError, ResultsDBError]
    for cls in classes:
        assert f"| {cls.exit_status} |" in doc and f"`{cls.code}`" in doc, cls.__name__
    for status in (0, 2, 130):
        assert f"| {status} |" in doc


# -- 7. capture folders ------------------------------------------------------------------------------
@pytest.mark.parametrize("image", ["../../x.png", "/etc/passwd", "sub/000.png", "..", ".hidden.png"])
def test_capture_image_keys_confined(tmp_path, image) -> None:
    cap = _capture(tmp_path)
    cj = cap / "capture.json"
    h = json.loads(cj.read_text())
    h["sequence"]["frames"][0]["image"] = image
    cj.write_text(json.dumps(h))
    (tmp_path / "x.png").write_bytes((cap / "left" / "000.png").read_bytes())
    with pytest.raises(CaptureFormatError, match="plain file name"):
        read_capture(cap)


def test_missing_frame_is_reported_as_missing(tmp_path) -> None:
    cap = _capture(tmp_path)
    os.replace(cap / "left" / "003.png", cap / "left" / "old.png")
    with pytest.raises(CaptureFormatError) as ei:
        read_capture(cap)
    assert "003.png" in ei.value.message and "missing" in ei.value.message


def test_truncated_png_no_libpng_line(tmp_path) -> None:
    cap = _capture(tmp_path)
    p = cap / "right" / "002.png"
    p.write_bytes(p.read_bytes()[:60])
    code = f"from scanner.capture import read_capture; read_capture({str(cap)!r})"
    r = subprocess.run([sys.executable, "-c", code], cwd=ROOT, capture_output=True, text=True,
                       env=dict(os.environ, PYTHONPATH=str(ROOT)))
    assert "CaptureFormatError" in r.stderr and "002.png" in r.stderr and "truncated" in r.stderr
    assert "libpng error" not in r.stderr


def test_capture_folder_honours_umask(tmp_path) -> None:
    old = os.umask(0o022)
    try:
        cap = _capture(tmp_path)
    finally:
        os.umask(old)
    assert cap.stat().st_mode & 0o777 == 0o755
    assert (cap / "capture.json").stat().st_mode & 0o777 == 0o644


def test_stale_capture_temporaries_swept(tmp_path) -> None:
    """A writer killed mid-write (its pid gone) leaves a hidden folder; the next write removes it."""
    dead = subprocess.Popen([sys.executable, "-c", "pass"])
    dead.wait()
    stale = tmp_path / f".cap.{dead.pid}.abc123"
    (stale / "left").mkdir(parents=True)
    (stale / "left" / "000.png").write_bytes(b"x" * 1000)
    live = tmp_path / f".cap.{os.getpid()}.zzz"  # a writer still running: kept
    live.mkdir()
    _capture(tmp_path)
    assert not stale.exists() and live.exists()


@pytest.mark.slow
def test_scan_killed_mid_write_leaves_no_temporary(tmp_path) -> None:
    env = dict(os.environ, PYTHONPATH=str(ROOT))
    for _ in range(3):
        p = subprocess.Popen([sys.executable, "-m", "scanner.cli", "scan", "--device", "sim://?seed=1",
                              "--out", str(tmp_path / "s")], cwd=ROOT, env=env,
                             stdout=subprocess.DEVNULL, stderr=subprocess.PIPE, text=True)
        end = time.monotonic() + 120
        while time.monotonic() < end and not list(tmp_path.glob(".s.*")):
            time.sleep(0.01)
        p.send_signal(signal.SIGTERM)
        p.communicate(timeout=60)
        assert not list(tmp_path.glob(".s.*")), "temporary capture folder left after SIGTERM"
        shutil.rmtree(tmp_path / "s", ignore_errors=True)


# -- 7. fault URLs, key files ------------------------------------------------------------------------
def test_fault_range_error_says_range() -> None:
    from hil_sim.faults import FaultConfig

    cfg = FaultConfig()
    with pytest.raises(ParameterError) as ei:
        cfg.set("usb_drop", "2")
    assert "not a number" not in ei.value.message and "[0, 1]" in ei.value.message
    with pytest.raises(ParameterError, match="not a number"):
        cfg.set("usb_drop", "abc")


def test_junk_key_file_refused_and_not_counted(tmp_path, caplog) -> None:
    import zmq

    from daemon.auth import CurveServer, generate_keypair

    _srv_pub, srv_sec = generate_keypair(tmp_path / "srv", "server")
    allowed = tmp_path / "allowed"
    generate_keypair(tmp_path / "c", "good")
    allowed.mkdir()
    shutil.copy(tmp_path / "c" / "good.key", allowed / "good.key")
    (allowed / "junk.key").write_text("not a key at all\n")
    caplog.set_level("INFO", logger="scanner.daemon.auth")
    ctx = zmq.Context()
    cs = CurveServer(str(srv_sec), str(allowed))
    try:
        cs.start(ctx)
        assert cs.allowed == ["good"]
        text = "\n".join(r.getMessage() for r in caplog.records)
        assert "junk.key" in text and "1 allowed client key" in text
    finally:
        cs.stop()
        ctx.term()


# -- 2. bind failure as a process ------------------------------------------------------------------
@pytest.mark.slow
def test_daemon_bind_failure_exits_non_zero_with_endpoint(tmp_path) -> None:
    busy = socket.socket()
    busy.bind(("127.0.0.1", 0))
    busy.listen()
    ep = f"tcp://127.0.0.1:{busy.getsockname()[1]}"
    try:
        p = subprocess.run([sys.executable, "-m", "scanner.cli", "daemon", "--device", "sim://",
                            "--control", ep, "--stream", f"ipc://{tmp_path}/s"], cwd=ROOT,
                           capture_output=True, text=True, timeout=60,
                           env=dict(os.environ, PYTHONPATH=str(ROOT)))
    finally:
        busy.close()
    assert p.returncode == 15, p.stderr[-2000:]
    assert ep in p.stderr and "in use" in p.stderr.lower() and "Traceback" not in p.stderr
