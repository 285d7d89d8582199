"""Frame previews (daemon.frame_preview): several camera frames per scan, only while subscribed."""

from __future__ import annotations

import time

from daemon.frame_preview import MAX_PER_SCAN, frame_indices
from scanner.client import ScannerClient
from scanner.stream import CloudMessage, PreviewMessage


def test_frame_indices() -> None:
    assert frame_indices(18, 0, 6) == [6, 12]
    assert frame_indices(18, 3, 6) == [9, 15]
    assert frame_indices(18, 15, 6) == [3, 9]  # wraps, the chosen frame itself excluded
    assert frame_indices(18, 99, 6) == [5, 11]  # chosen past the end: the last frame, like the scan preview
    assert frame_indices(18, 0, 0) == [] and frame_indices(1, 0, 1) == []
    assert frame_indices(18, 0, 1) == list(range(1, 1 + MAX_PER_SCAN))  # bounded per scan


def _previews(d, n_scans: int) -> list[PreviewMessage]:
    got: list[PreviewMessage] = []
    with ScannerClient(d.control_endpoint, d.stream_endpoint, timeout_s=10) as c:
        it = c.subscribe(preview=True, timeout_s=10)
        c.request("scan", {"count": n_scans})
        clouds = 0
        for msg in it:
            if isinstance(msg, PreviewMessage):
                got.append(msg)
            elif isinstance(msg, CloudMessage):
                clouds += 1
            scan_previews = sum(1 for m in got if not m.header.get("frame_preview"))
            if clouds >= n_scans and scan_previews >= n_scans:
                break
        it.close()
    return got


def test_frame_previews_of_each_scan(make_daemon) -> None:
    from tests.daemon_fakes import FakeDevice

    # a deep queue: this test wants every message (each subscriber's queue holds sndhwm messages
    # of all its topics, so at the default 4 a slow reader loses some under load)
    d = make_daemon(FakeDevice(size=(64, 48), fps=240.0), sndhwm=256)
    assert d.params["preview_every"] == 6
    got = _previews(d, 2)
    time.sleep(0.3)  # the paced frame previews of the last scan
    frames = [m for m in got if m.header.get("frame_preview")]
    scans = [m for m in got if not m.header.get("frame_preview")]
    assert [m.header["frame_index"] for m in scans] == [0, 0]
    # frame previews: camera images only, of frames 6 and 12 of the 18, for each scan id
    assert frames, "no frame previews"
    for m in frames:
        assert set(m.images) == {"left", "right"} and m.header["frame_index"] in (6, 12)
        assert m.images["left"].shape == (48, 64)
    ids = {m.header["scan_id"] for m in scans}
    assert {m.header["scan_id"] for m in frames} <= ids


def test_no_frame_previews_when_off_or_unsubscribed(make_daemon) -> None:
    from tests.daemon_fakes import FakeDevice

    d = make_daemon(FakeDevice(size=(64, 48), fps=240.0), sndhwm=256)
    with ScannerClient(d.control_endpoint) as c:
        for _ in range(2):
            c.scan()  # nobody subscribes to preview
    time.sleep(0.3)
    assert d.frame_previews.published == 0
    with ScannerClient(d.control_endpoint) as c:
        c.set_params(preview_every=0)
    got = _previews(d, 2)
    time.sleep(0.3)
    assert [m for m in got if m.header.get("frame_preview")] == [] and d.frame_previews.published == 0


def test_scan_preview_depth_is_the_kept_points_z_subsampled() -> None:
    import types

    import numpy as np

    from daemon.preview import preview_images

    h, w = 8, 640  # 640 px across: stride 2
    frames = np.zeros((3, h, w), np.uint16)
    cap = types.SimpleNamespace(left=frames, right=frames, bit_depth=10)
    pm = np.random.default_rng(0).uniform(300, 500, (h, w, 3)).astype(np.float32)
    kept = np.ones((h, w), bool)
    kept[0, 0] = kept[2, 4] = False
    before = pm.copy()
    rec = types.SimpleNamespace(left_decode=None, point_map=pm, masks={"kept": kept})
    images, meta = preview_images(cap, rec, 0)  # type: ignore[arg-type]
    assert meta["stride"] == 2 and images["depth"].shape == (4, 320) and images["depth"].dtype == np.float32
    want = pm[::2, ::2, 2].copy()
    want[~kept[::2, ::2]] = np.nan
    np.testing.assert_array_equal(images["depth"], want)
    assert np.isnan(images["depth"][0, 0]) and np.isnan(images["depth"][1, 2])
    np.testing.assert_array_equal(pm, before)  # the reconstruction's point map is not written


def test_scan_preview_wrapped_phase_is_the_phase_mod_2_pi() -> None:
    import types

    import numpy as np

    from daemon.preview import preview_images

    h, w = 6, 320
    frames = np.zeros((2, h, w), np.uint16)
    cap = types.SimpleNamespace(left=frames, right=frames, bit_depth=10)
    phase = np.random.default_rng(1).uniform(-20, 400, (h, w)).astype(np.float32)
    phase[0, :4] = [np.nan, 0.0, 2 * np.pi, -1e-6]
    dec = types.SimpleNamespace(phase=phase, modulation=np.ones((h, w), np.float32),
                                flags=np.zeros((h, w), np.uint8))
    images, _ = preview_images(cap, types.SimpleNamespace(left_decode=dec), 0)  # type: ignore[arg-type]
    got = images["wrapped"]
    assert got.dtype == np.float32 and np.isnan(got[0, 0]) and np.isfinite(got.reshape(-1)[1:]).all()
    assert np.nanmin(got) >= 0 and np.nanmax(got) <= np.float32(2 * np.pi)
    want = np.mod(phase.astype(np.float64), 2 * np.pi)
    # within float32 rounding of the phase (|phase| <= 400 rad: ulp 3e-5), or at the 0 / 2 pi seam
    err = np.abs(got.astype(np.float64) - want).reshape(-1)[1:]
    assert (np.minimum(err, 2 * np.pi - err) <= 1e-4).all()
    np.testing.assert_array_equal(images["phase"], phase)  # the phase itself as it came


def test_view_clouds_are_the_scans_cloud_decimated_only_while_subscribed(make_daemon, monkeypatch) -> None:
    import numpy as np

    import daemon.processing
    from daemon.preview import VIEW_MAX_POINTS
    from tests.daemon_fakes import FakeDevice
    from tests.viewer_helpers import dome_processor

    made: list[int] = []  # view clouds the daemon encoded
    real_encode_view = daemon.processing.encode_view
    monkeypatch.setattr(daemon.processing, "encode_view",
                        lambda *a, **k: made.append(1) or real_encode_view(*a, **k))
    n = 2 * VIEW_MAX_POINTS + 7  # every 3rd point
    d = make_daemon(FakeDevice(size=(64, 48), fps=240.0), processor=dome_processor(n), sndhwm=256)
    clouds: dict[int, CloudMessage] = {}
    views: dict[int, CloudMessage] = {}
    with ScannerClient(d.control_endpoint, d.stream_endpoint, timeout_s=10) as c:
        # two subscribers: one to the full clouds, one to the view clouds only
        full = c.subscribe(timeout_s=10)
        with ScannerClient(d.control_endpoint, d.stream_endpoint, timeout_s=10) as c2:
            view = c2.subscribe(clouds=False, view=True, timeout_s=10)
            c.request("scan", {"count": 2})
            for msg in full:
                clouds[msg.scan_id] = msg
                if len(clouds) == 2:
                    break
            for msg in view:
                views[msg.scan_id] = msg
                if len(views) == 2:
                    break
            view.close()
        full.close()
    assert set(views) == set(clouds)
    for sid, v in views.items():
        cl = clouds[sid]
        assert v.header["points_total"] == n == len(cl.cloud) and v.header["decimation"] == 3
        assert len(v.cloud) == len(cl.cloud.points[::3]) <= VIEW_MAX_POINTS
        np.testing.assert_array_equal(v.cloud.points, cl.cloud.points[::3])
        np.testing.assert_array_equal(v.cloud.fields["confidence"], cl.cloud.fields["confidence"][::3])
        assert v.header["published_us"] == cl.header["published_us"]  # the scan's own header keys
    assert len(made) >= 2
    # nobody subscribes to view now (once the daemon has seen the unsubscription): the daemon
    # makes none, and a full-cloud subscriber gets no view
    deadline = time.monotonic() + 10
    while d.publisher.wants(b"view") and time.monotonic() < deadline:
        time.sleep(0.05)
    assert not d.publisher.wants(b"view")
    before = len(made)
    with ScannerClient(d.control_endpoint, d.stream_endpoint, timeout_s=10) as c:
        it = c.subscribe(events=False, timeout_s=1.0)
        c.request("scan", {"count": 1})
        kinds = {type(m).__name__ + str(m.header.get("decimation")) for m in it}
    assert kinds == {"CloudMessageNone"} and len(made) == before
