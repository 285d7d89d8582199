"""Live fusion (scanner.fusion.live, ``scanner fuse --stream``): a real daemon on sim:// with the
head turning at every scan; lost scans and unusable clouds reported and skipped."""

from __future__ import annotations

import json

import numpy as np
import pytest

from scanner.fusion.live import LiveFusion, LiveReport, cloud_for_fusion, fuse_stream, yaw_sectors
from scanner.pointcloud import PointCloud
from scanner.stream import CloudMessage

pytestmark = pytest.mark.timeout(1800)


class _Recorder:
    """A LiveFusion stand-in that records what it is fed."""

    def __init__(self) -> None:
        self.names: list[str] = []
        self.registered = 0

    def add_cloud(self, name: str, cloud: PointCloud) -> LiveReport:
        self.names.append(name)
        self.registered += 1
        return LiveReport(len(self.names) - 1, name, True, "", self.registered, 0.5, [], 1.0)


def _msg(scan_id: int, session: str = "s1") -> CloudMessage:
    return CloudMessage({"scan_id": scan_id, "session": session}, PointCloud(np.zeros((5, 3))))


def test_lost_scans_are_reported_and_skipped() -> None:
    rec = _Recorder()
    lines: list[str] = []
    msgs = [_msg(1), _msg(2), {"type": "scan_failed", "message": "timeout"}, _msg(5), _msg(6, "s2"),
            _msg(7, "s2")]
    info = fuse_stream(msgs, rec, views=10, progress=lambda t, r: lines.append(t))  # type: ignore[arg-type]
    assert info["lost_scans"] == [3, 4]  # a new daemon session restarts the count: no gap there
    assert rec.names == ["scan 1", "scan 2", "scan 5", "scan 6", "scan 7"]
    assert any("lost scan(s) 3..4" in t for t in lines)
    assert any("scan_failed" in t for t in lines)


def test_stops_after_n_registered_views() -> None:
    rec = _Recorder()
    fuse_stream([_msg(k) for k in range(1, 10)], rec, views=3)  # type: ignore[arg-type]
    assert rec.names == ["scan 1", "scan 2", "scan 3"]


def test_unusable_cloud_is_skipped_not_raised() -> None:
    lf = LiveFusion()
    r = lf.add_cloud("scan 9", PointCloud(np.full((50, 3), np.nan)))
    assert not r.registered and "unusable cloud" in r.note and "scan 9" in r.note
    assert lf.registered == 0


def test_stream_pixel_field_split() -> None:
    c = PointCloud(np.ones((4, 3)), {"pixel": np.arange(8, dtype=np.uint16).reshape(4, 2)})
    f = cloud_for_fusion(c).fields
    assert f["pixel_0"].tolist() == [0, 2, 4, 6] and f["pixel_1"].tolist() == [1, 3, 5, 7]


def test_yaw_sectors() -> None:
    n = np.array([[0, 0, -1], [1, 0, 0], [-1, 0, 0], [0, 0, 1.0]])
    # facing the camera: yaw 0 (sector 6 of 12 from -180); +x: +90 (sector 9); -x: -90 (3); back: 180
    assert yaw_sectors(n, 30.0).tolist() == [6, 9, 3, 11]


@pytest.mark.slow
def test_live_fusion_from_a_daemon_on_sim_with_the_head_turning(tmp_path, capsys) -> None:
    import open3d as o3d

    from daemon.core import Daemon
    from hil_sim.session import pose_motion, posed_head, session_poses
    from scanner.cli import main
    from tests.daemon_fakes import ipc_config

    yaws = [-60, -30, 0, 30, 60]
    url = "sim://?scene=head&yaws=-60,-30,0,30,60&sway=5&pitch_jitter=3&seed=1"
    out = tmp_path / "live.ply"
    with Daemon(ipc_config(tmp_path, device=url, capture_timeout_s=120)) as d:
        rc = main(["fuse", "--stream", d.stream_endpoint, "--control", d.control_endpoint, "--scan",
                   "--views", "5", "--timeout", "600", "--out", str(out), "--json"])
    assert rc == 0
    lines = [json.loads(x) for x in capsys.readouterr().out.splitlines() if x.startswith("{")]
    final = lines[-1]
    progress = [x["progress"] for x in lines[:-1] if "index" in x.get("progress", {})]
    assert [p["registered"] for p in progress] == [True] * 5, progress
    assert progress[-1]["coverage"] > progress[0]["coverage"]
    assert final["registered"] == 5 and final["lost_scans"] == []
    side = json.loads((tmp_path / "live.ply.views.json").read_text())
    assert side["views"][0]["camera"] is not None
    # truth: the k-th scan shows pose k of the cycle (the URL's seed gives the session's draws)
    poses = session_poses(yaws, 5.0, 3.0, 1)
    M = [pose_motion(350.0, 1, p["yaw"], p["pitch"], p["shift"]) for p in poses]
    head = posed_head(350.0, 1, yaw=poses[0]["yaw"], pitch=poses[0]["pitch"], shift=poses[0]["shift"],
                      backdrop=0).primitives[0].vertices
    errs = []
    for k in range(1, 5):
        true = M[0] @ np.linalg.inv(M[k])  # view k's camera frame -> view 0's
        D = np.linalg.inv(np.asarray(side["views"][k]["pose"])) @ true
        dv = head @ D[:3, :3].T + D[:3, 3] - head
        errs.append(float(np.sqrt(np.mean(np.sum(dv * dv, axis=1)))))
    assert float(np.sqrt(np.mean(np.square(errs)))) <= 0.03, errs
    mesh = o3d.io.read_triangle_mesh(str(out))
    assert len(mesh.triangles) > 10000
    assert float(np.asarray(mesh.vertices)[:, 2].max()) < 600  # no backdrop (wall at 650 mm)


def test_views_register_from_the_pose_prior_and_a_foreign_view_is_skipped() -> None:
    """Consecutive views of a turning head register from the previous views' motion (no global
    registration); a view of another object fails the prior and the global registration, is
    reported and left out, and the next head view still registers (from the last pose); after
    ``refine`` the poses match the truth."""
    from hil_sim.scenes import make_plane
    from hil_sim.session import pose_motion, posed_head
    from tests.test_fusion import _cast_view

    yaws = [-20.0, 0.0, 20.0, 40.0]
    shifts = [(0, 0, 0), (1, -1, 1), (-1, 1, -1), (0, 1, 1)]
    clouds, motions = [], []
    for k, (y, s) in enumerate(zip(yaws, shifts)):
        clouds.append(_cast_view(posed_head(350.0, 3, resolution=512, yaw=y, pitch=0.5 * k, shift=s,
                                            backdrop=600), seed=k))
        motions.append(pose_motion(350.0, 3, y, 0.5 * k, s, resolution=512))
    plane = _cast_view(make_plane(400.0, tilt_x_deg=20, width_mm=150, height_mm=150), seed=9)
    lf = LiveFusion()
    reps = [lf.add_cloud(f"v{k}", c) for k, c in enumerate(clouds[:3])]
    foreign = lf.add_cloud("plane", plane)
    reps.append(lf.add_cloud("v3", clouds[3]))
    assert [r.registered for r in reps] == [True] * 4
    assert not foreign.registered and "does not register" in foreign.note
    assert lf.poses[3] is None and lf.registered == 4
    # view 1 from the no-motion prior (checked against the views' own noise), view 2 from the
    # constant velocity, v3 (after the foreign view) from either
    assert reps[1].pairs[0]["start"] == "previous pose"
    assert reps[2].pairs[0]["start"] == "constant velocity"
    assert reps[3].pairs[0]["start"] in ("constant velocity", "previous pose"), reps[3].pairs
    lf.refine()
    # the same poses as the offline pipeline on the four head views (a faceted 512-mesh and 0.6 mm
    # ray spacing: 0.09-0.28 mm from the truth either way; the accuracy is the bench's)
    from scanner.fusion import fuse, view_from_cloud

    batch = fuse([view_from_cloud(f"v{k}", c) for k, c in enumerate(clouds)])
    for k, idx in ((1, 1), (2, 2), (3, 4)):
        true = motions[0] @ np.linalg.inv(motions[k])  # view k -> view 0
        pts = clouds[k].points[::50].astype(np.float64)
        errs = []
        for P in (lf.poses[idx], np.array(batch.views[k]["pose"])):
            E = np.linalg.inv(P) @ true
            d = pts @ E[:3, :3].T + E[:3, 3] - pts
            errs.append(float(np.sqrt(np.mean(np.sum(d**2, 1)))))
        assert errs[0] < 0.35 and abs(errs[0] - errs[1]) < 0.01, errs  # mm


def test_a_mirror_side_first_pair_is_not_taken_from_the_prior() -> None:
    """Two views of a face turned -45 and +45 deg: from the no-motion prior the ICP slides one
    onto the other's mirror side and overlaps, but its residual is many times the views' own
    noise, so the prior's pair is refused; the global registration decides (a wrong pose from
    the prior would be accepted silently otherwise)."""
    from hil_sim.session import pose_motion, posed_head
    from scanner.fusion.register import prior_pair, self_residual
    from tests.test_fusion import _cast_view

    clouds, motions = [], []
    for k, y in enumerate((-45.0, 45.0)):
        clouds.append(_cast_view(posed_head(350.0, 3, resolution=512, yaw=y, backdrop=600), seed=k))
        motions.append(pose_motion(350.0, 3, y, 0.0, (0, 0, 0), resolution=512))
    lf = LiveFusion()
    lf.add_cloud("a", clouds[0])
    r = lf.add_cloud("b", clouds[1])
    assert r.pairs and r.pairs[0]["start"] != "previous pose", r.pairs
    if r.registered:  # globally: then it must be right
        E = np.linalg.inv(lf.poses[1]) @ (motions[0] @ np.linalg.inv(motions[1]))
        pts = clouds[1].points[::50].astype(np.float64)
        assert np.sqrt(np.mean(np.sum((pts @ E[:3, :3].T + E[:3, 3] - pts) ** 2, 1))) < 1.0
    # the prior's own result: overlapping, with a residual far above the views' noise
    p = lf.p.register
    assert lf.levels[0] is not None and lf.levels[1] is not None
    q = prior_pair(lf.levels[0], lf.levels[1], 0, 1, p, np.eye(4))
    noise = float(np.hypot(self_residual(lf.levels[0], p), self_residual(lf.levels[1], p)))
    assert not q.accepted or q.rmse_mm > p.residual_ratio * noise, (q.fitness, q.rmse_mm, noise)
