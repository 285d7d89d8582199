"""PLY and PCD files through third-party readers (open3d legacy + tensor IO) and back through ours."""

from __future__ import annotations

import os
from pathlib import Path

import numpy as np
import pytest

from scanner.errors import CaptureFormatError, ParameterError
from scanner.pointcloud import PointCloud, read_cloud, read_pcd, read_ply, write_cloud, write_pcd, write_ply

o3d = pytest.importorskip("open3d")


def _cloud(n: int = 257, seed: int = 3) -> PointCloud:
    rng = np.random.default_rng(seed)
    pts = (rng.normal(size=(n, 3)) * [40, 50, 20] + [0, 0, 400]).astype(np.float32)
    return PointCloud(pts, {
        "confidence": rng.random(n).astype(np.float32),
        "intensity": rng.random(n).astype(np.float32),
        "pixel": np.stack([rng.integers(0, 1280, n), rng.integers(0, 800, n)], 1).astype(np.uint16),
    })


def _tensor_read(path: Path, capfd) -> dict[str, np.ndarray]:
    capfd.readouterr()
    pc = o3d.t.io.read_point_cloud(str(path))
    out, err = capfd.readouterr()
    assert "WARNING" not in out + err and "skipping" not in out + err, out + err
    return {k: pc.point[k].numpy() for k in pc.point}


@pytest.mark.parametrize("suffix", [".ply", ".pcd"])
def test_open3d_tensor_reads_every_attribute_without_warning(tmp_path, capfd, suffix):
    c = _cloud()
    p = write_cloud(tmp_path / f"c{suffix}", c, comments=["source test\nwith a newline"])
    attrs = _tensor_read(p, capfd)
    assert set(attrs) == {"positions", "confidence", "intensity", "pixel_0", "pixel_1"}
    np.testing.assert_array_equal(attrs["positions"], c.points)
    np.testing.assert_array_equal(attrs["confidence"].ravel(), c.fields["confidence"])
    np.testing.assert_array_equal(attrs["intensity"].ravel(), c.fields["intensity"])
    np.testing.assert_array_equal(attrs["pixel_0"].ravel(), c.fields["pixel"][:, 0])
    np.testing.assert_array_equal(attrs["pixel_1"].ravel(), c.fields["pixel"][:, 1])


@pytest.mark.parametrize("suffix", [".ply", ".pcd"])
def test_open3d_legacy_reads_points(tmp_path, suffix):
    c = _cloud()
    p = write_cloud(tmp_path / f"c{suffix}", c)
    pc = o3d.io.read_point_cloud(str(p))
    np.testing.assert_array_equal(np.asarray(pc.points, dtype=np.float32), c.points)


@pytest.mark.parametrize("suffix", [".ply", ".pcd"])
def test_ours_round_trip_keeps_dtypes(tmp_path, suffix):
    c = _cloud()
    back = read_cloud(write_cloud(tmp_path / f"c{suffix}", c))
    np.testing.assert_array_equal(back.points, c.points)
    assert back.fields["pixel_0"].dtype == np.uint16
    np.testing.assert_array_equal(back.fields["pixel_0"], c.fields["pixel"][:, 0])
    np.testing.assert_array_equal(back.fields["pixel_1"], c.fields["pixel"][:, 1])
    assert back.fields["confidence"].dtype == np.float32


@pytest.mark.parametrize("suffix", [".ply", ".pcd"])
def test_files_written_by_open3d_read_back(tmp_path, suffix):
    c = _cloud()
    pc = o3d.t.geometry.PointCloud(o3d.core.Tensor(c.points))
    pc.point["confidence"] = o3d.core.Tensor(c.fields["confidence"][:, None])
    p = tmp_path / f"o3d{suffix}"
    assert o3d.t.io.write_point_cloud(str(p), pc, write_ascii=False)
    back = read_cloud(p)
    np.testing.assert_allclose(back.points, c.points)
    np.testing.assert_allclose(back.fields["confidence"], c.fields["confidence"])


def test_pcd_ascii_and_count(tmp_path):
    p = tmp_path / "a.pcd"
    p.write_text("VERSION 0.7\nFIELDS x y z pixel\nSIZE 4 4 4 2\nTYPE F F F U\nCOUNT 1 1 1 2\nWIDTH 2\n"
                 "HEIGHT 1\nVIEWPOINT 0 0 0 1 0 0 0\nPOINTS 2\nDATA ascii\n1 2 3 4 5\n6 7 8 9 10\n")
    c = read_pcd(p)
    np.testing.assert_array_equal(c.points, [[1, 2, 3], [6, 7, 8]])
    np.testing.assert_array_equal(c.fields["pixel"], [[4, 5], [9, 10]])
    assert c.fields["pixel"].dtype == np.uint16


def test_old_ushort_ply_still_reads(tmp_path):
    rec = np.zeros(2, [("x", "<f4"), ("y", "<f4"), ("z", "<f4"), ("pixel_0", "<u2")])
    rec["z"], rec["pixel_0"] = [400, 401], [7, 65535]
    head = ("ply\nformat binary_little_endian 1.0\nelement vertex 2\nproperty float x\nproperty float y\n"
            "property float z\nproperty ushort pixel_0\nend_header\n")
    p = tmp_path / "old.ply"
    p.write_bytes(head.encode() + rec.tobytes())
    c = read_ply(p)
    assert c.fields["pixel_0"].dtype == np.uint16 and c.fields["pixel_0"].tolist() == [7, 65535]


def test_ply_header_types(tmp_path):
    head = write_ply(tmp_path / "c.ply", _cloud(5)).read_bytes().split(b"end_header")[0].decode()
    assert "property int pixel_0" in head and "comment sl_dtype pixel_0 uint16" in head
    assert "ushort" not in head


def test_errors_name_the_problem(tmp_path):
    with pytest.raises(ParameterError, match="unknown point-cloud format"):
        write_cloud(tmp_path / "c.xyz", _cloud(3))
    p = write_pcd(tmp_path / "t.pcd", _cloud(10))
    p.write_bytes(p.read_bytes()[:-7])
    with pytest.raises(CaptureFormatError, match="truncated"):
        read_pcd(p)
    (tmp_path / "n.pcd").write_text("hello\n")
    with pytest.raises(CaptureFormatError, match="DATA"):
        read_pcd(tmp_path / "n.pcd")


def test_files_get_the_umask_mode_not_mkstemps(tmp_path):
    old = os.umask(0o022)
    try:
        for suffix in (".ply", ".pcd"):
            assert (write_cloud(tmp_path / f"m{suffix}", _cloud(3)).stat().st_mode & 0o777) == 0o644
    finally:
        os.umask(old)
