"""``scanner fuse`` writes the per-view poses; ``scanner measure --view V --px U,V`` and
``px:VIEW:U,V`` points use them (views ray-cast from the simulated head, with pixel fields)."""

from __future__ import annotations

import json

import numpy as np
import pytest

from hil_sim.session import pose_motion, posed_head
from scanner.cli import main
from scanner.pointcloud import PointCloud, write_ply

STEP = 0.09  # deg between ray-grid pixels


def _grid_dirs() -> tuple[np.ndarray, np.ndarray]:
    a = np.radians(np.arange(-22, 22, STEP))
    b = np.radians(np.arange(-15, 15, STEP))
    A, B = np.meshgrid(a, b)
    d = np.stack([np.tan(A), np.tan(B), np.ones_like(A)], -1).reshape(-1, 3)
    J, I = np.meshgrid(np.arange(len(a)), np.arange(len(b)))
    return d / np.linalg.norm(d, axis=1, keepdims=True), np.stack([J.ravel(), I.ravel()], 1)


def _cast(scene, seed: int) -> tuple[PointCloud, np.ndarray]:
    d, pix = _grid_dirs()
    h = scene.cast(np.zeros(3), d)
    ok = h.hit
    t = h.t[ok] + np.random.default_rng(seed).normal(0, 0.03, ok.sum())
    f = {"confidence": np.ones(ok.sum(), np.float32), "pixel_0": pix[ok, 0].astype(np.uint16),
         "pixel_1": pix[ok, 1].astype(np.uint16)}
    exact = d * np.where(ok, h.t, np.nan)[:, None]
    return PointCloud((d[ok] * t[:, None]).astype(np.float32), f), exact


@pytest.mark.timeout(600)
def test_fuse_writes_poses_and_measure_takes_pixels(tmp_path, capsys) -> None:
    poses = [(-20.0, (0, 0, 0)), (5.0, (2, -1, 1))]
    exact = []
    for k, (y, s) in enumerate(poses):
        sc = posed_head(350.0, 3, resolution=512, yaw=y, shift=s, backdrop=600)
        c, ex = _cast(sc, k)
        exact.append(ex)
        write_ply(tmp_path / f"v{k}.ply", c)
    M = [pose_motion(350.0, 3, y, 0.0, s, resolution=512) for y, s in poses]
    out = tmp_path / "head.ply"
    v0, v1 = str(tmp_path / "v0.ply"), str(tmp_path / "v1.ply")
    assert main(["fuse", v0, v1, "--out", str(out), "--json"]) == 0
    js = json.loads(capsys.readouterr().out)
    side = json.loads((tmp_path / "head.ply.views.json").read_text())
    assert js["views_file"].endswith("head.ply.views.json") and side["format"] == "sl-fusion-views"
    assert side["views"][1]["pose"] == js["views"][1]["pose"] and side["views"][1]["camera"] is None
    # a pixel of view 1 that saw the face: its true surface point, in view 0's frame
    _, pix = _grid_dirs()
    true10 = M[0] @ np.linalg.inv(M[1])
    ncol = int(pix[:, 0].max()) + 1
    picks = []
    for u, v in [(250, 160), (200, 180), (280, 150)]:
        X = exact[1][v * ncol + u]
        assert np.all(np.isfinite(X))
        picks.append(true10[:3, :3] @ X + true10[:3, 3])
    rc = main(["measure", str(out), "--view", str(tmp_path / "v1.ply"), "--px", "250,160", "--json"])
    assert rc == 0
    got = np.array(json.loads(capsys.readouterr().out)["value"])
    assert np.linalg.norm(got - picks[0]) < 0.2, got - picks[0]
    rc = main(["measure", str(out), "--distance", "px:v1.ply:200,180", "px:1:280,150", "--json"])
    assert rc == 0
    d = json.loads(capsys.readouterr().out)["value"]
    assert d == pytest.approx(float(np.linalg.norm(picks[1] - picks[2])), abs=0.2)
    # errors name what was wrong; exit non-zero
    assert main(["measure", str(out), "--view", "nope.ply", "--px", "1,2"]) != 0
    assert "nope.ply" in capsys.readouterr().err
    assert main(["measure", str(out), "--view", "v1.ply", "--px", "5,5"]) != 0  # off the head
    assert "px" in capsys.readouterr().err
