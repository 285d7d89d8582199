"""sim:// head-pose URL parameters (yaw, pitch, shift, yaws, sway, pitch_jitter, backdrop)."""

from __future__ import annotations

import numpy as np
import pytest

from hil_sim.device import pose_cycle_from_url
from hil_sim.session import session_poses
from scanner.errors import ParameterError
from scanner.registry import parse_url


def _poses(query: str, scene: str = "head", seed: int = 1):
    return pose_cycle_from_url(parse_url("sim://?" + query), scene, seed)


def test_no_pose_parameters_no_pose() -> None:
    assert _poses("scene=head&seed=3") == []


def test_fixed_pose() -> None:
    (p,) = _poses("yaw=30&pitch=-2.5&shift=1,2,-3&backdrop=700")
    assert p == {"yaw": 30.0, "pitch": -2.5, "shift": (1.0, 2.0, -3.0), "backdrop": 700.0}


def test_yaws_cycle_matches_the_session_draws() -> None:
    poses = _poses("yaws=-60,-30,0,30,60&sway=5&pitch_jitter=3&shift=0,0,10", seed=7)
    ref = session_poses([-60, -30, 0, 30, 60], 5.0, 3.0, 7)
    assert [p["yaw"] for p in poses] == [-60, -30, 0, 30, 60]
    for p, r in zip(poses, ref):
        assert p["pitch"] == pytest.approx(r["pitch"])
        np.testing.assert_allclose(p["shift"], np.asarray(r["shift"]) + np.array([0, 0, 10]))
        assert p["backdrop"] == 650.0


@pytest.mark.parametrize("query, name", [
    ("yaw=95", "yaw"), ("yaw=abc", "yaw"), ("pitch=31", "pitch"), ("shift=1,2", "shift"),
    ("shift=1,x,2", "shift"), ("yaws=10,zz", "yaws"), ("yaws=0,100", "yaws"), ("yaws=", "yaws"),
    ("yaw=10&yaws=0,10", "yaws"), ("sway=5", "sway"), ("yaws=0,1&sway=-1", "sway"),
    ("backdrop=-5", "backdrop"), ("yaws=0,10&pitch=29&pitch_jitter=5", "pitch"),
])
def test_bad_pose_parameters_name_the_parameter(query: str, name: str) -> None:
    with pytest.raises(ParameterError, match=name):
        _poses(query)


def test_pose_needs_the_head() -> None:
    with pytest.raises(ParameterError, match="yaw needs scene=head"):
        _poses("yaw=10", scene="plane")
