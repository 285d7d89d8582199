"""Fusion and measurement: synthetic views ray-cast from the simulated head (fast), the CLI's
bad-input handling, measurements on analytic shapes, the simulated session's truth."""

from __future__ import annotations

import json
import math
from pathlib import Path

import numpy as np
import pytest

from hil_sim.scenes import make_head
from hil_sim.session import landmarks, pose_motion, posed_head
from scanner.cli import main
from scanner.fusion import FuseParams, FusionError, fuse, view_from_cloud
from scanner.fusion.measure import Surface, angle, area, distance, geodesic, volume_between
from scanner.pointcloud import PointCloud, write_ply


def _cast_view(scene, noise_mm: float = 0.03, seed: int = 0, step_deg: float = 0.09) -> PointCloud:
    """Points the left camera (origin) sees of ``scene``: a ray grid, mm noise along the ray."""
    a = np.radians(np.arange(-22, 22, step_deg))
    b = np.radians(np.arange(-15, 15, step_deg))
    A, B = np.meshgrid(a, b)
    d = np.stack([np.tan(A), np.tan(B), np.ones_like(A)], -1).reshape(-1, 3)
    d /= np.linalg.norm(d, axis=1, keepdims=True)
    h = scene.cast(np.zeros(3), d)
    ok = h.hit
    t = h.t[ok] + np.random.default_rng(seed).normal(0, noise_mm, ok.sum())
    return PointCloud((d[ok] * t[:, None]).astype(np.float32), {"confidence": np.ones(ok.sum(), np.float32)})


@pytest.fixture(scope="module")
def head_views():
    yaws = [-25.0, 0.0, 25.0]
    shifts = [(0, 0, 0), (2, -1, 1), (-1, 2, -2)]
    clouds, motions = [], []
    for k, (y, s) in enumerate(zip(yaws, shifts)):
        sc = posed_head(350.0, 3, resolution=512, yaw=y, pitch=1.0 * k, shift=s, backdrop=600)
        clouds.append(_cast_view(sc, seed=k))
        motions.append(pose_motion(350.0, 3, y, 1.0 * k, s, resolution=512))
    return clouds, motions


def test_three_views_register_and_mesh_without_backdrop(head_views):
    clouds, motions = head_views
    views = [view_from_cloud(f"v{k}", c) for k, c in enumerate(clouds)]
    res = fuse(views, FuseParams())
    assert all(v["registered"] for v in res.views)
    for k in (1, 2):
        true = motions[0] @ np.linalg.inv(motions[k])  # view k -> view 0
        E = np.linalg.inv(np.array(res.views[k]["pose"])) @ true
        pts = clouds[k].points[::50].astype(np.float64)
        err = pts @ E[:3, :3].T + E[:3, 3] - pts
        # a faceted 512-mesh and 0.6 mm ray spacing: a registration check, the accuracy is the bench's
        assert np.sqrt(np.mean(np.sum(err**2, 1))) < 0.25  # mm
    # the backdrop (600 mm) is neither fused in nor meshed; the subject was found in each view
    mv = np.asarray(res.mesh.vertices)
    assert mv[:, 2].max() < 570
    for v in views:
        assert v.info["segmentation"]["background_clusters"] >= 1
    # mesh close to the truth surface
    import open3d as o3d

    truth = posed_head(350.0, 3, resolution=512, yaw=-25.0, pitch=0.0, shift=(0, 0, 0),
                       backdrop=0).primitives[0]
    sc = o3d.t.geometry.RaycastingScene()
    sc.add_triangles(o3d.core.Tensor(truth.vertices.astype(np.float32)),
                     o3d.core.Tensor(truth.triangles.astype(np.uint32)))
    d = sc.compute_distance(o3d.core.Tensor(mv.astype(np.float32))).numpy()
    assert np.sqrt(np.mean(d**2)) < 0.1
    assert np.mean(d > 1.0) < 0.01


def test_a_view_of_another_object_is_left_out_or_refused(head_views, tmp_path):
    from hil_sim.scenes import make_plane

    clouds, _ = head_views
    write_ply(tmp_path / "a.ply", clouds[1])
    write_ply(tmp_path / "b.ply", _cast_view(make_plane(400.0, tilt_x_deg=20, width_mm=150, height_mm=150)))
    out = tmp_path / "m.ply"
    rc = main(["fuse", str(tmp_path / "a.ply"), str(tmp_path / "b.ply"), "--out", str(out)])
    assert rc != 0 and not out.exists()


@pytest.mark.parametrize("content", [b"", b"ply\nformat ascii 1.0\nend_header\n", b"not a ply at all"])
def test_corrupt_or_empty_cloud_names_the_input_and_writes_nothing(tmp_path, capsys, content):
    bad = tmp_path / "broken.ply"
    bad.write_bytes(content)
    out = tmp_path / "m.ply"
    rc = main(["fuse", str(bad), str(bad), "--out", str(out)])
    assert rc != 0 and not out.exists()
    assert "broken.ply" in capsys.readouterr().err


def test_empty_point_cloud_is_refused(tmp_path, capsys):
    write_ply(tmp_path / "e.ply", PointCloud(np.zeros((0, 3), np.float32)))
    rc = main(["fuse", str(tmp_path / "e.ply"), "--out", str(tmp_path / "m.ply")])
    assert rc != 0 and "e.ply" in capsys.readouterr().err
    assert not (tmp_path / "m.ply").exists()


@pytest.fixture(scope="module")
def sphere():
    import open3d as o3d

    m = o3d.geometry.TriangleMesh.create_sphere(radius=50.0, resolution=200)
    m.compute_vertex_normals()
    return Surface(m, "sphere")


def test_distance_axis_angle(sphere):
    a, b = sphere.snap([[0, 0, 53], [52, 0, 0]])
    assert distance(a, b) == pytest.approx(50 * math.sqrt(2), rel=1e-3)
    assert distance(a, b, np.array([0, 0, 1.0])) == pytest.approx(50, rel=1e-3)
    assert angle(a, np.zeros(3), b) == pytest.approx(90, abs=0.05)


def test_geodesic_on_a_sphere_is_the_great_circle(sphere):
    g, path = geodesic(sphere, np.array([0, 0, 50.0]), np.array([50.0, 0, 0]))
    assert g == pytest.approx(50 * math.pi / 2, rel=0.003)
    assert np.allclose(np.linalg.norm(path, axis=1), 50, atol=0.05)


def test_area_of_a_spherical_cap(sphere):
    theta = math.radians(30)  # cap of half-angle 30 deg about +z, polygon of 64 rim points
    phi = np.linspace(0, 2 * math.pi, 64, endpoint=False)
    rim = 50 * np.stack([math.sin(theta) * np.cos(phi), math.sin(theta) * np.sin(phi),
                         np.full(64, math.cos(theta))], 1)
    cap = 2 * math.pi * 50**2 * (1 - math.cos(theta))
    poly_area = cap * (64 * math.sin(2 * math.pi / 64) / (2 * math.pi))  # inscribed polygon's share
    assert area(sphere, rim) == pytest.approx(poly_area, rel=0.01)


def test_bad_polygons_and_off_mesh_points_are_errors(sphere):
    from scanner.errors import ParameterError

    with pytest.raises(ParameterError, match="at least 3"):
        area(sphere, [[0, 0, 50], [0, 10, 49]])
    with pytest.raises(ParameterError, match="cross"):
        area(sphere, [[-10, -10, 48], [10, 10, 48], [10, -10, 48], [-10, 10, 48]])
    with pytest.raises(ParameterError, match="off the mesh"):
        sphere.snap([[0, 0, 80]])


def test_volume_between_two_spheres_over_a_region(sphere):
    import open3d as o3d

    big = o3d.geometry.TriangleMesh.create_sphere(radius=50.0, resolution=200)
    v = np.asarray(big.vertices)
    bump = 1.0 * np.exp(-0.5 * (np.linalg.norm(v[:, :2], axis=1) / 6.0) ** 2) * (v[:, 2] > 0)
    big.vertices = o3d.utility.Vector3dVector(v * (1 + bump / 50)[:, None])
    big.compute_vertex_normals()
    rim = 50 * np.array([[math.sin(0.5) * math.cos(p), math.sin(0.5) * math.sin(p), math.cos(0.5)]
                         for p in np.linspace(0, 2 * math.pi, 48, endpoint=False)])
    vol, _info = volume_between(sphere, Surface(big, "after"), rim)
    expected = 2 * math.pi * 6.0**2 * 1.0  # a Gaussian bump of 1 mm, sigma 6 mm (nearly flat base)
    assert vol == pytest.approx(expected, rel=0.05)


def test_session_truth_pose_and_static_backdrop():
    T0 = pose_motion(350.0, 2, 0.0, 0.0, None, resolution=256)
    assert np.allclose(T0, np.eye(4))
    T = pose_motion(350.0, 2, 30.0, 0.0, "1,2,3", resolution=256)
    assert math.degrees(math.acos((np.trace(T[:3, :3]) - 1) / 2)) == pytest.approx(30, abs=1e-6)
    a = posed_head(350.0, 2, resolution=256, yaw=0.0, backdrop=650)
    b = posed_head(350.0, 2, resolution=256, yaw=40.0, shift="3,0,0", backdrop=650)
    assert a.geometry["backdrop"] == b.geometry["backdrop"]  # the room does not move
    rest = make_head(350.0, 2, resolution=256).primitives[0].vertices
    M = np.array(b.geometry["pose_motion"])
    assert np.allclose(b.primitives[0].vertices, rest @ M[:3, :3].T + M[:3, 3])
    lm = landmarks(350.0, 2, M, resolution=256)
    assert {"pronasale", "nasion", "tragion_L", "cheilion_R", "pogonion"} <= set(lm)
    # landmarks lie on the posed head's surface
    s = Surface(_o3d_mesh(b.primitives[0]), "head")
    q, _ = s.closest(np.array(list(lm.values())))
    assert np.abs(q - np.array(list(lm.values()))).max() < 1e-3


def _o3d_mesh(prim):
    import open3d as o3d

    m = o3d.geometry.TriangleMesh(o3d.utility.Vector3dVector(prim.vertices),
                                  o3d.utility.Vector3iVector(prim.triangles))
    return m


def test_fuse_cli_json_and_mesh_file(head_views, tmp_path, capsys):
    clouds, _ = head_views
    for k, c in enumerate(clouds[:2]):
        write_ply(tmp_path / f"v{k}.ply", c)
    out = tmp_path / "head.stl"
    rc = main(["fuse", str(tmp_path / "v0.ply"), str(tmp_path / "v1.ply"), "--out", str(out), "--json"])
    assert rc == 0 and out.stat().st_size > 0
    js = json.loads(capsys.readouterr().out)
    assert js["ok"] and len(js["views"]) == 2 and js["triangles"] > 0 and "timings_ms" in js
    assert all(v["registered"] for v in js["views"])


def test_fusion_error_is_a_scanner_error():
    assert issubclass(FusionError, Exception) and FusionError("x").code == "fusion_failed"
    assert Path(__file__).exists()
