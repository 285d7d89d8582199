"""Simulated sessions: a person turning in front of the scanner, a static room behind.

Pose of the head (all in the LEFT camera's optical frame, mm, degrees)
--------------------------------------------------------------------
The head of :func:`hil_sim.scenes.make_head` (seeded shape, frontmost point at ``distance_mm``)
is the *rest pose*.  A pose turns it about its own vertical axis through the neck (``yaw``,
positive turns the face towards +x, the viewer's right seen from the camera), nods it about its
own left-right axis through the neck (``pitch``, positive chin down) and shifts it by ``shift``
= (X, Y, Z) mm (sway).  The neck pivot is the point ``NECK_BELOW`` of the head's lower half-axis
below the head centre.  The rigid motion of a pose is ``x' = R (x - pivot) + pivot + shift``
with ``R = Rh Ry(yaw) Rx(pitch) Rh^T`` (``Rh``: the head's own orientation).

The backdrop (``backdrop`` mm, default 650; 0 = none) is a large matte wall facing the camera,
slightly tilted, that does NOT move with the head.

Sessions
--------
:func:`write_session` renders one capture folder per pose (``view_00``, ``view_01``, ...) plus
``truth/``: ``head.ply`` (the head mesh in pose 0's camera frame, i.e. the frame of the first
view, binary PLY, mm), ``poses.json`` (per view the 4x4 rigid motion ``T_k`` taking a point of
the head at pose 0 to the same point at pose k, and its inverse ``view_to_first``: what a
registration of view k into view 0 should find) and ``landmarks.json`` (named anthropometric
landmarks as 3-D points on the truth mesh, pose 0's frame).
"""

from __future__ import annotations

import json
import logging
import math
from pathlib import Path
from typing import Any

import numpy as np

from hil_sim.scenes import MeshPrimitive, Rect, Scene, head_params, head_radius, rotation_xyz
from scanner.errors import ParameterError

__all__ = [
    "LANDMARK_NAMES",
    "POSE_KEYS",
    "filler_bump",
    "landmarks",
    "parse_shift",
    "pose_motion",
    "posed_head",
    "session_poses",
    "write_session",
]

log = logging.getLogger("hil_sim.session")

#: scene parameters that select a pose (consumed by make_head)
POSE_KEYS = ("yaw", "pitch", "shift", "backdrop", "filler")
NECK_BELOW = 0.8  # pivot below the head centre, as a fraction of the lower half-axis
DEFAULT_BACKDROP_MM = 650.0


def parse_shift(value: Any) -> np.ndarray:
    """``shift`` as (3,) mm from ``"X,Y,Z"`` or a 3-sequence; ParameterError otherwise."""
    if value is None:
        return np.zeros(3)
    try:
        parts = value.split(",") if isinstance(value, str) else list(value)
        v = np.array([float(p) for p in parts], np.float64)
    except (TypeError, ValueError) as exc:
        raise ParameterError(f"shift={value!r} must be X,Y,Z in mm") from exc
    if v.shape != (3,) or not np.all(np.isfinite(v)) or np.any(np.abs(v) > 200):
        raise ParameterError(f"shift={value!r} must be three finite numbers X,Y,Z within +-200 mm")
    return v


def _angle(name: str, v: Any, limit: float) -> float:
    try:
        f = float(v)
    except (TypeError, ValueError) as exc:
        raise ParameterError(f"{name}={v!r} must be a number of degrees") from exc
    if not (math.isfinite(f) and abs(f) <= limit):
        raise ParameterError(f"{name}={f} deg is out of range [-{limit}, {limit}]")
    return f


def _rest(distance_mm: float, seed: int, **params: Any) -> tuple[Any, np.ndarray, np.ndarray]:
    """(HeadParams, head orientation Rh, head centre) of the rest pose (as make_head places it)."""
    from hil_sim.scenes import make_head

    base = make_head(distance_mm, seed, **params)
    return head_params(seed, **{k: v for k, v in params.items() if k != "resolution"}), \
        np.array(base.geometry["rotation"]), np.array(base.geometry["center_mm"])


def pose_motion(distance_mm: float, seed: int, yaw: float = 0.0, pitch: float = 0.0,
                shift: Any = None, **params: Any) -> np.ndarray:
    """4x4 rigid motion (mm) from the rest head to the posed head, camera frame."""
    yaw = _angle("yaw", yaw, 90.0)
    pitch = _angle("pitch", pitch, 30.0)
    s = parse_shift(shift)
    hp, Rh, centre = _rest(distance_mm, seed, **params)
    pivot = centre + Rh @ np.array([0.0, NECK_BELOW * hp.bottom, 0.0])
    R = Rh @ rotation_xyz(pitch, -yaw, 0.0) @ Rh.T  # -yaw: face (-z) turns towards +x
    T = np.eye(4)
    T[:3, :3] = R
    T[:3, 3] = pivot + s - R @ pivot
    return T


def _backdrop(distance_mm: float) -> Rect:
    axes = rotation_xyz(4.0, -7.0, 0.0)  # a wall not quite square to the camera
    return Rect(np.array([0.0, 0.0, float(distance_mm)]), axes, (2400.0, 1800.0), 0.7)


#: the filler bump: centre in face angles (u, v) of head_radius (the left cheek, below the
#: zygion, beside the nose) and its support radius on the surface (mm)
FILLER_UV = (0.42, 0.14)
FILLER_RADIUS_MM = 15.0


def _closed_volume(v: np.ndarray, t: np.ndarray) -> float:
    """Signed volume (mm^3) enclosed by a closed, consistently oriented triangle mesh."""
    a, b, c = v[t[:, 0]], v[t[:, 1]], v[t[:, 2]]
    return float(np.einsum("ij,ij->i", a, np.cross(b, c)).sum() / 6.0)


def filler_bump(vertices: np.ndarray, triangles: np.ndarray, normals: np.ndarray, centre: np.ndarray,
                volume_mm3: float, radius_mm: float = FILLER_RADIUS_MM) -> tuple[np.ndarray, dict[str, Any]]:
    """The vertices displaced along their normals by the smooth bump
    ``h(d) = A (1 - d^2 / R^2)^3`` (d: distance to ``centre``, R = ``radius_mm``; C2 at its rim,
    zero beyond), with the height A chosen so that the closed mesh's enclosed volume grows by
    exactly ``volume_mm3`` (divergence theorem, to 1e-6 relative).  Returns the new vertices and
    the facts (``height_mm``, ``volume_mm3`` as built)."""
    d = np.linalg.norm(vertices - centre, axis=1)
    shape = np.where(d < radius_mm, (1.0 - (d / radius_mm) ** 2) ** 3, 0.0)
    v0 = _closed_volume(vertices, triangles)

    def grown(A: float) -> float:
        return _closed_volume(vertices + (A * shape)[:, None] * normals, triangles) - v0

    A = volume_mm3 / (math.pi * radius_mm**2 / 4.0)  # the flat-surface answer
    for _ in range(6):  # secant on the (nearly linear) volume of A
        g = grown(A)
        if abs(g - volume_mm3) <= 1e-6 * volume_mm3:
            break
        A2 = A * 1.001
        slope = (grown(A2) - g) / (A2 - A)
        A -= (g - volume_mm3) / slope
    out = vertices + (A * shape)[:, None] * normals
    return out, {"height_mm": float(A), "volume_mm3": float(_closed_volume(out, triangles) - v0),
                 "radius_mm": float(radius_mm)}


def _filler_centre(distance_mm: float, seed: int, **params: Any) -> np.ndarray:
    hp, Rh, centre = _rest(distance_mm, seed, **params)
    u, v = FILLER_UV
    d = np.array([[np.cos(v) * np.sin(u), np.sin(v), -np.cos(v) * np.cos(u)]])
    r, _ = head_radius(hp, d)
    return (d[0] * r[0]) @ Rh.T + centre


def posed_head(distance_mm: float, seed: int = 1, resolution: int = 1024, yaw: Any = 0.0,
               pitch: Any = 0.0, shift: Any = None, backdrop: Any = None, filler: Any = 0.0,
               **params: Any) -> Scene:
    """The head of :func:`hil_sim.scenes.make_head` at a pose, in front of a static backdrop;
    ``filler`` (ml, 0..5): a smooth bump of exactly that volume on the left cheek
    (:func:`filler_bump`), moving with the head."""
    from hil_sim.scenes import make_head

    try:
        filler_ml = float(filler)
    except (TypeError, ValueError) as exc:
        raise ParameterError(f"filler={filler!r} must be a volume in ml") from exc
    if not (math.isfinite(filler_ml) and 0.0 <= filler_ml <= 5.0):
        raise ParameterError(f"filler={filler_ml} ml is out of range [0, 5]")

    bd = DEFAULT_BACKDROP_MM if backdrop is None else float(backdrop)
    if bd != 0 and not (distance_mm + 150 <= bd <= 3000):
        raise ParameterError(f"backdrop={bd} mm must be 0 (none) or 150 mm or more behind the head "
                             f"(>= {distance_mm + 150:g}, <= 3000)")
    base = make_head(distance_mm, seed, resolution, **params)
    T = pose_motion(distance_mm, seed, float(yaw), float(pitch), shift, **params)
    mesh0: MeshPrimitive = base.primitives[0]  # type: ignore[assignment]
    rest = mesh0.vertices
    bump: dict[str, Any] = {}
    if filler_ml > 0:
        c = _filler_centre(distance_mm, seed, **params)
        rest, bump = filler_bump(rest, mesh0.triangles, mesh0.vertex_normals, c, 1000.0 * filler_ml)
        bump["centre_mm"] = (c @ T[:3, :3].T + T[:3, 3]).tolist()
        bump["ml"] = filler_ml
    verts = rest @ T[:3, :3].T + T[:3, 3]
    mesh = MeshPrimitive(verts, mesh0.triangles, mesh0.vertex_albedo, skin=True)
    prims: list[Any] = [mesh]
    geometry = dict(base.geometry)
    geometry.update({"type": "head_pose", "pose_motion": T.tolist(), "mesh": mesh.geometry()})
    if bump:
        geometry["filler"] = bump
    if bd:
        wall = _backdrop(bd)
        prims.append(wall)
        geometry["backdrop"] = wall.geometry()
    sh = parse_shift(shift).tolist()
    return Scene("head", prims, {**base.params, "yaw": float(yaw), "pitch": float(pitch), "shift": sh,
                                 "backdrop": bd, "filler": filler_ml}, geometry)


# ----------------------------------------------------------------------------------------------
# landmarks: (u, v) face angles of head_radius (u: yaw from the face centre, +x; v: down)

LANDMARKS_UV: dict[str, Any] = {
    "pronasale": lambda hp: (0.0, hp.nose_tip - 0.01),
    "nasion": lambda hp: (0.0, hp.nose_top + 0.005),
    "subnasale": lambda hp: (0.0, hp.nose_tip + 0.075),
    "endocanthion_R": lambda hp: (-(hp.eye_sep - 0.14), -0.07),
    "endocanthion_L": lambda hp: ((hp.eye_sep - 0.14), -0.07),
    "exocanthion_R": lambda hp: (-(hp.eye_sep + 0.14), -0.07),
    "exocanthion_L": lambda hp: ((hp.eye_sep + 0.14), -0.07),
    "cheilion_R": lambda hp: (-0.19, hp.mouth_v),
    "cheilion_L": lambda hp: (0.19, hp.mouth_v),
    "labrale_superius": lambda hp: (0.0, hp.mouth_v - 0.045),
    "pogonion": lambda hp: (0.0, hp.mouth_v + 0.215),
    "glabella": lambda hp: (0.0, -0.2),
    "zygion_R": lambda hp: (-0.62, 0.02),
    "zygion_L": lambda hp: (0.62, 0.02),
    "tragion_R": lambda hp: (-1.38, 0.02),
    "tragion_L": lambda hp: (1.38, 0.02),
}
LANDMARK_NAMES = tuple(LANDMARKS_UV)


def landmarks(distance_mm: float, seed: int = 1, pose: np.ndarray | None = None,
              **params: Any) -> dict[str, list[float]]:
    """Named landmarks (mm, camera frame) on the rest head moved by ``pose`` (4x4), snapped to
    the head's triangle mesh (what the truth PLY holds)."""
    import open3d as o3d

    from hil_sim.scenes import make_head

    hp, Rh, centre = _rest(distance_mm, seed, **params)
    names = list(LANDMARKS_UV)
    uv = np.array([LANDMARKS_UV[n](hp) for n in names], np.float64)
    u, v = uv[:, 0], uv[:, 1]
    d = np.stack([np.cos(v) * np.sin(u), np.sin(v), -np.cos(v) * np.cos(u)], -1)
    r, _ = head_radius(hp, d)
    pts = (d * r[:, None]) @ Rh.T + centre
    mesh = make_head(distance_mm, seed, **params).primitives[0]
    sc = o3d.t.geometry.RaycastingScene()
    sc.add_triangles(o3d.core.Tensor(mesh.vertices.astype(np.float32)),
                     o3d.core.Tensor(mesh.triangles.astype(np.uint32)))
    snapped = sc.compute_closest_points(o3d.core.Tensor(pts.astype(np.float32)))["points"].numpy()
    snapped = snapped.astype(np.float64)
    if pose is not None:
        snapped = snapped @ pose[:3, :3].T + pose[:3, 3]
    return {n: [float(x) for x in p] for n, p in zip(names, snapped)}


def session_poses(yaws: list[float], sway_mm: float = 0.0, pitch_deg: float = 0.0,
                  seed: int = 1) -> list[dict[str, Any]]:
    """Per view ``{"yaw", "pitch", "shift"}``: the given yaws, a seeded random pitch within
    +-``pitch_deg`` and a sway within +-``sway_mm`` on each axis (the first view included)."""
    rng = np.random.default_rng([int(seed), 0x5E55])
    out = []
    for y in yaws:
        sh = rng.uniform(-sway_mm, sway_mm, 3) if sway_mm > 0 else np.zeros(3)
        p = float(rng.uniform(-pitch_deg, pitch_deg)) if pitch_deg > 0 else 0.0
        out.append({"yaw": float(y), "pitch": p, "shift": [float(x) for x in sh]})
    return out


def write_session(out: str | Path, yaws: list[float], distance_mm: float = 350.0, seed: int = 1,
                  sway_mm: float = 0.0, pitch_deg: float = 0.0, noise: float = 1.0,
                  backdrop_mm: float = DEFAULT_BACKDROP_MM, overwrite: bool = False,
                  progress: Any = None, filler_ml: float = 0.0, **params: Any) -> dict[str, Any]:
    """Render a session (module docstring) into ``out``; returns the summary written to
    ``truth/session.json``."""
    import open3d as o3d

    from hil_sim.render import simulate_capture, write_sim_capture

    out = Path(out)
    if out.exists() and any(out.iterdir()) and not overwrite:
        raise ParameterError(f"--out {out}: exists and is not empty (use --overwrite)")
    if not yaws:
        raise ParameterError("--yaws: at least one pose is needed")
    poses = session_poses(yaws, sway_mm, pitch_deg, seed)
    motions = [pose_motion(distance_mm, seed, p["yaw"], p["pitch"], p["shift"], **params) for p in poses]
    (out / "truth").mkdir(parents=True, exist_ok=True)
    views = []
    for k, (p, T) in enumerate(zip(poses, motions)):
        if progress is not None:
            progress(k, len(poses))
        scene = posed_head(distance_mm, seed, yaw=p["yaw"], pitch=p["pitch"], shift=p["shift"],
                           backdrop=backdrop_mm, filler=filler_ml, **params)
        res = simulate_capture(scene, distance_mm, seed + 1000 * k, noise=noise)
        write_sim_capture(out / f"view_{k:02d}", res, overwrite=True)
        Tk0 = motions[0] @ np.linalg.inv(T)  # view k's camera-frame points -> view 0's
        views.append({"folder": f"view_{k:02d}", **p,
                      "motion_from_first": (T @ np.linalg.inv(motions[0])).tolist(),
                      "view_to_first": Tk0.tolist()})
    base = posed_head(distance_mm, seed, yaw=poses[0]["yaw"], pitch=poses[0]["pitch"],
                      shift=poses[0]["shift"], backdrop=0, filler=filler_ml, **params)
    m = base.primitives[0]
    mesh = o3d.geometry.TriangleMesh(o3d.utility.Vector3dVector(m.vertices),
                                     o3d.utility.Vector3iVector(m.triangles))
    mesh.compute_vertex_normals()
    o3d.io.write_triangle_mesh(str(out / "truth" / "head.ply"), mesh, write_ascii=False)
    lm = landmarks(distance_mm, seed, motions[0], **params)
    (out / "truth" / "landmarks.json").write_text(json.dumps(lm, indent=1) + "\n")
    summary = {"scene": "head", "distance_mm": distance_mm, "seed": seed, "noise": noise,
               "backdrop_mm": backdrop_mm, "sway_mm": sway_mm, "pitch_deg": pitch_deg,
               "frame": "left camera optical frame of view_00, mm", "views": views,
               "filler": base.geometry.get("filler")}
    (out / "truth" / "poses.json").write_text(json.dumps(summary, indent=1) + "\n")
    return summary
