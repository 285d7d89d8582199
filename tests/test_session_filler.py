"""The filler bump of simulated sessions (hil_sim.session.filler_bump, ``--filler ML``)."""

from __future__ import annotations

import numpy as np
import pytest

from hil_sim.session import _closed_volume, filler_bump, posed_head
from scanner.errors import ParameterError


def _sphere(n: int = 200, r: float = 50.0):
    import open3d as o3d

    m = o3d.geometry.TriangleMesh.create_sphere(r, n)
    m.compute_vertex_normals()
    return np.asarray(m.vertices), np.asarray(m.triangles), np.asarray(m.vertex_normals)


def test_bump_has_the_exact_volume_and_a_compact_support() -> None:
    v, t, n = _sphere()
    c = np.array([0.0, 0.0, -50.0])
    out, facts = filler_bump(v, t, n, c, 500.0, 15.0)
    assert _closed_volume(out, t) - _closed_volume(v, t) == pytest.approx(500.0, rel=1e-5)
    assert facts["height_mm"] > 0  # outwards
    moved = np.linalg.norm(out - v, axis=1) > 0
    assert np.linalg.norm(v[moved] - c, axis=1).max() < 15.0
    # the flat-surface formula A = V / (pi R^2 / 4) is close on a 50 mm sphere (curvature)
    assert facts["height_mm"] == pytest.approx(500.0 / (np.pi * 225 / 4), rel=0.1)


def test_head_filler_validated_and_recorded() -> None:
    with pytest.raises(ParameterError, match="filler"):
        posed_head(350.0, 1, resolution=256, filler=-1)
    sc = posed_head(350.0, 1, resolution=256, filler=0.5, backdrop=0)
    f = sc.geometry["filler"]
    assert f["ml"] == 0.5 and f["volume_mm3"] == pytest.approx(500.0, rel=1e-5)
    base = posed_head(350.0, 1, resolution=256, backdrop=0)
    dv = sc.primitives[0].vertices - base.primitives[0].vertices
    h = np.linalg.norm(dv, axis=1).max()  # the coarse mesh has no vertex exactly at the centre
    assert 0.8 * f["height_mm"] < h <= f["height_mm"] + 1e-9
