"""End to end through sim:// with the real renderer and reconstruction (slow)."""

from __future__ import annotations

import json

import pytest

import scanner
from hil_sim.evaluate import evaluate
from scanner.cli import main
from scanner.pointcloud import read_ply

pytestmark = [pytest.mark.slow, pytest.mark.timeout(900)]

URL = "sim://?scene=head&distance=350&seed=1"


def test_lossy_scan_has_clean_accuracy_and_reports_recoveries(tmp_path, capsys) -> None:
    with scanner.open(URL) as s:
        clean = s.scan()
        truth = s.sim.ground_truth()
    acc_clean = evaluate(clean.reconstruction, truth)
    out = tmp_path / "scan"
    lossy = URL + "&faults=serial_corrupt:0.01,usb_drop:0.05"
    rc = main(["scan", "--device", lossy, "--out", str(out), "--json"])
    assert rc == 0
    summary = json.loads(capsys.readouterr().out.strip().splitlines()[-1])
    c = summary["counters"]
    assert c["serial_retries"] > 0 and c["rescans"] >= 1 and c["usb_frames_lost"] >= 1
    assert summary["device_sequence_ms"] <= 200 and len(summary["device_timestamps_us"]) == 18
    cloud = read_ply(out / "cloud.ply")
    assert len(cloud) == summary["points"]
    with scanner.open(URL) as s:  # same scene and rig: the renderer's ground truth applies
        truth2 = s.sim.ground_truth()
    from scanner.capture import read_capture
    from scanner.reconstruct import reconstruct_capture

    acc_lossy = evaluate(reconstruct_capture(read_capture(out)), truth2)
    # same accuracy as the clean scan (both well inside the core pipeline's 0.08 mm bar)
    assert acc_clean.rms_mm <= 0.08 and acc_lossy.rms_mm <= 0.08
    assert abs(acc_lossy.rms_mm - acc_clean.rms_mm) <= 0.01
    assert abs(acc_lossy.completeness_pct - acc_clean.completeness_pct) <= 0.5
