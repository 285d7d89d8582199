"""`scanner devices` and `scanner scan` (capture path; reconstruction is the decode branch's)."""

from __future__ import annotations

import json

from hil_sim.stripes import open_test_sim
from scanner.capture import read_capture
from scanner.cli import main
from scanner.commands.devices import list_devices, udev_rules_installed
from scanner.commands.scan import scan_to_folder


def test_devices_json_lists_sim_and_warns_about_udev(capsys, tmp_path) -> None:
    assert main(["devices", "--json"]) == 0
    d = json.loads(capsys.readouterr().out)
    assert d["ok"] and any(u["backend"] == "sim" for u in d["units"])
    if d["udev_rules"] is None:
        assert any("udev rules" in w for w in d["warnings"])
    (tmp_path / "60-sl-scanner.rules").write_text("# test\n")
    assert udev_rules_installed((str(tmp_path),)) == str(tmp_path / "60-sl-scanner.rules")
    assert "units" in list_devices(include_sim=False)


def test_scan_to_folder_writes_a_readable_capture_with_recovery_counters(tmp_path) -> None:
    out = tmp_path / "cap"
    with open_test_sim("faults=usb_drop:0.1&seed=2") as s:
        summary = scan_to_folder(s, out, reconstruct=False)
    cap = read_capture(out)
    assert cap.left.shape[0] == summary["frames"] == 18
    assert summary["counters"]["rescans"] >= 1
    assert cap.metadata["recovered"]["rescans"] == summary["counters"]["rescans"]
    assert len(cap.metadata["device_timestamps_us"]) == 18 == len(cap.metadata["device_timestamps_right_us"])
    assert summary["device_sequence_ms"] <= 200
    json.dumps(summary)  # the --json output is serialisable
