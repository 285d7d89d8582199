"""Points as pixels of an input view: the views sidecar and the pixel's ray onto the mesh."""

from __future__ import annotations

import json

import numpy as np
import pytest

from scanner.errors import ParameterError
from scanner.fusion.measure import Surface
from scanner.fusion.viewpose import find_view, pixel_point, pixel_ray, read_views, views_path, write_views
from scanner.pointcloud import PointCloud, write_ply

K = np.array([[1100.0, 0, 643.7], [0, 1100.4, 398.2], [0, 0, 1]])
D = np.array([-0.085, 0.062, 0.0004, -0.0003, -0.011])


def _sphere(centre, r=40.0):
    import open3d as o3d

    m = o3d.geometry.TriangleMesh.create_sphere(r, 400)
    m.translate(centre)
    m.compute_vertex_normals()
    return Surface(m, "sphere")


def _pose(yaw_deg: float, t) -> np.ndarray:
    a = np.radians(yaw_deg)
    T = np.eye(4)
    T[:3, :3] = [[np.cos(a), 0, np.sin(a)], [0, 1, 0], [-np.sin(a), 0, np.cos(a)]]
    T[:3, 3] = t
    return T


def test_pixel_of_a_view_lands_on_the_surface_point_it_sees(tmp_path) -> None:
    import cv2

    c = np.array([5.0, -3.0, 350.0])
    surf = _sphere(c)
    T = _pose(25.0, [60.0, 2.0, 30.0])  # view 1's camera frame -> the mesh's (view 0's) frame
    mesh = tmp_path / "m.ply"
    views = [{"input": "a.ply", "registered": True, "pose": np.eye(4).tolist()},
             {"input": "b", "registered": True, "pose": T.tolist()}]
    cam = {"K": K.tolist(), "dist": D.tolist()}
    write_views(mesh, views, [str(tmp_path / "a.ply"), str(tmp_path / "b")], [cam, cam])
    doc = read_views(mesh)
    assert doc["views"][1]["path"] == str((tmp_path / "b").resolve())
    # a surface point facing view 1's camera
    cam_centre = T[:3, 3]
    X = c + 40.0 * (cam_centre - c) / np.linalg.norm(cam_centre - c)
    Ti = np.linalg.inv(T)
    Xk = Ti[:3, :3] @ X + Ti[:3, 3]
    uv, _ = cv2.projectPoints(Xk[None], np.zeros(3), np.zeros(3), K, D)
    u, v = uv[0, 0]
    got = pixel_point(surf, doc, str(tmp_path / "b"), float(u), float(v))
    assert np.linalg.norm(got - X) < 0.01  # the mesh's chord error is ~0.005 mm at this resolution
    assert np.linalg.norm(pixel_point(surf, doc, "1", float(u), float(v)) - got) < 1e-9


def test_views_lookup_errors(tmp_path) -> None:
    mesh = tmp_path / "m.ply"
    with pytest.raises(ParameterError, match=r"views\.json"):
        read_views(mesh)
    write_views(mesh, [{"input": "x.ply", "registered": False, "pose": None}], ["x.ply"])
    doc = json.loads(views_path(mesh).read_text())
    with pytest.raises(ParameterError, match="not one of"):
        find_view(doc, "nope.ply")
    with pytest.raises(ParameterError, match="not registered"):
        pixel_point(None, doc, "x.ply", 1.0, 2.0)


def test_cloud_ray_from_an_organised_cloud(tmp_path) -> None:
    import cv2

    u, v = np.meshgrid(np.arange(600, 700), np.arange(350, 450))
    pix = np.stack([u.ravel(), v.ravel()], 1).astype(np.float64)
    xy = cv2.undistortPoints(pix[:, None], K, D).reshape(-1, 2)
    z = 300.0 + 20 * np.sin(pix[:, 0] / 17.0)
    P = np.column_stack([xy * z[:, None], z])
    ply = tmp_path / "c.ply"
    pf = {"pixel_0": pix[:, 0].astype(np.uint16), "pixel_1": pix[:, 1].astype(np.uint16)}
    write_ply(ply, PointCloud(P, pf))
    e = {"input": "c.ply", "path": str(ply), "camera": None}
    d = pixel_ray(e, 650.3, 401.7)
    x = cv2.undistortPoints(np.array([[[650.3, 401.7]]]), K, D)[0, 0]
    ref = np.array([x[0], x[1], 1.0])
    ref /= np.linalg.norm(ref)
    assert np.degrees(np.arccos(min(1.0, float(d @ ref)))) < 1e-4
