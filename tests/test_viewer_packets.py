"""What the viewer sends the page (scanner.viewer.packets) and how often it sends decode maps
(scanner.viewer.bridge), without a browser or a daemon."""

from __future__ import annotations

import json
import struct
import threading
import time

import numpy as np
import pytest

from scanner.pointcloud import PointCloud
from scanner.stream import CloudMessage, PreviewMessage
from scanner.viewer.bridge import Bridge
from scanner.viewer.packets import (
    HIST_BINS,
    MAP_UNDEFINED,
    MAX_VIEW_POINTS,
    POINT_STEP_MM,
    camera_codes,
    cloud_packet,
    maps_packet,
    preview_packet,
    quantise_map,
)


def unpack(packet: bytes) -> tuple[dict, dict[str, np.ndarray]]:
    """The page's parsePacket in Python (layout: scanner/viewer/packets.py)."""
    (n,) = struct.unpack_from("<I", packet)
    head = json.loads(packet[4:4 + n])
    base = 4 + n + (-(4 + n)) % 4
    arrays = {}
    for a in head["arrays"]:
        dt = np.dtype(a["dtype"])
        flat = np.frombuffer(packet, dt, a["nbytes"] // dt.itemsize, base + a["offset"])
        arrays[a["name"]] = flat.reshape(a["shape"])
    return head, arrays


def test_camera_codes_keep_the_raw_classes_and_histogram() -> None:
    rng = np.random.default_rng(3)
    raw = rng.integers(0, 1024, (40, 64)).astype(np.uint16)
    raw[0, :4] = [1023, 20, 21, 0]  # saturated; at 2 % of full scale (20.46); just above; zero
    codes, st = camera_codes(raw, 10)
    assert codes.dtype == np.uint8 and codes.shape == raw.shape
    assert list(codes[0, :4]) == [255, 0, 5, 0]
    # the classes are exact: code 255 <=> full scale, code 0 <=> at or below 2 %
    np.testing.assert_array_equal(codes == 255, raw >= 1023)
    np.testing.assert_array_equal(codes == 0, raw <= 0.02 * 1023)
    mid = (codes > 0) & (codes < 255)
    # the grey level, rounded, kept off the two class codes
    np.testing.assert_array_equal(codes[mid], np.clip(np.floor(raw[mid] * 255.0 / 1023 + 0.5), 1, 254))
    assert st["histogram"] == np.histogram(raw, HIST_BINS, (0, 1024))[0].tolist()
    assert st["saturated"] == pytest.approx(np.mean(raw >= 1023))
    assert st["under_exposed"] == pytest.approx(np.mean(raw <= 20.46))


@pytest.mark.parametrize("bit_depth", [8, 10, 12, 16])
def test_camera_codes_tables_give_the_arithmetics_codes_and_counts(bit_depth: int) -> None:
    """uint16 images go through look-up tables; other dtypes through the arithmetic: the same
    codes, histogram and shares, values above full scale included."""
    rng = np.random.default_rng(bit_depth)
    raw = rng.integers(0, min(1 << 16, 2 << bit_depth), (50, 70)).astype(np.uint16)
    raw[0, :2] = [(1 << bit_depth) - 1, 0]  # full scale, zero
    codes, st = camera_codes(raw, bit_depth)
    codes_i32, st_i32 = camera_codes(raw.astype(np.int32), bit_depth)  # the arithmetic path
    np.testing.assert_array_equal(codes, codes_i32)
    assert st == st_i32 and sum(st["histogram"]) == raw.size
    assert st["saturated"] == np.mean(raw >= (1 << bit_depth) - 1) > 0


def test_preview_packet_carries_codes_and_calibration_previews_stay_raw() -> None:
    raw = np.full((20, 32), 512, np.uint16)
    msg = PreviewMessage({"scan_id": 7, "bit_depth": 10, "stride": 4, "images": []},
                         {"left": raw, "right": raw, "phase": np.zeros((20, 32), np.float32)})
    head, arrays = unpack(preview_packet(msg))
    assert head["type"] == "preview" and head["scan_id"] == 7 and head["raw"] is False
    assert set(arrays) == {"left", "right"} and arrays["left"].dtype == np.uint8  # maps go separately
    assert arrays["left"][0, 0] == round(512 * 255 / 1023)
    assert head["camera_stats"]["left"]["histogram"][64] == raw.size
    cal = PreviewMessage({"calibration": True, "bit_depth": 10, "images": []}, {"left": raw, "right": raw})
    head, arrays = unpack(preview_packet(cal))
    assert head["raw"] is True and arrays["left"].dtype == np.uint16 and arrays["left"][0, 0] == 512


def test_maps_are_quantised_over_their_range_with_nan_kept() -> None:
    q = quantise_map(np.array([[0.0, 5.0, 10.0, np.nan, -3.0, 99.0]], np.float32), 0.0, 10.0)
    assert q.tolist() == [[0, 127, 254, MAP_UNDEFINED, 0, 254]]
    phase = np.linspace(0, 20, 32 * 20, dtype=np.float32).reshape(20, 32)
    phase[0, 0] = np.nan
    msg = PreviewMessage({"scan_id": 3, "images": []},
                         {"left": np.zeros((20, 32), np.uint16), "phase": phase,
                          "wrapped": np.mod(phase, 2 * np.pi).astype(np.float32),
                          "flags": np.ones((20, 32), np.uint8)})
    head, arrays = unpack(maps_packet(msg))
    assert head["type"] == "maps" and set(arrays) == {"phase", "wrapped", "flags"}
    lo, hi = head["ranges"]["phase"]
    assert lo == pytest.approx(np.nanpercentile(phase, 1), abs=0.05)
    assert hi == pytest.approx(np.nanpercentile(phase, 99), abs=0.05)
    assert head["ranges"]["wrapped"] == [0.0, pytest.approx(2 * np.pi)]
    assert arrays["phase"][0, 0] == MAP_UNDEFINED and arrays["flags"].tolist() == msg.images["flags"].tolist()
    # decoded back to the map's units: within half a colour step of the value
    k = arrays["phase"].astype(float)
    back = lo + k / 254 * (hi - lo)
    inside = np.isfinite(phase) & (phase >= lo) & (phase <= hi)
    assert np.abs(back[inside] - phase[inside]).max() <= 0.5 * (hi - lo) / 254 + 1e-4


def test_cloud_packet_decimates_and_quantises() -> None:
    n = 3 * MAX_VIEW_POINTS + 5
    rng = np.random.default_rng(1)
    pts = rng.uniform(-300, 300, (n, 3)).astype(np.float32)
    pts[:, 2] += 500
    pts[0] = (np.nan, 0, 400)  # left out
    pts[4] = (0, 0, 2100)  # beyond +-2047 mm: left out
    conf = rng.uniform(0, 1, n).astype(np.float32)
    msg = CloudMessage({"scan_id": 9, "fields": []}, PointCloud(pts, {"confidence": conf}))
    head, a = unpack(cloud_packet(msg))
    step = head["decimation"]
    assert step == 4 and head["points_total"] == n and head["points_shown"] <= MAX_VIEW_POINTS
    kept = pts[::step]
    ok = np.isfinite(kept).all(1) & (np.abs(kept) <= 2047).all(1)
    assert head["points_shown"] == ok.sum() == len(a["points"]) == ok.size - 2
    np.testing.assert_allclose(a["points"] * POINT_STEP_MM, kept[ok], atol=POINT_STEP_MM / 2 + 1e-4)
    assert a["confidence"].dtype == np.uint8
    np.testing.assert_allclose(a["confidence"] / 255, conf[::step][ok], atol=0.5 / 255 + 1e-6)


def test_bridge_sends_maps_at_most_every_period_newest_only() -> None:
    sent: list[tuple[str, bytes]] = []
    b = Bridge("ipc://unused", None, lambda kind, payload: sent.append((kind, payload)), maps_period_s=0.3)

    def preview(scan_id: int) -> PreviewMessage:
        return PreviewMessage({"scan_id": scan_id, "bit_depth": 10, "images": []},
                              {"left": np.zeros((4, 6), np.uint16), "right": np.zeros((4, 6), np.uint16),
                               "phase": np.full((4, 6), float(scan_id), np.float32)})

    class _Quiet:
        def poll(self, ms: int) -> bool:
            time.sleep(ms / 1000)
            return False

    for i in (1, 2, 3):
        b._forward("preview", preview(i))
    kinds = [k for k, _ in sent]
    assert kinds == ["preview", "maps", "preview", "preview"]  # scan 1's maps at once, 2 and 3 wait
    assert unpack(sent[1][1])[0]["scan_id"] == 1
    t = threading.Thread(target=b._pump, args=(_Quiet(), []))
    t.start()
    time.sleep(0.6)
    b._stop.set()
    t.join()
    maps = [unpack(p)[0]["scan_id"] for k, p in sent if k == "maps"]
    assert maps == [1, 3]  # the newest waiting maps, once their period had passed; scan 2's never
