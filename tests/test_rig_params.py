"""The simulator rig's size and projector-focal parameters (full-frame bench scenes)."""

from __future__ import annotations

import cv2
import numpy as np
import pytest

from hil_sim.rig import default_rig, rig_from_params
from scanner.errors import ParameterError


def _covered_share(rig, z_mm: float) -> float:
    """Share of each camera's pixels whose ray, cut at depth ``z_mm`` (left frame), lands inside
    the projector image (the pattern reaches it), min over the two cameras."""
    W, H = rig.image_size
    u, v = np.meshgrid(np.linspace(0, W - 1, 41), np.linspace(0, H - 1, 33))
    shares = []
    for K, D, R, T in ((rig.K1, rig.D1, np.eye(3), np.zeros(3)), (rig.K2, rig.D2, rig.R, rig.T)):
        n = cv2.undistortPoints(np.stack([u, v], -1).reshape(-1, 1, 2), K, D).reshape(-1, 2)
        rays = np.c_[n, np.ones(len(n))] @ R  # camera rays in the left frame (R^T d)
        centre = -R.T @ T
        s = (z_mm - centre[2]) / rays[:, 2]
        pts = centre + rays * s[:, None]
        p = rig.projector
        q, _ = cv2.projectPoints(pts, cv2.Rodrigues(p.R)[0], p.T, p.K, p.D)
        q = q.reshape(-1, 2)
        inside = (q[:, 0] >= 0) & (q[:, 0] <= p.width - 1) & (q[:, 1] >= 0) & (q[:, 1] <= p.height - 1)
        shares.append(float(inside.mean()))
    return min(shares)


def test_size_moves_the_principal_point_and_keeps_the_focal_length() -> None:
    a = default_rig()
    b = rig_from_params({"size": "1280x1024"})
    assert b.image_size == (1280, 1024)
    assert b.K1[0, 0] == a.K1[0, 0] and b.K2[1, 1] == a.K2[1, 1]
    assert b.K1[1, 2] - a.K1[1, 2] == pytest.approx(112.0)
    assert b.K1[0, 2] == a.K1[0, 2]


def test_flooding_projector_covers_the_whole_view_and_the_default_does_not() -> None:
    for size in ("1280x800", "1280x1024"):
        assert _covered_share(rig_from_params({"size": size, "proj_focal": "760"}), 300.0) == 1.0
        assert _covered_share(rig_from_params({"size": size}), 300.0) < 0.9


@pytest.mark.parametrize("params", [{"size": "1280"}, {"size": "10x10"}, {"size": "axb"},
                                    {"proj_focal": "50"}, {"proj_focal": "wide"}])
def test_bad_rig_parameters_are_refused(params: dict[str, str]) -> None:
    with pytest.raises(ParameterError):
        rig_from_params(params)
