"""Measurement acceptance on fused meshes (slow): views ray-cast from the simulated head (with
pixel fields, 0.03 mm noise along the rays), landmarks from their true pixel in one view,
the nasal-dorsum area against the truth mesh and a 0.5 ml filler bump between two sessions.
bench/bench_measure.py does the same on rendered and reconstructed sessions."""

from __future__ import annotations

import json

import numpy as np
import pytest

from hil_sim.session import landmarks, pose_motion, posed_head
from scanner.cli import main
from scanner.fusion.measure import Surface, area, load_mesh, volume_between
from scanner.pointcloud import write_ply
from tests.test_fusion_px_cli import STEP, _cast

pytestmark = [pytest.mark.slow, pytest.mark.timeout(1800)]
YAWS = [-30.0, 0.0, 30.0]
SHIFTS = [(0, 0, 0), (2, -1, 1), (-1, 2, -2)]
PAIRS = [("endocanthion_L", "endocanthion_R"), ("exocanthion_L", "exocanthion_R"),
         ("cheilion_L", "cheilion_R"), ("nasion", "pronasale"), ("labrale_superius", "pogonion"),
         ("nasion", "pogonion"), ("zygion_L", "zygion_R"), ("glabella", "pronasale"),
         ("exocanthion_L", "cheilion_L"), ("exocanthion_R", "cheilion_R"), ("glabella", "pogonion"),
         ("endocanthion_L", "cheilion_R")]
NOSE = ["glabella", "endocanthion_L", "pronasale", "endocanthion_R"]


def _session(tmp, tag: str, filler: float):
    paths, M = [], []
    for k, (y, s) in enumerate(zip(YAWS, SHIFTS)):
        sc = posed_head(350.0, 3, resolution=1024, yaw=y, shift=s, backdrop=600, filler=filler)
        c, _ = _cast(sc, k + (10 if filler else 0))
        paths.append(tmp / f"{tag}{k}.ply")
        write_ply(paths[-1], c)
        M.append(pose_motion(350.0, 3, y, 0.0, s))
    out = tmp / f"{tag}.ply"
    assert main(["fuse", *map(str, paths), "--out", str(out)]) == 0
    return out, M, sc


def _pixel_of(X: np.ndarray) -> tuple[float, float]:
    """The ray-grid pixel (fractional column, row) of a point in the view's frame."""
    a = np.degrees(np.arctan(X[0] / X[2]))
    b = np.degrees(np.arctan(X[1] / X[2]))
    return (a + 22) / STEP, (b + 15) / STEP


def test_landmarks_area_and_filler_on_fused_meshes(tmp_path, capsys) -> None:
    mesh_a, M, _ = _session(tmp_path, "a", 0.0)
    mesh_b, _, sc_b = _session(tmp_path, "b", 0.5)
    capsys.readouterr()
    truth = posed_head(350.0, 3, resolution=1024, backdrop=0)  # rest pose = view 1's (yaw 0) head
    lm = {k: np.asarray(v) for k, v in landmarks(350.0, 3, M[0]).items()}  # view 0's frame
    import open3d as o3d

    P = truth.primitives[0]
    T0 = M[0]
    tm = o3d.geometry.TriangleMesh(o3d.utility.Vector3dVector(P.vertices @ T0[:3, :3].T + T0[:3, 3]),
                                   o3d.utility.Vector3iVector(P.triangles))
    tsurf = Surface(tm, "truth")
    got = {}
    for name, X in lm.items():
        pref = 0 if name.endswith("_L") else 2 if name.endswith("_R") else 1  # the frontal view
        for k in dict.fromkeys([pref, 1]):
            Tk = M[k] @ np.linalg.inv(M[0])  # view 0's frame -> view k's
            Xk = Tk[:3, :3] @ X + Tk[:3, 3]
            u, v = _pixel_of(Xk)
            capsys.readouterr()
            if main(["measure", str(mesh_a), "--view", str(k), "--px", f"{u},{v}", "--json"]) != 0:
                continue  # that pixel's ray misses the mesh
            q = np.array(json.loads(capsys.readouterr().out)["value"])
            if np.linalg.norm(q - X) < 1.0:  # not occluded: the ray met the landmark's surface
                got[name] = q
                break
    errs = [np.linalg.norm(got[p] - got[q]) - np.linalg.norm(lm[p] - lm[q]) for p, q in PAIRS]
    rms = float(np.sqrt(np.mean(np.square(errs))))
    assert rms <= 0.05, errs
    a_fused = area(load_mesh(mesh_a), np.array([got[n] for n in NOSE]))
    a_true = area(tsurf, np.array([lm[n] for n in NOSE]))
    # the fused mesh's own area bias, with the true polygon (no picking error)
    a_mesh = area(load_mesh(mesh_a), np.array([lm[n] for n in NOSE]))
    # issue 10's 0.3 % bar is measured on the rendered session by bench/bench_measure.py
    # (docs/fusion.md "Measurements"); on these sparser ray-cast views (0.55 mm between rays) the
    # 0.5 mm marching-cubes grid reads about -0.30 % with the true polygon as with the picked
    # one, at that bar, so this test guards both at 0.5 % against regressions
    assert abs(a_fused / a_true - 1) <= 0.005, (a_fused, a_true)
    assert abs(a_mesh / a_true - 1) <= 0.005, (a_mesh, a_true)
    f = sc_b.geometry["filler"]
    c = np.asarray(f["centre_mm"])  # view 2's frame: into view 0's
    T20 = M[0] @ np.linalg.inv(M[2])
    c = T20[:3, :3] @ c + T20[:3, 3]
    sa = load_mesh(mesh_a)
    _, tri = sa.closest(c[None])
    n = sa.tn[tri[0]]
    e1 = np.cross(n, [0.0, 1.0, 0.0])
    e1 /= np.linalg.norm(e1)
    e2 = np.cross(n, e1)
    ang = np.radians(np.arange(0, 360, 60))
    poly = sa.closest(c + 19.0 * (np.cos(ang)[:, None] * e1 + np.sin(ang)[:, None] * e2))[0]
    vol, _info = volume_between(sa, load_mesh(mesh_b), poly)
    assert abs(vol / f["volume_mm3"] - 1) <= 0.02, (vol, f)
