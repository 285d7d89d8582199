"""A ChArUco calibration board scene: a printed plane at an arbitrary pose, flood-lit by the
projector (all-on), seen through the rig's camera models and the scans' sensor noise.

Geometry (mm): a board pose ``(R, t)`` maps board coordinates (see
:mod:`calibration.charuco`) into the left camera frame, ``x_left = R @ x_board + t``.  Each
camera pixel (OpenCV centres on integers) is supersampled ``S x S`` times over its footprint:
the ray through each sub-sample is undistorted exactly (``cv2.undistortPoints`` iterated to
convergence at pixel centres, first-order Taylor expansion across the pixel), intersected with
the board plane and the printed texture sampled bilinearly there, so corners are integrated
over the pixel area rather than point-sampled (no aliasing bias in the corner positions).

Photometry: Lambertian print (white reflectance 0.85, black 0.05), irradiance from the
projector treated as a point source with its own frustum (pixels outside it get only ambient),
``cos(incidence) / r^2`` falloff, ambient IR, a Gaussian camera blur, then
:class:`hil_sim.sensor.SensorModel` (shot noise, read noise, ADC).  Everything is
deterministic under the seed.
"""

from __future__ import annotations

import logging
import math
from dataclasses import dataclass

import cv2
import numpy as np
from numba import njit, prange

from hil_sim.sensor import SensorModel
from scanner.board import DEFAULT_BOARD, BoardSpec
from scanner.calib import StereoCalibration
from scanner.errors import ParameterError

__all__ = [
    "IMAGE_CORNERS",
    "BoardFrameSource",
    "BoardPose",
    "BoardScene",
    "corner_pose",
    "random_poses",
    "sim_frame_source",
]

log = logging.getLogger("hil_sim.board")

#: per-lens ray grids (read-only), shared by scenes of the same rig: (K, D, size) -> grids
_GRID_CACHE: dict[tuple[bytes, bytes, tuple[int, int]], tuple[np.ndarray, ...]] = {}

WHITE = 0.85
BLACK = 0.05


@dataclass(frozen=True)
class BoardPose:
    """Board-to-left-camera transform: ``x_left = R @ x_board + t`` (t in mm)."""

    R: np.ndarray
    t: np.ndarray

    def in_camera(self, R_cam: np.ndarray, T_cam: np.ndarray) -> BoardPose:
        """The same pose in a camera with ``x_cam = R_cam @ x_left + T_cam``."""
        return BoardPose(R_cam @ self.R, R_cam @ self.t + T_cam)

    @property
    def tilt_deg(self) -> float:
        """Angle between the board normal and the left optical axis (degrees)."""
        return math.degrees(math.acos(min(1.0, abs(float(self.R[2, 2])))))


def _undistorted_grid(K: np.ndarray, D: np.ndarray, size: tuple[int, int]) -> tuple[np.ndarray, ...]:
    """Normalised ray coordinates (x, y) at every pixel centre and their pixel Jacobian."""
    w, h = size
    u, v = np.meshgrid(np.arange(w, dtype=np.float64), np.arange(h, dtype=np.float64))
    pts = np.stack([u.ravel(), v.ravel()], axis=1).reshape(-1, 1, 2)
    crit = (cv2.TERM_CRITERIA_COUNT + cv2.TERM_CRITERIA_EPS, 100, 1e-9)
    und = cv2.undistortPoints(pts, K, D, criteria=crit).reshape(h, w, 2)
    # check the inversion: re-project a sparse subset, must land on the pixel centres
    sub = und[::37, ::41].reshape(-1, 2)
    obj = np.concatenate([sub, np.ones((len(sub), 1))], axis=1)
    back, _ = cv2.projectPoints(obj, np.zeros(3), np.zeros(3), K, D)
    err = np.abs(back.reshape(-1, 2) - np.stack([u[::37, ::41].ravel(), v[::37, ::41].ravel()], 1)).max()
    if err > 1e-3:
        raise ParameterError(f"lens model cannot be inverted over the image (residual {err:.2g} px)")
    x, y = und[..., 0].copy(), und[..., 1].copy()
    jac = np.empty((h, w, 4))
    jac[..., 0] = np.gradient(x, axis=1)  # dx/du
    jac[..., 1] = np.gradient(x, axis=0)  # dx/dv
    jac[..., 2] = np.gradient(y, axis=1)  # dy/du
    jac[..., 3] = np.gradient(y, axis=0)  # dy/dv
    return x, y, jac


@njit(cache=True, nogil=True, parallel=True)
def _render_plane(
    xn,
    yn,
    jac,
    R,
    t,
    tex,
    px_per_mm,
    margin_mm,
    proj_R,
    proj_t,
    proj_c,
    proj_f,
    proj_pp,
    proj_size,
    flood,
    ambient,
    background,
    ss,
    out,
):  # pragma: no cover - numba
    h, w = xn.shape
    n0, n1, n2 = R[0, 2], R[1, 2], R[2, 2]
    nt = n0 * t[0] + n1 * t[1] + n2 * t[2]
    th, tw = tex.shape
    inv = 1.0 / (ss * ss)
    for v in prange(h):
        for u in range(w):
            acc = 0.0
            for a in range(ss):
                dv = (a + 0.5) / ss - 0.5
                for b in range(ss):
                    du = (b + 0.5) / ss - 0.5
                    x = xn[v, u] + jac[v, u, 0] * du + jac[v, u, 1] * dv
                    y = yn[v, u] + jac[v, u, 2] * du + jac[v, u, 3] * dv
                    den = n0 * x + n1 * y + n2
                    if abs(den) < 1e-12:
                        acc += background
                        continue
                    s = nt / den
                    if s <= 0.0:
                        acc += background
                        continue
                    px, py, pz = s * x, s * y, s
                    q0, q1, q2 = px - t[0], py - t[1], pz - t[2]
                    bx = R[0, 0] * q0 + R[1, 0] * q1 + R[2, 0] * q2
                    by = R[0, 1] * q0 + R[1, 1] * q1 + R[2, 1] * q2
                    fu = (bx + margin_mm) * px_per_mm - 0.5
                    fv = (by + margin_mm) * px_per_mm - 0.5
                    if fu < 0.0 or fv < 0.0 or fu >= tw - 1 or fv >= th - 1:
                        acc += background
                        continue
                    iu, iv = int(fu), int(fv)
                    au, av = fu - iu, fv - iv
                    g = (1 - av) * ((1 - au) * tex[iv, iu] + au * tex[iv, iu + 1]) + av * (
                        (1 - au) * tex[iv + 1, iu] + au * tex[iv + 1, iu + 1]
                    )
                    # projector irradiance: point source at proj_c (this camera's frame)
                    lx, ly, lz = proj_c[0] - px, proj_c[1] - py, proj_c[2] - pz
                    r2 = lx * lx + ly * ly + lz * lz
                    r = math.sqrt(r2)
                    cosi = abs(n0 * lx + n1 * ly + n2 * lz) / r
                    # inside the projector's frustum?
                    xp = proj_R[0, 0] * px + proj_R[0, 1] * py + proj_R[0, 2] * pz + proj_t[0]
                    yp = proj_R[1, 0] * px + proj_R[1, 1] * py + proj_R[1, 2] * pz + proj_t[1]
                    zp = proj_R[2, 0] * px + proj_R[2, 1] * py + proj_R[2, 2] * pz + proj_t[2]
                    lit = 0.0
                    if zp > 0:
                        up = proj_f[0] * xp / zp + proj_pp[0]
                        vp = proj_f[1] * yp / zp + proj_pp[1]
                        # distance inside the projector's field, soft edge (vignetting) over
                        # 5% of its width
                        e = min(up + 0.5, proj_size[0] - 0.5 - up, vp + 0.5, proj_size[1] - 0.5 - vp)
                        e /= 0.05 * proj_size[0]
                        if e >= 1.0:
                            lit = 1.0
                        elif e > 0.0:
                            lit = e * e * (3.0 - 2.0 * e)
                    acc += g * (flood * lit * cosi * (400.0 * 400.0) / r2 + ambient)
            out[v, u] = acc * inv


class BoardScene:
    """Renders the board at given poses for both cameras of ``rig``.

    ``flood_photons``: photons per pixel per exposure from a white (reflectance 1) surface
    facing the projector at 400 mm (its field has a soft, vignetted edge); ``ambient_photons``:
    room light on a white surface (calibration is done in a lit room: it keeps the parts of
    the image outside the projector's narrower field usable, as on the real unit);
    ``blur_sigma_px``: camera blur (Gaussian sigma, px); ``supersample``: sub-samples per pixel
    side; ``noise``: temporal noise multiplier (1 = the sensor model, as in scans).  The default
    exposure puts a frontal white square at 300 mm just below full well.
    """

    def __init__(
        self,
        rig: StereoCalibration,
        board: BoardSpec = DEFAULT_BOARD,
        *,
        sensor: SensorModel | None = None,
        flood_photons: float | None = None,
        ambient_photons: float = 5000.0,
        background_photons: float = 600.0,
        blur_sigma_px: float = 0.6,
        supersample: int = 5,
        texture_px_per_mm: float = 10.0,
        noise: float = 1.0,
    ) -> None:
        if not (1 <= supersample <= 16):
            raise ParameterError(f"supersample {supersample} must be in [1, 16]")
        if rig.projector is None:
            raise ParameterError("the board scene needs a rig with a projector block (flood light)")
        self.rig = rig
        self.board = board
        self.sensor = sensor or SensorModel()
        if not (0.0 <= float(noise) <= 100.0):
            raise ParameterError(f"noise multiplier {noise} must be in [0, 100]")
        self.noise = float(noise)  # temporal noise multiplier, as in the scans' renderer
        if flood_photons is None:
            full = 0.92 * self.sensor.full_well_e / self.sensor.quantum_efficiency / WHITE
            flood_photons = (full - ambient_photons) * (300.0 / 400.0) ** 2
        self.flood = float(flood_photons)
        self.ambient = float(ambient_photons)
        self.background = float(background_photons)
        self.blur = float(blur_sigma_px)
        self.ss = int(supersample)
        img, margin = board.texture(texture_px_per_mm)
        self.texture = (BLACK + (WHITE - BLACK) * img.astype(np.float32) / 255.0).astype(np.float32)
        self.tex_ppm = float(texture_px_per_mm)
        self.margin_mm = float(margin)
        self.object_points = board.object_points()
        self._grids: dict[int, tuple[np.ndarray, ...]] = {}

    # camera 0 = left, 1 = right
    def _camera(self, cam: int) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
        """(K, D, R_cam_from_left, T_cam_from_left)."""
        r = self.rig
        if cam == 0:
            return r.K1, r.D1, np.eye(3), np.zeros(3)
        return r.K2, r.D2, r.R, r.T

    def _grid(self, cam: int) -> tuple[np.ndarray, ...]:
        if cam not in self._grids:
            K, D, _, _ = self._camera(cam)
            key = (K.tobytes(), D.tobytes(), self.rig.image_size)
            if key not in _GRID_CACHE:
                if len(_GRID_CACHE) >= 4:
                    _GRID_CACHE.pop(next(iter(_GRID_CACHE)))
                _GRID_CACHE[key] = _undistorted_grid(K, D, self.rig.image_size)
            self._grids[cam] = _GRID_CACHE[key]
        return self._grids[cam]

    def photons(self, pose: BoardPose, cam: int) -> np.ndarray:
        """Mean photons per pixel (float64, H x W) for camera ``cam`` (0 left, 1 right)."""
        _, _, Rc, Tc = self._camera(cam)
        p = pose.in_camera(Rc, Tc)
        proj = self.rig.projector
        assert proj is not None
        # projector frame from this camera's frame: x_p = RP R_c^T (x_c - T_c) + TP
        proj_R = proj.R @ Rc.T
        proj_t = proj.T - proj_R @ Tc
        proj_c = -proj_R.T @ proj_t
        xn, yn, jac = self._grid(cam)
        out = np.empty(xn.shape)
        _render_plane(
            xn,
            yn,
            jac,
            np.ascontiguousarray(p.R),
            np.ascontiguousarray(p.t),
            self.texture,
            self.tex_ppm,
            self.margin_mm,
            np.ascontiguousarray(proj_R),
            proj_t,
            proj_c,
            np.array([proj.K[0, 0], proj.K[1, 1]]),
            np.array([proj.K[0, 2], proj.K[1, 2]]),
            np.array([float(proj.width), float(proj.height)]),
            self.flood,
            self.ambient,
            self.background,
            self.ss,
            out,
        )
        if self.blur > 0:
            out = cv2.GaussianBlur(out, (0, 0), self.blur)
        return out

    def render(self, pose: BoardPose, rng: np.random.Generator | int) -> tuple[np.ndarray, np.ndarray]:
        """One flood-lit frame per camera: (left, right) raw uint16 (H x W)."""
        if not isinstance(rng, np.random.Generator):
            rng = np.random.default_rng(rng)
        return (
            self.sensor.expose(self.photons(pose, 0), rng, self.noise),
            self.sensor.expose(self.photons(pose, 1), rng, self.noise),
        )

    def true_corners(
        self, pose: BoardPose, cam: int, margin_px: float = 0.0
    ) -> tuple[np.ndarray, np.ndarray]:
        """(ids, pixels) of the board corners in front of camera ``cam`` and inside the image."""
        K, D, Rc, Tc = self._camera(cam)
        p = pose.in_camera(Rc, Tc)
        Xc = self.object_points @ p.R.T + p.t
        rvec, _ = cv2.Rodrigues(p.R)
        uv, _ = cv2.projectPoints(self.object_points, rvec, p.t, K, D)
        uv = uv.reshape(-1, 2)
        w, h = self.rig.image_size
        ok = (
            (Xc[:, 2] > 1.0)
            & (uv[:, 0] >= margin_px)
            & (uv[:, 1] >= margin_px)
            & (uv[:, 0] <= w - 1 - margin_px)
            & (uv[:, 1] <= h - 1 - margin_px)
        )
        return np.nonzero(ok)[0].astype(np.int32), uv[ok]

    def _adjacent_markers(self) -> np.ndarray:
        """(n_corners, 2) indices of the two markers touching each chessboard corner (-1: none)."""
        if not hasattr(self, "_adj"):
            mk = np.asarray(self.board.board().getObjPoints(), np.float64)  # (n_markers, 4, 3)
            centres = mk.mean(axis=1)
            s = self.board.square_mm
            adj = np.full((len(self.object_points), 2), -1, np.int64)
            for i, c in enumerate(self.object_points):
                near = np.nonzero(np.linalg.norm(centres - c, axis=1) < 0.75 * s)[0][:2]
                adj[i, : near.size] = near
            self._adj = adj
            self._marker_pts = mk
        return self._adj

    def detectable_corners(
        self, pose: BoardPose, cam: int, *, min_markers: int = 2, margin_px: float = 8.0
    ) -> tuple[np.ndarray, np.ndarray]:
        """(ids, pixels) of the corners a ChArUco detector can report in camera ``cam``: the
        corner at least ``margin_px`` inside the image and at least ``min_markers`` of its two
        adjacent markers wholly inside (2 px margin).  The simulated person's view of the
        live preview; the solver never sees it."""
        ids, uv = self.true_corners(pose, cam, margin_px=margin_px)
        if ids.size == 0:
            return ids, uv
        adj = self._adjacent_markers()
        K, D, Rc, Tc = self._camera(cam)
        p = pose.in_camera(Rc, Tc)
        rvec, _ = cv2.Rodrigues(p.R)
        mk = self._marker_pts.reshape(-1, 3)
        muv, _ = cv2.projectPoints(mk, rvec, p.t, K, D)
        muv = muv.reshape(-1, 4, 2)
        mz = (mk @ p.R.T + p.t)[:, 2].reshape(-1, 4)
        w, h = self.rig.image_size
        m_in = (
            (mz > 1.0).all(1)
            & (muv[..., 0] >= 2).all(1)
            & (muv[..., 1] >= 2).all(1)
            & (muv[..., 0] <= w - 3).all(1)
            & (muv[..., 1] <= h - 3).all(1)
        )
        a = adj[ids]
        n_ok = np.where(a >= 0, m_in[np.clip(a, 0, None)], False).sum(axis=1)
        keep = n_ok >= min_markers
        return ids[keep], uv[keep]


def _rotation(axis: np.ndarray, angle: float) -> np.ndarray:
    R, _ = cv2.Rodrigues(np.asarray(axis, np.float64) / np.linalg.norm(axis) * angle)
    return R


def _edge_biased(f: float, power: float) -> float:
    """Map a uniform fraction in [0, 1] so that values crowd towards 0 and 1 (power < 1)."""
    z = 2.0 * f - 1.0
    return 0.5 + 0.5 * math.copysign(abs(z) ** power, z)


def random_poses(
    scene: BoardScene,
    n: int,
    seed: int = 0,
    *,
    distance_mm: tuple[float, float] = (300.0, 600.0),
    tilt_deg: tuple[float, float] = (15.0, 50.0),
    roll_deg: float = 30.0,
    fronto_parallel: bool = False,
    min_common: int = 20,
    edge_bias: float = 0.6,
    anchor_reach: float = 0.9,
) -> list[BoardPose]:
    """``n`` varied hand-held board poses, deterministic under ``seed``.

    A point of the board (near its edge on the side of the image edge the target is near) is
    aimed at stratified targets over the whole left image (a shuffled grid, so corners and
    edges are covered), at stratified distances in ``distance_mm``, tilted by an
    angle in ``tilt_deg`` about a random in-plane axis and rolled by up to ``roll_deg``.  Poses
    where fewer than ``min_common`` corners are visible to both cameras, or the board is seen
    too obliquely (over 65 degrees from either camera), are redrawn.  ``fronto_parallel`` gives
    the degenerate set (board square to the optical axis, no tilt), for testing rejection.
    """
    if n < 1:
        raise ParameterError(f"number of poses {n} must be >= 1")
    rng = np.random.default_rng(seed)
    w, h = scene.rig.image_size
    bw, bh = scene.board.size_mm
    centre = np.array([bw / 2, bh / 2, 0.0])
    g = max(2, math.ceil(math.sqrt(n)))
    cells = [(i, j) for i in range(g) for j in range(g)]
    poses: list[BoardPose] = []
    k = 0
    attempts = 0
    while len(poses) < n:
        attempts += 1
        if attempts > 200 * n:
            raise ParameterError("cannot place the board: working volume and image too small for it")
        if k % len(cells) == 0:
            rng.shuffle(cells)
        ci, cj = cells[k % len(cells)]
        frac = (len(poses) + rng.uniform()) / n
        dist = distance_mm[0] + (distance_mm[1] - distance_mm[0]) * ((frac * 7.31) % 1.0)
        fu = _edge_biased((cj + rng.uniform()) / g, edge_bias)
        fv = _edge_biased((ci + rng.uniform()) / g, edge_bias)
        tu, tv = fu * (w - 1), fv * (h - 1)
        # anchor the board at a point towards its own edge on the side of the image edge the
        # target is near, so views near the image border still put corners into the border
        anchor = np.array(
            [bw * (0.5 + anchor_reach * (fu - 0.5)), bh * (0.5 + anchor_reach * (fv - 0.5)), 0.0]
        )
        # aim alternately through the left and the right camera so both images' borders fill
        Ka, Da, Ra, Ta = scene._camera(k % 2)
        ray = cv2.undistortPoints(np.array([[[tu, tv]]]), Ka, Da).reshape(2)
        C = Ra.T @ (np.array([ray[0], ray[1], 1.0]) * dist - Ta)
        roll = math.radians(rng.uniform(-roll_deg, roll_deg))
        R = _rotation(np.array([0.0, 0.0, 1.0]), roll) if roll != 0 else np.eye(3)
        if not fronto_parallel:
            phi = rng.uniform(0, 2 * math.pi)
            tilt = math.radians(rng.uniform(*tilt_deg))
            R = _rotation(np.array([math.cos(phi), math.sin(phi), 0.0]), tilt) @ R
        t = C - R @ anchor
        pose = BoardPose(R, t)
        ok = True
        common = None
        for cam in (0, 1):
            _, _, Rc, Tc = scene._camera(cam)
            pc = pose.in_camera(Rc, Tc)
            view = pc.R @ centre + pc.t
            cos_view = abs(float(pc.R[:, 2] @ view)) / float(np.linalg.norm(view))
            if cos_view < math.cos(math.radians(65.0)):
                ok = False
                break
            ids, _ = scene.true_corners(pose, cam, margin_px=8.0)
            common = set(ids.tolist()) if common is None else common & set(ids.tolist())
        k += 1
        if not ok or common is None or len(common) < min_common:
            continue
        poses.append(pose)
    return poses


#: image corners by name: (0 = left / top, 1 = right / bottom) along x and y
IMAGE_CORNERS: dict[str, tuple[int, int]] = {
    "top-left": (0, 0),
    "top-right": (1, 0),
    "bottom-left": (0, 1),
    "bottom-right": (1, 1),
}


def _oblique(scene: BoardScene, pose: BoardPose, max_deg: float = 65.0) -> bool:
    """True when either camera sees the board centre more obliquely than ``max_deg``."""
    bw, bh = scene.board.size_mm
    centre = np.array([bw / 2, bh / 2, 0.0])
    for cam in (0, 1):
        _, _, Rc, Tc = scene._camera(cam)
        pc = pose.in_camera(Rc, Tc)
        view = pc.R @ centre + pc.t
        if abs(float(pc.R[:, 2] @ view)) / float(np.linalg.norm(view)) < math.cos(math.radians(max_deg)):
            return True
    return False


def corner_pose(
    scene: BoardScene,
    cam: int,
    corner: str,
    rng: np.random.Generator,
    *,
    zone_px: tuple[float, float] = (128.0, 80.0),
    need: int = 4,
    distance_mm: tuple[float, float] = (250.0, 450.0),
    tilt_deg: tuple[float, float] = (15.0, 50.0),
    roll_deg: float = 15.0,
    min_common: int = 20,
    both: bool = False,
    preview_markers: int = 1,
    tries: int = 300,
) -> BoardPose | None:
    """A hand-held pose that brings board corners into the ``corner`` zone of camera ``cam``
    (0 left, 1 right): what a person does on reading "still missing: left camera, top-right
    corner".  The board's own corner on that side is held a few px inside the image corner, the
    board tilted (``tilt_deg`` about a random in-plane axis) and rolled by up to ``roll_deg``,
    at a distance in ``distance_mm``; the person watches the preview and re-poses until at
    least ``need`` corners a detector can report (:meth:`BoardScene.detectable_corners` with
    ``preview_markers`` of their markers in view) fall inside the ``zone_px`` (width, height)
    zone at that image corner (``both``: only corners both cameras see count), with at least
    ``min_common`` corners seen by both cameras overall.  None after ``tries`` poses."""
    if corner not in IMAGE_CORNERS:
        raise ParameterError(f"unknown image corner {corner!r} (one of {', '.join(IMAGE_CORNERS)})")
    if cam not in (0, 1):
        raise ParameterError(f"camera {cam} must be 0 (left) or 1 (right)")
    sx, sy = IMAGE_CORNERS[corner]
    w, h = scene.rig.image_size
    bw, bh = scene.board.size_mm
    sq = scene.board.square_mm
    Ka, Da, Ra, Ta = scene._camera(cam)
    zw, zh = zone_px
    for _ in range(tries):
        dist = rng.uniform(*distance_mm)
        m = rng.uniform(-0.3, 0.5, 2) * sq * Ka[0, 0] / dist  # board corner offset inside, px
        tu = m[0] if sx == 0 else w - 1 - m[0]
        tv = m[1] if sy == 0 else h - 1 - m[1]
        anchor = np.array([0.0 if sx == 0 else bw, 0.0 if sy == 0 else bh, 0.0])
        ray = cv2.undistortPoints(np.array([[[tu, tv]]]), Ka, Da).reshape(2)
        C = Ra.T @ (np.array([ray[0], ray[1], 1.0]) * dist - Ta)
        R = _rotation(np.array([0.0, 0.0, 1.0]), math.radians(rng.uniform(-roll_deg, roll_deg)))
        phi = rng.uniform(0, 2 * math.pi)
        R = _rotation(np.array([math.cos(phi), math.sin(phi), 0.0]), math.radians(rng.uniform(*tilt_deg))) @ R
        pose = BoardPose(R, C - R @ anchor)
        if _oblique(scene, pose):
            continue
        seen = [scene.detectable_corners(pose, c, min_markers=preview_markers) for c in (0, 1)]
        common = np.intersect1d(seen[0][0], seen[1][0])
        if common.size < min_common:
            continue
        ids, uv = seen[cam]
        if both:
            uv = uv[np.isin(ids, common)]
        du = uv[:, 0] if sx == 0 else w - 1 - uv[:, 0]
        dv = uv[:, 1] if sy == 0 else h - 1 - uv[:, 1]
        if int(np.sum((du < zw) & (dv < zh))) >= need:
            return pose
    return None


class BoardFrameSource:
    """A person holding the board in front of the simulated unit: every flood-lit frame pair
    shows the board at the next pose of :func:`random_poses` (seeded).

    ``next_pair()`` renders the next view; ``render(img8, frame_index)`` is the sensor board's
    frame-source hook (projector image in, both cameras out): the projector image's mean level
    scales the flood (all-on = full flood, all-off = room light only).  ``poses`` grows as views
    are drawn (ground truth for tests).

    The person reads the guided capture's hints: :meth:`follow` hands over what is still
    missing (image corners per camera); while any is, the next pose brings board corners there
    (:func:`corner_pose`, taking the missing corners in turn), otherwise the varied sequence
    goes on.  Without hints (``follow`` never called) the poses are the varied sequence only.
    """

    def __init__(
        self,
        rig: StereoCalibration,
        seed: int = 0,
        board: BoardSpec = DEFAULT_BOARD,
        *,
        noise: float = 1.0,
        fronto_parallel: bool = False,
        batch: int = 64,
        **scene_kw: object,
    ) -> None:
        self.scene = BoardScene(rig, board, noise=noise, **scene_kw)  # type: ignore[arg-type]
        self.seed = int(seed)
        self.rng = np.random.default_rng(self.seed + 7919)
        self.fronto_parallel = fronto_parallel
        self._all = random_poses(self.scene, batch, seed=self.seed, fronto_parallel=fronto_parallel)
        self._next = 0  # index into the varied sequence
        self.poses: list[BoardPose] = []
        #: (camera, image corner, zone (w, h) px, corners needed) the person was last asked for
        self.wanted: list[tuple[int, str, tuple[float, float], int]] = []
        self._guide_rng = np.random.default_rng(self.seed + 104729)
        self._guided = 0
        #: per drawn pose: the (camera, corner) it was aimed at, None for the varied sequence
        self.aimed: list[tuple[int, str] | None] = []

    def follow(self, guidance: object) -> None:
        """Read the capture's hints (duck-typed :class:`calibration.capture.Guidance`:
        ``corners``, a list of (camera 0/1, corner name) still missing; ``zone_px``; ``need``)."""
        corners = list(getattr(guidance, "corners", []) or [])
        zone = tuple(getattr(guidance, "zone_px", (128.0, 80.0)))
        need = int(getattr(guidance, "need", 4))
        self.wanted = [(int(c), str(n), (float(zone[0]), float(zone[1])), need) for c, n in corners]

    def next_pose(self) -> BoardPose:
        if self.wanted and not self.fronto_parallel:
            cam, corner, zone, need = self.wanted[self._guided % len(self.wanted)]
            self._guided += 1
            p = corner_pose(self.scene, cam, corner, self._guide_rng, zone_px=zone, need=need)
            if p is not None:
                self.poses.append(p)
                self.aimed.append((cam, corner))
                return p
            log.info("cannot bring corners into camera %d's %s corner; next varied pose", cam, corner)
        if self._next == len(self._all):
            more = random_poses(
                self.scene,
                len(self._all),
                seed=self.seed + len(self._all),
                fronto_parallel=self.fronto_parallel,
            )
            self._all += more
        p = self._all[self._next]
        self._next += 1
        self.poses.append(p)
        self.aimed.append(None)
        return p

    def next_pair(self) -> tuple[np.ndarray, np.ndarray]:
        return self.scene.render(self.next_pose(), self.rng)

    def render(self, img8: np.ndarray, frame_index: int) -> tuple[np.ndarray, np.ndarray]:
        level = float(np.asarray(img8, np.float64).mean()) / 255.0
        flood = self.scene.flood
        try:
            self.scene.flood = flood * level
            return self.next_pair()
        finally:
            self.scene.flood = flood


def sim_frame_source(
    *, scene: str, distance_mm: float, seed: int, noise: float, rig: StereoCalibration
) -> BoardFrameSource:
    """``sim://`` frame-source factory: ``scene=charuco`` (hand-held board, varied poses) or
    ``scene=charuco_flat`` (board always square to the camera: a degenerate set)."""
    return BoardFrameSource(rig, seed=seed, noise=noise, fronto_parallel=scene == "charuco_flat")
