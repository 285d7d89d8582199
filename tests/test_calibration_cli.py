"""`scanner calibrate` / `scanner calibration check` and device storage, end to end.

Fast tests render a few small views; the one slow test is the issue's acceptance run
(25 views through sim://, figures against the true rig).
"""

from __future__ import annotations

import json

import numpy as np
import pytest

from calibration.capture import load_view_dir, save_view_dir
from calibration.storage import read_from_device, write_to_device
from hil_sim.board import random_poses
from hil_sim.rig import default_rig
from scanner.calib import load_calibration
from scanner.cli import main
from scanner.errors import CalibrationError


def _run(argv: list[str], capsys) -> tuple[int, dict]:
    rc = main(argv)
    out = capsys.readouterr().out.strip().splitlines()
    return rc, (json.loads(out[-1]) if out else {})


def test_no_board_found_writes_nothing(tmp_path, capsys):
    blank = np.full((800, 1280), 50, np.uint16)
    views = save_view_dir(tmp_path / "v", [(blank, blank)] * 9)
    out = tmp_path / "c.yaml"
    rc, doc = _run(["calibrate", "--from-dir", str(views), "--out", str(out), "--json"], capsys)
    assert rc == CalibrationError.exit_status and doc["ok"] is False
    assert doc["error"]["code"] == "no_board" and "board not found" in doc["error"]["message"]
    assert not out.exists() and not list(tmp_path.glob("*.png"))


def test_too_few_views_writes_nothing(tmp_path, capsys, board_scene):
    pairs = [board_scene.render(p, i) for i, p in enumerate(random_poses(board_scene, 3, seed=31))]
    views = save_view_dir(tmp_path / "v", pairs)
    out = tmp_path / "c.yaml"
    rc, doc = _run(["calibrate", "--from-dir", str(views), "--out", str(out), "--json"], capsys)
    assert rc == CalibrationError.exit_status
    assert doc["error"]["code"] == "too_few_views" and "3 usable" in doc["error"]["message"]
    assert not out.exists()


def test_degenerate_fronto_parallel_views_write_nothing(tmp_path, capsys, board_scene):
    poses = random_poses(board_scene, 9, seed=32, fronto_parallel=True)
    views = save_view_dir(tmp_path / "v", [board_scene.render(p, i) for i, p in enumerate(poses)])
    out = tmp_path / "c.yaml"
    rc, doc = _run(["calibrate", "--from-dir", str(views), "--out", str(out), "--json"], capsys)
    assert rc == CalibrationError.exit_status
    assert doc["error"]["code"] == "degenerate_poses", doc
    assert "fronto-parallel" in doc["error"]["message"] and not out.exists()


def test_wrong_image_size_writes_nothing(tmp_path, capsys):
    small = np.full((400, 640), 50, np.uint16)
    d = save_view_dir(tmp_path / "v", [(small, small)] * 2)
    idx = json.loads((d / "views.json").read_text())
    idx["image_width"], idx["image_height"] = 1280, 800  # the folder claims the camera size
    (d / "views.json").write_text(json.dumps(idx))
    out = tmp_path / "c.yaml"
    rc, doc = _run(["calibrate", "--from-dir", str(d), "--out", str(out), "--json"], capsys)
    assert rc == CalibrationError.exit_status and doc["error"]["code"] == "wrong_image_size"
    assert "640x400" in doc["error"]["message"] and "1280x800" in doc["error"]["message"]
    assert not out.exists()


def test_view_folder_round_trip_and_missing_partner(tmp_path):
    a = np.arange(800 * 1280, dtype=np.uint16).reshape(800, 1280) % 1024
    d = save_view_dir(tmp_path / "v", [(a, a[::-1].copy())])
    pairs, _board, size = load_view_dir(d)
    assert size == (1280, 800) and np.array_equal(pairs[0][1], a) and np.array_equal(pairs[0][2], a[::-1])
    (d / "views.json").unlink()
    (d / "right" / "000.png").unlink()
    with pytest.raises(CalibrationError, match="without a partner"):
        load_view_dir(d)


def test_device_storage_round_trip_and_corrupt_eeprom_is_refused():
    import scanner

    with scanner.open("sim://?scene=plane") as dev:
        calib = dev.calibration
        moved = calib.with_metadata(note="recalibrated")
        back = write_to_device(dev, moved)
        assert back.metadata["note"] == "recalibrated"
        assert read_from_device(dev).calibration_id == calib.calibration_id
        # flip one payload byte of the stored blob: the CRC catches it
        dev.sim.board.eeprom[40] ^= 0x5A
        with pytest.raises(CalibrationError, match="CRC"):
            read_from_device(dev)
    with scanner.open("sim://?scene=plane&faults=eeprom_corrupt") as dev:
        with pytest.raises(CalibrationError, match="refuse"):
            _ = dev.calibration
        with pytest.raises(CalibrationError):
            dev.scan()


@pytest.mark.slow
def test_calibrate_25_views_through_sim_meets_the_acceptance(tmp_path, capsys):
    """Issue 4 acceptance: 25 views, default noise, through sim:// (pyserial + pyusb paths)."""
    truth = tmp_path / "true.yaml"
    from scanner.calib import save_calibration

    save_calibration(default_rig(), truth)
    out = tmp_path / "calib.yaml"
    rc, doc = _run(
        [
            "calibrate",
            "--device",
            "sim://?scene=charuco&seed=1",
            "--views",
            "25",
            "--out",
            str(out),
            "--truth",
            str(truth),
            "--save-dir",
            str(tmp_path / "views"),
            "--write-device",
            "--json",
        ],
        capsys,
    )
    assert rc == 0, doc
    t = doc["truth"]
    assert doc["rms_px"] <= 0.15
    assert t["focal_rel_error_max"] <= 1e-3
    assert t["baseline_rel_error"] <= 5e-4
    # lens model against the truth on a dense grid over the whole image, borders included:
    # within 0.1 px everywhere, both as the distortion part alone and as the whole stereo model
    # up to a rotation of the rig
    assert max(t["distortion_diff_max_left_px"], t["distortion_diff_max_right_px"]) <= 0.1
    assert max(t["rig_diff_max_left_px"], t["rig_diff_max_right_px"]) <= 0.1
    assert doc["coverage"]["corners_complete"] is True
    assert doc["views_used"] >= 20 and doc["written_to_device"] is True
    calib = load_calibration(out)
    assert calib.calibration_id == doc["calibration_id"]
    assert (tmp_path / "calib.report.png").stat().st_size > 50_000
    # a head scan reconstructed with the recovered calibration meets the core accuracy bar
    from hil_sim.evaluate import evaluate
    from hil_sim.render import simulate_capture
    from scanner.reconstruct import Reconstructor

    sim = simulate_capture("head", 350.0, seed=1)
    cap = sim.capture
    rec = Reconstructor(calib, cap.sequence, bit_depth=cap.bit_depth).reconstruct(cap.left, cap.right)
    acc = evaluate(rec, sim.ground_truth)
    assert acc.rms_mm <= 0.1 and acc.completeness_pct > 90
    # the offline path over the saved views gives the same calibration
    out2 = tmp_path / "calib2.yaml"
    rc, doc2 = _run(
        ["calibrate", "--from-dir", str(tmp_path / "views"), "--out", str(out2), "--json"], capsys
    )
    assert rc == 0 and abs(doc2["rms_px"] - doc["rms_px"]) < 0.02
    assert abs(doc2["baseline_mm"] - doc["baseline_mm"]) < 0.02


def test_calibration_check_passes_and_catches_drift(tmp_path, capsys):
    from dataclasses import replace

    from scanner.calib import save_calibration

    url = "sim://?scene=charuco&seed=5"
    rc, doc = _run(["calibration", "check", "--device", url, "--json"], capsys)
    assert rc == 0 and doc["ok"] is True, doc
    assert {c["name"] for c in doc["checks"]} == {"epipolar_rms", "scale_error"}
    rig = default_rig()
    drifted = tmp_path / "drifted.yaml"
    save_calibration(replace(rig, T=rig.T * 1.005), drifted)  # baseline off by 0.5%
    rc, doc = _run(["calibration", "check", "--device", url, "--calibration", str(drifted), "--json"], capsys)
    assert rc == CalibrationError.exit_status and doc["ok"] is False
    bad = [c for c in doc["checks"] if not c["pass"]]
    assert [c["name"] for c in bad] == ["scale_error"] and "baseline" in bad[0]["reason"]


def test_sphere_scan_check_catches_a_scaled_baseline(tmp_path, capsys):
    from dataclasses import replace

    from scanner.calib import save_calibration

    url = "sim://?scene=sphere&distance=400"
    rc, doc = _run(["calibration", "check", "--device", url, "--artefact", "sphere", "--json"], capsys)
    assert rc == 0 and doc["ok"], doc
    size = next(c for c in doc["checks"] if c["name"] == "sphere_size_error")
    assert abs(size["value"]) < 0.1
    rig = default_rig()
    drifted = tmp_path / "drifted.yaml"
    save_calibration(replace(rig, T=rig.T * 1.01), drifted)
    rc, doc = _run(["calibration", "check", "--device", url, "--artefact", "sphere", "--calibration",
                    str(drifted), "--json"], capsys)
    assert rc == CalibrationError.exit_status
    size = next(c for c in doc["checks"] if c["name"] == "sphere_size_error")
    assert not size["pass"] and 0.2 < size["value"] < 0.6  # 1% of 40 mm
