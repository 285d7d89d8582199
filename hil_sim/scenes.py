"""Simulated scenes: a procedural synthetic head and metrology artefacts.

Frames and units
----------------
Everything is in millimetres in the LEFT camera's optical frame (OpenCV convention: x right,
y down, z forward).  Every scene is placed at ``distance_mm`` along the left camera's optical
axis (the z axis), which keeps it roughly centred in both views of the default rig (the right
camera is toed in towards the left axis):

``head``      head centre on the z axis, frontmost point (normally the nose tip) at z = distance
``plane``     plane centre at (0, 0, distance), optionally tilted about x and y
``sphere``    sphere front pole at (0, 0, distance), centre at distance + radius
``ball_bar``  two spheres, centres ``spacing_mm`` apart along x (optionally tilted), front poles
              at z = distance
``step``      a near plane (x > 0) at z = distance and a far plane (x < 0) ``height_mm`` behind
              it, joined by a riser at x = 0 (the near plane shadows and hides a band of the
              far one from the projector and the right camera)

Scene API (what the renderer uses)
----------------------------------
A :class:`Scene` is a list of :class:`Primitive` objects plus JSON-able ``geometry`` (the exact
ground truth used by metrology) and ``params``.  ``Scene.cast(origins, dirs)`` returns the
closest :class:`Hits` (distance ``t`` along unit rays, unit normal, per-hit albedo in [0, 1] and a
material flag ``skin``: subsurface-scattering skin vs. matte).  ``Scene.occluded(origins, dirs,
tmax)`` is the shadow/visibility query.  Analytic primitives (:class:`Sphere`, :class:`Rect`)
intersect in float64, so metrology ground truth is exact; the head is a fine triangle mesh
(:class:`MeshPrimitive`) cast with open3d's ``RaycastingScene``: the mesh *is* the ground truth.

Extension point: textured planes (e.g. a ChArUco board)
-------------------------------------------------------
:class:`TexturedRect` is a :class:`Rect` whose albedo comes from an image (``texture``, float
albedo in [0, 1], row 0 at the rect's -v edge, ``texel_mm`` per texel) sampled bilinearly at the
hit's in-plane coordinates, prefiltered to the pixel footprint (``footprint_mm`` passed by the
renderer: pixel angle x distance / cos(incidence)) so sharp board edges do not alias.  A ChArUco
scene is then::

    board = cv2.aruco.CharucoBoard(...).generateImage((w_px, h_px))   # 0..255
    rect = TexturedRect(center=c, axes=R,                 # R columns: u axis, v axis, normal
                        size_mm=(w_px * texel, h_px * texel), texture=0.05 + 0.8 * board / 255,
                        texel_mm=texel)
    scene = Scene("charuco", [rect], params={...}, geometry={..., **rect.geometry()})

and can be registered for :func:`make_scene` with :func:`register_scene` (a factory
``f(distance_mm, seed, **params) -> Scene``).  Any other primitive only has to implement
:meth:`Primitive.intersect` (and :meth:`Primitive.geometry`).
"""

from __future__ import annotations

import logging
import math
from collections.abc import Callable
from dataclasses import dataclass, field
from typing import Any

import numpy as np

from scanner.errors import ParameterError

__all__ = [
    "SCENE_NAMES",
    "Hits",
    "MeshPrimitive",
    "Primitive",
    "Rect",
    "Scene",
    "Sphere",
    "TexturedRect",
    "make_scene",
    "register_scene",
    "rotation_xyz",
]

log = logging.getLogger("hil_sim.scenes")

MIN_DISTANCE_MM = 150.0
MAX_DISTANCE_MM = 1500.0
SKIN_ALBEDO = 0.5
MATTE_ALBEDO = 0.8


def rotation_xyz(rx_deg: float = 0.0, ry_deg: float = 0.0, rz_deg: float = 0.0) -> np.ndarray:
    """Rotation matrix R = Rz @ Ry @ Rx (angles in degrees, about the camera axes)."""
    ax, ay, az = (math.radians(a) for a in (rx_deg, ry_deg, rz_deg))
    Rx = np.array([[1, 0, 0], [0, math.cos(ax), -math.sin(ax)], [0, math.sin(ax), math.cos(ax)]])
    Ry = np.array([[math.cos(ay), 0, math.sin(ay)], [0, 1, 0], [-math.sin(ay), 0, math.cos(ay)]])
    Rz = np.array([[math.cos(az), -math.sin(az), 0], [math.sin(az), math.cos(az), 0], [0, 0, 1]])
    return Rz @ Ry @ Rx


@dataclass
class Hits:
    """Closest hits of N rays.  ``t``: mm along the unit ray (inf = miss); ``normal``: (N, 3) unit
    surface normal facing the ray origin; ``albedo``: (N,) float32 in [0, 1]; ``skin``: (N,) bool
    (subsurface-scattering material); ``part``: (N,) int16 index of the primitive hit (-1 = miss)."""

    t: np.ndarray
    normal: np.ndarray
    albedo: np.ndarray
    skin: np.ndarray
    part: np.ndarray

    @property
    def hit(self) -> np.ndarray:
        return np.isfinite(self.t)


class Primitive:
    """One surface of a scene.  Subclasses implement :meth:`intersect` and :meth:`geometry`."""

    skin: bool = False
    name: str = "primitive"

    def intersect(self, o: np.ndarray, d: np.ndarray, pixel_angle: np.ndarray | float = 0.0
                  ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """Closest hits with t > 0 of rays ``o + t d`` (mm, unit ``d``).

        Returns ``t`` (N,) float64 (inf = miss), outward unit ``normal`` (N, 3) and ``albedo`` (N,)
        (only meaningful where hit).  ``pixel_angle`` (rad) lets textured primitives prefilter
        their albedo to the pixel footprint.
        """
        raise NotImplementedError

    def intersect_t(self, o: np.ndarray, d: np.ndarray) -> np.ndarray:
        """Only the hit distances of :meth:`intersect` (used by shadow and visibility rays)."""
        return self.intersect(o, d)[0]

    def geometry(self) -> dict[str, Any]:
        raise NotImplementedError


class Sphere(Primitive):
    """Sphere of ``radius_mm`` about ``center`` (mm); constant albedo."""

    name = "sphere"

    def __init__(self, center: np.ndarray, radius_mm: float, albedo: float = MATTE_ALBEDO,
                 skin: bool = False) -> None:
        self.center = np.asarray(center, np.float64).reshape(3)
        self.radius = float(radius_mm)
        self.albedo = float(albedo)
        self.skin = bool(skin)

    def intersect_t(self, o, d):
        oc0 = o[:, 0] - self.center[0]
        oc1 = o[:, 1] - self.center[1]
        oc2 = o[:, 2] - self.center[2]
        b = oc0 * d[:, 0] + oc1 * d[:, 1] + oc2 * d[:, 2]
        c = oc0 * oc0 + oc1 * oc1 + oc2 * oc2 - self.radius**2
        disc = b * b - c
        sq = np.sqrt(np.maximum(disc, 0.0))
        t0 = -b - sq
        t1 = -b + sq
        eps = 1e-9
        t = np.where(t0 > eps, t0, np.where(t1 > eps, t1, np.inf))
        t[disc < 0] = np.inf
        return t

    def intersect(self, o, d, pixel_angle=0.0):
        t = self.intersect_t(o, d)
        p = o + np.where(np.isfinite(t), t, 0.0)[:, None] * d
        n = (p - self.center) / self.radius
        return t, n, np.full(len(o), self.albedo, np.float32)

    def geometry(self) -> dict[str, Any]:
        return {"type": "sphere", "center_mm": self.center.tolist(), "radius_mm": self.radius,
                "diameter_mm": 2 * self.radius}


class Rect(Primitive):
    """A finite plane patch: ``center`` (mm), ``axes`` (3x3, columns: in-plane u, in-plane v,
    normal), ``size_mm`` = (extent along u, extent along v); two-sided, constant albedo."""

    name = "rect"

    def __init__(self, center: np.ndarray, axes: np.ndarray, size_mm: tuple[float, float],
                 albedo: float = MATTE_ALBEDO, skin: bool = False) -> None:
        self.center = np.asarray(center, np.float64).reshape(3)
        self.axes = np.asarray(axes, np.float64).reshape(3, 3)
        self.size = (float(size_mm[0]), float(size_mm[1]))
        self.albedo_value = float(albedo)
        self.skin = bool(skin)

    @property
    def normal(self) -> np.ndarray:
        return self.axes[:, 2]

    @property
    def offset_mm(self) -> float:
        """``d`` of the plane equation ``normal . x = d``."""
        return float(self.normal @ self.center)

    def local(self, p: np.ndarray) -> np.ndarray:
        """In-plane coordinates (u, v) in mm of points ``p`` relative to the centre."""
        q = [p[:, k] - self.center[k] for k in range(3)]
        a = self.axes
        return np.column_stack([q[0] * a[0, 0] + q[1] * a[1, 0] + q[2] * a[2, 0],
                                q[0] * a[0, 1] + q[1] * a[1, 1] + q[2] * a[2, 1]])

    def _albedo(self, uv: np.ndarray, footprint_mm: np.ndarray) -> np.ndarray:
        return np.full(len(uv), self.albedo_value, np.float32)

    def _hit(self, o: np.ndarray, d: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        n = self.normal
        dn = d[:, 0] * n[0] + d[:, 1] * n[1] + d[:, 2] * n[2]
        on = o[:, 0] * n[0] + o[:, 1] * n[1] + o[:, 2] * n[2]
        with np.errstate(divide="ignore", invalid="ignore"):
            t = (self.offset_mm - on) / dn
        t = np.where((np.abs(dn) > 1e-12) & (t > 1e-9), t, np.inf)
        tt = np.where(np.isfinite(t), t, 0.0)
        p = o + tt[:, None] * d
        uv = self.local(p)
        inside = (np.abs(uv[:, 0]) <= self.size[0] / 2) & (np.abs(uv[:, 1]) <= self.size[1] / 2)
        t[~inside] = np.inf
        return t, dn, uv

    def intersect_t(self, o, d):
        return self._hit(o, d)[0]

    def intersect(self, o, d, pixel_angle=0.0):
        t, dn, uv = self._hit(o, d)
        normal = np.broadcast_to(self.normal, (len(o), 3)).copy()
        cos = np.maximum(np.abs(dn), 1e-3)
        fp = np.where(np.isfinite(t), t, 0.0) * np.asarray(pixel_angle, np.float64) / cos
        return t, normal, self._albedo(uv, fp)

    def geometry(self) -> dict[str, Any]:
        return {"type": "rect", "center_mm": self.center.tolist(), "normal": self.normal.tolist(),
                "offset_mm": self.offset_mm, "u_axis": self.axes[:, 0].tolist(),
                "v_axis": self.axes[:, 1].tolist(), "size_mm": list(self.size)}


class TexturedRect(Rect):
    """A :class:`Rect` with an albedo image: ``texture`` (rows along +v, columns along +u, float
    albedo in [0, 1]) of ``texel_mm`` per texel, centred on the rect.  The albedo is the texture
    box-filtered over the pixel footprint (a Gaussian of sigma = footprint / 2 on a mip stack),
    then sampled bilinearly; outside the texture the albedo is ``albedo`` (the border)."""

    name = "textured_rect"

    def __init__(self, center: np.ndarray, axes: np.ndarray, size_mm: tuple[float, float],
                 texture: np.ndarray, texel_mm: float, albedo: float = MATTE_ALBEDO) -> None:
        super().__init__(center, axes, size_mm, albedo, skin=False)
        tex = np.asarray(texture, np.float32)
        if tex.ndim != 2 or not np.all(np.isfinite(tex)):
            raise ParameterError("texture must be a finite 2-D albedo image")
        if not (texel_mm > 0):
            raise ParameterError(f"texel_mm={texel_mm} must be > 0")
        self.texel_mm = float(texel_mm)
        self._levels = [tex]  # mip stack: level k = texture blurred with sigma 2**k texels
        import cv2

        for k in range(1, 8):
            if min(tex.shape) < 2**k:
                break
            s = 0.5 * 2**k
            self._levels.append(cv2.GaussianBlur(tex, (0, 0), s, borderType=cv2.BORDER_REPLICATE))

    def _sample(self, img: np.ndarray, cu: np.ndarray, cv_: np.ndarray) -> np.ndarray:
        h, w = img.shape
        x = np.clip(cu, 0, w - 1.000001)
        y = np.clip(cv_, 0, h - 1.000001)
        x0 = np.floor(x).astype(np.int64)
        y0 = np.floor(y).astype(np.int64)
        fx = x - x0
        fy = y - y0
        a = img[y0, x0] * (1 - fx) + img[y0, x0 + 1] * fx
        b = img[y0 + 1, x0] * (1 - fx) + img[y0 + 1, x0 + 1] * fx
        return a * (1 - fy) + b * fy

    def _albedo(self, uv: np.ndarray, footprint_mm: np.ndarray) -> np.ndarray:
        h, w = self._levels[0].shape
        # texel centres at integer coordinates; texture centred on the rect
        cu = uv[:, 0] / self.texel_mm + (w - 1) / 2
        cv_ = uv[:, 1] / self.texel_mm + (h - 1) / 2
        inside = (cu >= -0.5) & (cu <= w - 0.5) & (cv_ >= -0.5) & (cv_ <= h - 1 + 0.5)
        fp = np.maximum(np.asarray(footprint_mm, np.float64) / self.texel_mm, 1e-6)
        lev = np.clip(np.log2(np.maximum(fp, 1.0)), 0, len(self._levels) - 1)
        l0 = np.floor(lev).astype(np.int64)
        out = np.full(len(uv), self.albedo_value, np.float64)
        for k in np.unique(l0[inside]):
            sel = inside & (l0 == k)
            fr = lev[sel] - k
            a = self._sample(self._levels[k], cu[sel], cv_[sel])
            if k + 1 < len(self._levels):
                b = self._sample(self._levels[k + 1], cu[sel], cv_[sel])
                a = a * (1 - fr) + b * fr
            out[sel] = a
        return out.astype(np.float32)

    def geometry(self) -> dict[str, Any]:
        g = super().geometry()
        g.update({"type": "textured_rect", "texel_mm": self.texel_mm,
                  "texture_shape": list(self._levels[0].shape)})
        return g


class MeshPrimitive(Primitive):
    """A triangle mesh (vertices mm, int32 triangles) with per-vertex normals and albedo,
    interpolated barycentrically at the hit; cast with open3d's RaycastingScene."""

    name = "mesh"

    def __init__(self, vertices: np.ndarray, triangles: np.ndarray, vertex_albedo: np.ndarray,
                 skin: bool = True) -> None:
        import open3d as o3d

        self.vertices = np.ascontiguousarray(vertices, np.float64)
        self.triangles = np.ascontiguousarray(triangles, np.int32)
        self.vertex_albedo = np.ascontiguousarray(vertex_albedo, np.float32)
        self.skin = bool(skin)
        self.vertex_normals = _vertex_normals(self.vertices, self.triangles)
        lo, hi = self.vertices.min(axis=0), self.vertices.max(axis=0)
        self._bcentre = (lo + hi) / 2
        self._bradius = float(np.linalg.norm(hi - lo) / 2) + 1e-3
        self._scene = o3d.t.geometry.RaycastingScene()
        self._scene.add_triangles(o3d.core.Tensor(self.vertices.astype(np.float32)),
                                  o3d.core.Tensor(self.triangles.astype(np.uint32)))

    def _candidates(self, o: np.ndarray, d: np.ndarray) -> np.ndarray:
        """Indices of the rays that meet the mesh's bounding sphere (the others miss)."""
        oc = [o[:, k] - self._bcentre[k] for k in range(3)]
        b = oc[0] * d[:, 0] + oc[1] * d[:, 1] + oc[2] * d[:, 2]
        c = oc[0] * oc[0] + oc[1] * oc[1] + oc[2] * oc[2] - self._bradius**2
        return np.flatnonzero((b * b - c >= 0) & ((b < 0) | (c < 0)))

    def _cast(self, o: np.ndarray, d: np.ndarray, idx: np.ndarray) -> dict[str, np.ndarray]:
        import open3d as o3d

        rays = np.empty((len(idx), 6), np.float32)
        rays[:, :3] = o[idx]
        rays[:, 3:] = d[idx]
        r = self._scene.cast_rays(o3d.core.Tensor(rays))
        return {k: r[k].numpy() for k in ("t_hit", "primitive_ids", "primitive_uvs")}

    def intersect_t(self, o, d):
        t = np.full(len(o), np.inf)
        idx = self._candidates(o, d)
        if len(idx):
            th = self._cast(o, d, idx)["t_hit"].astype(np.float64)
            th[~np.isfinite(th)] = np.inf
            t[idx] = th
        return t

    def intersect(self, o, d, pixel_angle=0.0):
        n = len(o)
        t = np.full(n, np.inf)
        prim = np.zeros(n, np.int64)
        bary = np.zeros((n, 2))
        idx = self._candidates(o, d)
        if len(idx):
            r = self._cast(o, d, idx)
            t[idx] = r["t_hit"]
            prim[idx] = r["primitive_ids"]
            bary[idx] = r["primitive_uvs"]
        hit = np.isfinite(t)
        normal = np.zeros((len(o), 3))
        albedo = np.zeros(len(o), np.float32)
        if np.any(hit):
            tri = self.triangles[prim[hit]]
            u = bary[hit, 0:1]
            v = bary[hit, 1:2]
            w = 1.0 - u - v
            # open3d: p = (1-u-v) v0 + u v1 + v v2; refine t on the exact triangle plane in float64
            v0, v1, v2 = (self.vertices[tri[:, k]] for k in range(3))
            fn = np.cross(v1 - v0, v2 - v0)
            fn /= np.linalg.norm(fn, axis=1, keepdims=True)
            oh = o[hit]
            dh = d[hit]
            t[hit] = np.einsum("ij,ij->i", v0 - oh, fn) / np.einsum("ij,ij->i", dh, fn)
            nn = (w * self.vertex_normals[tri[:, 0]] + u * self.vertex_normals[tri[:, 1]]
                  + v * self.vertex_normals[tri[:, 2]])
            nn /= np.linalg.norm(nn, axis=1, keepdims=True)
            normal[hit] = nn
            albedo[hit] = (w[:, 0] * self.vertex_albedo[tri[:, 0]] + u[:, 0] * self.vertex_albedo[tri[:, 1]]
                           + v[:, 0] * self.vertex_albedo[tri[:, 2]])
        t[~hit] = np.inf
        return t, normal, albedo

    def geometry(self) -> dict[str, Any]:
        lo = self.vertices.min(axis=0)
        hi = self.vertices.max(axis=0)
        return {"type": "mesh", "vertices": len(self.vertices), "triangles": len(self.triangles),
                "bbox_min_mm": lo.tolist(), "bbox_max_mm": hi.tolist()}


def _vertex_normals(v: np.ndarray, tri: np.ndarray) -> np.ndarray:
    fn = np.cross(v[tri[:, 1]] - v[tri[:, 0]], v[tri[:, 2]] - v[tri[:, 0]])  # area-weighted
    n = np.zeros_like(v)
    for k in range(3):
        for c in range(3):
            n[:, c] += np.bincount(tri[:, k], weights=fn[:, c], minlength=len(v))
    n /= np.maximum(np.linalg.norm(n, axis=1, keepdims=True), 1e-30)
    return n


@dataclass
class Scene:
    """A set of primitives with its exact geometry (JSON-able) and generating parameters."""

    name: str
    primitives: list[Primitive]
    params: dict[str, Any] = field(default_factory=dict)
    geometry: dict[str, Any] = field(default_factory=dict)

    def cast(self, o: np.ndarray, d: np.ndarray, pixel_angle: np.ndarray | float = 0.0) -> Hits:
        """Closest hits of rays ``o + t d`` (o: (3,) or (N, 3) mm; d: (N, 3) unit)."""
        d = np.asarray(d, np.float64)
        o = np.broadcast_to(np.asarray(o, np.float64), d.shape)
        n = len(d)
        best = np.full(n, np.inf)
        normal = np.zeros((n, 3))
        albedo = np.zeros(n, np.float32)
        skin = np.zeros(n, bool)
        part = np.full(n, -1, np.int16)
        for k, prim in enumerate(self.primitives):
            t, nn, al = prim.intersect(o, d, pixel_angle)
            better = t < best
            best[better] = t[better]
            normal[better] = nn[better]
            albedo[better] = al[better]
            skin[better] = prim.skin
            part[better] = k
        # normals face the ray origin (planes are two-sided; closed surfaces already do)
        flip = np.einsum("ij,ij->i", normal, d) > 0
        normal[flip] *= -1
        return Hits(best, normal, albedo, skin, part)

    def occluded(self, o: np.ndarray, d: np.ndarray, tmax: np.ndarray) -> np.ndarray:
        """True where the segment ``o + t d``, 0 < t < tmax, hits any surface."""
        d = np.asarray(d, np.float64)
        o = np.broadcast_to(np.asarray(o, np.float64), d.shape)
        occ = np.zeros(len(d), bool)
        for prim in self.primitives:
            occ |= prim.intersect_t(o, d) < tmax
        return occ

    def to_dict(self) -> dict[str, Any]:
        return {"name": self.name, "params": _jsonable(self.params), "geometry": _jsonable(self.geometry)}


def _jsonable(x: Any) -> Any:
    if isinstance(x, dict):
        return {str(k): _jsonable(v) for k, v in x.items()}
    if isinstance(x, (list, tuple)):
        return [_jsonable(v) for v in x]
    if isinstance(x, np.ndarray):
        return _jsonable(x.tolist())
    if isinstance(x, (np.floating, float)):
        return float(x)
    if isinstance(x, (np.integer, int)) and not isinstance(x, bool):
        return int(x)
    return x


# ----------------------------------------------------------------------------------------------
# the procedural head


def _smoothstep(x: np.ndarray) -> np.ndarray:
    x = np.clip(x, 0.0, 1.0)
    return x * x * (3 - 2 * x)


def _g(x: np.ndarray, x0: float, s: float) -> np.ndarray:
    return np.exp(-0.5 * ((x - x0) / s) ** 2)


@dataclass(frozen=True)
class HeadParams:
    """Shape parameters of the synthetic head (mm, radians of face angle; see ``head_params``)."""

    half_width: float = 74.0
    top: float = 112.0
    bottom: float = 120.0
    front: float = 92.0
    back: float = 104.0
    jaw_narrowing: float = 0.22
    nose_height: float = 22.0
    nose_top: float = -0.13
    nose_tip: float = 0.24
    nose_width: float = 0.055
    eye_sep: float = 0.33
    eye_depth: float = 9.0
    brow: float = 4.5
    cheek: float = 6.0
    lip: float = 5.0
    mouth_v: float = 0.445
    chin: float = 7.0
    ear: float = 16.0
    forehead: float = 3.0
    skin_albedo: float = SKIN_ALBEDO
    yaw_deg: float = 0.0
    pitch_deg: float = 0.0
    roll_deg: float = 0.0
    bumps: tuple[tuple[float, float, float, float], ...] = ()  # (u, v, sigma, amplitude mm)
    albedo_bumps: tuple[tuple[float, float, float, float], ...] = ()  # (u, v, sigma, delta albedo)


def head_params(seed: int, **overrides: Any) -> HeadParams:
    """Seeded head shape: every seed gives a visibly different adult head; ``overrides`` fix
    any :class:`HeadParams` field (e.g. ``nose_height=25``)."""
    rng = np.random.default_rng([int(seed), 0x4EAD])
    s = rng.normal(1.0, 0.035)
    p: dict[str, Any] = {
        "half_width": 74.0 * s * rng.normal(1, 0.04),
        "top": 112.0 * s * rng.normal(1, 0.03),
        "bottom": 120.0 * s * rng.normal(1, 0.04),
        "front": 92.0 * s * rng.normal(1, 0.03),
        "back": 104.0 * s * rng.normal(1, 0.04),
        "jaw_narrowing": float(np.clip(rng.normal(0.22, 0.05), 0.08, 0.35)),
        "nose_height": float(np.clip(rng.normal(22.0, 3.0), 14.0, 30.0)),
        "nose_top": rng.normal(-0.13, 0.015),
        "nose_tip": rng.normal(0.24, 0.02),
        "nose_width": float(np.clip(rng.normal(0.055, 0.008), 0.04, 0.075)),
        "eye_sep": rng.normal(0.33, 0.02),
        "eye_depth": float(np.clip(rng.normal(9.0, 1.5), 5.0, 13.0)),
        "brow": float(np.clip(rng.normal(4.5, 1.2), 1.5, 8.0)),
        "cheek": float(np.clip(rng.normal(6.0, 1.5), 2.0, 10.0)),
        "lip": float(np.clip(rng.normal(5.0, 1.0), 2.5, 8.0)),
        "mouth_v": rng.normal(0.445, 0.02),
        "chin": float(np.clip(rng.normal(7.0, 2.0), 2.0, 12.0)),
        "ear": float(np.clip(rng.normal(16.0, 2.5), 9.0, 22.0)),
        "forehead": rng.normal(3.0, 1.5),
        "skin_albedo": float(np.clip(rng.normal(0.50, 0.025), 0.45, 0.55)),
        "yaw_deg": rng.uniform(-5, 5),
        "pitch_deg": rng.uniform(-3, 3),
        "roll_deg": rng.uniform(-2, 2),
        "bumps": tuple((rng.uniform(-1.2, 1.2), rng.uniform(-0.9, 0.9), rng.uniform(0.15, 0.45),
                        rng.normal(0, 1.2)) for _ in range(14)),
        "albedo_bumps": tuple((rng.uniform(-1.0, 1.0), rng.uniform(-0.8, 0.8), rng.uniform(0.1, 0.4),
                               rng.normal(0, 0.015)) for _ in range(10)),
    }
    p = {k: (float(v) if isinstance(v, (float, np.floating)) else v) for k, v in p.items()}
    known = set(HeadParams.__dataclass_fields__)
    bad = sorted(set(overrides) - known)
    if bad:
        raise ParameterError(f"unknown head parameter(s) {', '.join(bad)} "
                             f"(known: {', '.join(sorted(known))})")
    p.update(overrides)
    hp = HeadParams(**p)
    for name in ("half_width", "top", "bottom", "front", "back"):
        v = getattr(hp, name)
        if not (40.0 <= v <= 200.0):
            raise ParameterError(f"head {name}={v} mm is not an adult head size (40..200 mm)")
    return hp


def head_radius(hp: HeadParams, dirs: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Radius (mm) of the head along unit directions (head frame: x right, y down, z back, face
    towards -z) and the albedo there."""
    dx, dy, dz = dirs[:, 0], dirs[:, 1], dirs[:, 2]
    u = np.arctan2(dx, -dz)  # yaw angle, 0 = face centre, +-pi/2 = ears
    v = np.arcsin(np.clip(dy, -1, 1))  # pitch angle, down positive
    jaw = _smoothstep((v - 0.15) / 0.75) * _smoothstep((0.6 - dz) / 0.8)
    ax = hp.half_width * (1 - hp.jaw_narrowing * jaw)
    ay = np.where(dy < 0, hp.top, hp.bottom)
    az = np.where(dz < 0, hp.front, hp.back)
    # a super-ellipsoid: rounder (boxier) cranium above, an ellipsoid below
    pw = 2.0 + 0.5 * _smoothstep(-dy / 0.6)
    r = (np.abs(dx / ax) ** pw + np.abs(dy / ay) ** pw + np.abs(dz / az) ** pw) ** (-1.0 / pw)
    front = np.clip(-dz * 1.6, 0, 1)  # 1 on the face, 0 behind the temples
    au = np.abs(u)
    # forehead bulge and brow ridge
    r += hp.forehead * _g(u, 0, 0.5) * _g(v, -0.45, 0.3) * front
    r += hp.brow * np.exp(-0.5 * (u / 0.45) ** 4) * _g(v, -0.2, 0.05) * front
    # eye sockets with the eyeball / lids inside
    for sgn in (-1, 1):
        r -= hp.eye_depth * _g(u, sgn * hp.eye_sep, 0.13) * _g(v, -0.07, 0.085)
        r += 0.45 * hp.eye_depth * _g(u, sgn * hp.eye_sep, 0.085) * _g(v, -0.06, 0.05)
    # nose: a ridge from the nasion to the tip, widening downwards, with alae
    t = np.clip((v - hp.nose_top) / (hp.nose_tip - hp.nose_top), 0, 1)
    h = 4.0 + (hp.nose_height - 4.0) * t**1.3
    fade = _g(np.minimum(v - hp.nose_top, 0), 0, 0.04) * _g(np.maximum(v - hp.nose_tip, 0), 0, 0.03)
    su = hp.nose_width * (1 + 0.9 * t)
    r += h * fade * _g(u, 0, su)
    r += 3.0 * _g(u, 0, 0.06) * _g(v, hp.nose_tip - 0.01, 0.04)
    for sgn in (-1, 1):
        r += 6.0 * _g(u, sgn * 0.11, 0.05) * _g(v, hp.nose_tip + 0.02, 0.04)
    # cheeks
    for sgn in (-1, 1):
        r += hp.cheek * _g(u, sgn * 0.45, 0.16) * _g(v, 0.1, 0.12)
        r -= 2.0 * _g(u, sgn * 0.45, 0.15) * _g(v, 0.35, 0.1)
    # lips, mouth line, chin
    m = hp.mouth_v
    r += hp.lip * _g(u, 0, 0.17) * _g(v, m - 0.045, 0.035)
    r += hp.lip * _g(u, 0, 0.15) * _g(v, m + 0.045, 0.035)
    r -= 2.5 * _g(u, 0, 0.2) * _g(v, m, 0.012)
    r -= 2.0 * _g(u, 0, 0.15) * _g(v, m + 0.125, 0.03)
    r += hp.chin * _g(u, 0, 0.16) * _g(v, m + 0.215, 0.07)
    # ears (flat-topped in height)
    ear = hp.ear * _g(au, 1.55, 0.09) * np.exp(-0.5 * ((v - 0.02) / 0.2) ** 4)
    r += ear
    for (bu, bv, bs, ba) in hp.bumps:
        r += ba * _g(u, bu, bs) * _g(v, bv, bs)
    # albedo: skin with darker brows and lips and a little low-frequency variation
    al = np.full(len(dirs), hp.skin_albedo)
    for sgn in (-1, 1):
        al -= 0.16 * _g(u, sgn * 0.3, 0.11) * _g(v, -0.215, 0.028) * front
    lips = _g(u, 0, 0.15) * (_g(v, m - 0.04, 0.03) + _g(v, m + 0.04, 0.03))
    al -= 0.07 * np.clip(lips, 0, 1)
    for (bu, bv, bs, ba) in hp.albedo_bumps:
        al += ba * _g(u, bu, bs) * _g(v, bv, bs)
    return r, np.clip(al, 0.05, 0.95)


def _latlong_mesh(n_lon: int, n_lat: int) -> tuple[np.ndarray, np.ndarray]:
    """Unit directions on a lat-long grid (poles on +-y) and its triangles (poles included)."""
    lat = np.linspace(-math.pi / 2, math.pi / 2, n_lat + 1)[1:-1]  # no pole rows
    lon = np.linspace(-math.pi, math.pi, n_lon, endpoint=False)
    LA, LO = np.meshgrid(lat, lon, indexing="ij")
    # yaw measured from -z (the face): x = cos(lat) sin(lon), z = -cos(lat) cos(lon)
    d = np.stack([np.cos(LA) * np.sin(LO), np.sin(LA), -np.cos(LA) * np.cos(LO)], -1).reshape(-1, 3)
    d = np.vstack([d, [[0, -1, 0], [0, 1, 0]]])
    top, bot = len(d) - 2, len(d) - 1
    rows = n_lat - 1
    idx = np.arange(rows * n_lon).reshape(rows, n_lon)
    a = idx[:-1, :]
    b = idx[:-1, np.r_[1:n_lon, 0]]
    c = idx[1:, :]
    e = idx[1:, np.r_[1:n_lon, 0]]
    tris = [np.stack([a, c, b], -1).reshape(-1, 3), np.stack([b, c, e], -1).reshape(-1, 3)]
    first, last = idx[0], idx[-1]
    nxt = np.r_[1:n_lon, 0]
    tris.append(np.stack([np.full(n_lon, top), first, first[nxt]], -1))
    tris.append(np.stack([np.full(n_lon, bot), last[nxt], last], -1))
    return d, np.vstack(tris).astype(np.int32)


_HEAD_CACHE: dict[Any, Scene] = {}


def make_head(distance_mm: float, seed: int = 1, resolution: int = 1024, **params: Any) -> Scene:
    """The procedural synthetic head (see module docstring for placement).  The last two heads
    built are kept (their mesh and ray-casting structure are the costly part).  A pose
    (``yaw``, ``pitch``, ``shift``, ``backdrop``: :mod:`hil_sim.session`) turns the head about
    its neck in front of a static backdrop."""
    if any(k in params for k in ("yaw", "pitch", "shift", "backdrop", "filler")):
        from hil_sim.session import posed_head

        return posed_head(distance_mm, seed, resolution, **params)
    try:
        key = (float(distance_mm), int(seed), int(resolution), tuple(sorted(params.items())))
        hash(key)
    except TypeError:
        key = None
    if key is not None and key in _HEAD_CACHE:
        return _HEAD_CACHE[key]
    scene = _make_head(distance_mm, seed, resolution, **params)
    if key is not None:
        if len(_HEAD_CACHE) >= 2:
            _HEAD_CACHE.pop(next(iter(_HEAD_CACHE)))
        _HEAD_CACHE[key] = scene
    return scene


def _make_head(distance_mm: float, seed: int, resolution: int, **params: Any) -> Scene:
    if not (128 <= int(resolution) <= 4096):
        raise ParameterError(f"head mesh resolution {resolution} must be in [128, 4096]")
    hp = head_params(seed, **params)
    dirs, tris = _latlong_mesh(int(resolution), int(resolution) // 2)
    r, albedo = head_radius(hp, dirs)
    # outward-facing orientation check: triangles must wind counter-clockwise seen from outside
    local = dirs * r[:, None]
    R = rotation_xyz(hp.pitch_deg, hp.yaw_deg, hp.roll_deg)
    pts = local @ R.T
    zmin = float(pts[:, 2].min())
    offset = np.array([0.0, 0.0, float(distance_mm) - zmin])
    verts = pts + offset
    v0, v1, v2 = (verts[tris[:, k]] for k in range(3))
    fn = np.cross(v1 - v0, v2 - v0)
    if float(np.einsum("ij,ij->", fn, v0 - offset)) < 0:
        tris = tris[:, [0, 2, 1]]
    mesh = MeshPrimitive(verts, tris, albedo.astype(np.float32), skin=True)
    tip = verts[int(np.argmin(verts[:, 2]))]
    geometry = {"type": "head", "center_mm": offset.tolist(), "rotation": R.tolist(),
                "front_point_mm": tip.tolist(), "mesh": mesh.geometry(),
                "width_mm": float(np.ptp(verts[:, 0])), "height_mm": float(np.ptp(verts[:, 1])),
                "depth_mm": float(np.ptp(verts[:, 2]))}
    hpd = {k: getattr(hp, k) for k in HeadParams.__dataclass_fields__}
    return Scene("head", [mesh], {"distance_mm": float(distance_mm), "seed": int(seed),
                                  "resolution": int(resolution), **hpd}, geometry)


# ----------------------------------------------------------------------------------------------
# artefacts


def _pos(name: str, v: float, lo: float, hi: float, unit: str = "mm") -> float:
    v = float(v)
    if not (math.isfinite(v) and lo <= v <= hi):
        raise ParameterError(f"{name}={v} {unit} is out of range [{lo}, {hi}]")
    return v


def _material(material: str) -> bool:
    if material not in ("matte", "skin"):
        raise ParameterError(f"material {material!r} must be 'matte' or 'skin'")
    return material == "skin"


def make_plane(distance_mm: float, seed: int = 1, tilt_x_deg: float = 0.0, tilt_y_deg: float = 0.0,
               width_mm: float = 700.0, height_mm: float = 500.0, albedo: float = MATTE_ALBEDO,
               material: str = "matte") -> Scene:
    """A plane (matte by default; ``material="skin"`` for subsurface scattering) centred on the
    optical axis at ``distance_mm``, tilted about x then y."""
    _pos("tilt_x_deg", tilt_x_deg, -75, 75, "deg")
    _pos("tilt_y_deg", tilt_y_deg, -75, 75, "deg")
    _pos("width_mm", width_mm, 1, 5000)
    _pos("height_mm", height_mm, 1, 5000)
    _pos("albedo", albedo, 0.01, 1.0, "")
    axes = rotation_xyz(tilt_x_deg, tilt_y_deg, 0.0)
    rect = Rect(np.array([0.0, 0.0, distance_mm]), axes, (width_mm, height_mm), albedo, _material(material))
    g = {"type": "plane", "normal": rect.normal.tolist(), "offset_mm": rect.offset_mm,
         "center_mm": rect.center.tolist(), "size_mm": [width_mm, height_mm]}
    return Scene("plane", [rect], {"distance_mm": distance_mm, "seed": seed, "tilt_x_deg": tilt_x_deg,
                                   "tilt_y_deg": tilt_y_deg, "width_mm": width_mm,
                                   "height_mm": height_mm, "albedo": albedo, "material": material}, g)


def make_sphere(distance_mm: float, seed: int = 1, radius_mm: float = 20.0, albedo: float = MATTE_ALBEDO,
                offset_x_mm: float = 0.0, offset_y_mm: float = 0.0, material: str = "matte") -> Scene:
    """A matte sphere whose front pole is at ``distance_mm`` on the axis (shifted by offsets)."""
    _pos("radius_mm", radius_mm, 1, 300)
    _pos("albedo", albedo, 0.01, 1.0, "")
    c = np.array([offset_x_mm, offset_y_mm, distance_mm + radius_mm])
    s = Sphere(c, radius_mm, albedo, _material(material))
    return Scene("sphere", [s], {"distance_mm": distance_mm, "seed": seed, "radius_mm": radius_mm,
                                 "albedo": albedo, "offset_x_mm": offset_x_mm,
                                 "offset_y_mm": offset_y_mm, "material": material}, s.geometry())


def make_ball_bar(distance_mm: float, seed: int = 1, radius_mm: float = 15.0, spacing_mm: float = 120.0,
                  tilt_z_deg: float = 0.0, tilt_y_deg: float = 0.0, albedo: float = MATTE_ALBEDO) -> Scene:
    """Two matte spheres ``spacing_mm`` apart (centre to centre), bar along x rotated by
    ``tilt_z_deg`` (in the image plane) and ``tilt_y_deg`` (in depth), midpoint on the axis."""
    _pos("radius_mm", radius_mm, 1, 300)
    _pos("spacing_mm", spacing_mm, 2 * radius_mm + 1, 2000)
    _pos("tilt_z_deg", tilt_z_deg, -90, 90, "deg")
    _pos("tilt_y_deg", tilt_y_deg, -60, 60, "deg")
    R = rotation_xyz(0.0, tilt_y_deg, tilt_z_deg)
    half = R @ np.array([spacing_mm / 2, 0, 0])
    mid = np.array([0.0, 0.0, 0.0])
    c1, c2 = mid - half, mid + half
    zfront = min(c1[2], c2[2]) - radius_mm
    shift = np.array([0, 0, distance_mm - zfront])
    s1, s2 = Sphere(c1 + shift, radius_mm, albedo), Sphere(c2 + shift, radius_mm, albedo)
    g = {"type": "ball_bar", "centers_mm": [s1.center.tolist(), s2.center.tolist()],
         "radius_mm": radius_mm, "diameter_mm": 2 * radius_mm,
         "spacing_mm": float(np.linalg.norm(s2.center - s1.center))}
    return Scene("ball_bar", [s1, s2], {"distance_mm": distance_mm, "seed": seed, "radius_mm": radius_mm,
                                        "spacing_mm": spacing_mm, "tilt_z_deg": tilt_z_deg,
                                        "tilt_y_deg": tilt_y_deg, "albedo": albedo}, g)


def make_step(distance_mm: float, seed: int = 1, height_mm: float = 20.0, width_mm: float = 700.0,
              tall_mm: float = 500.0, albedo: float = MATTE_ALBEDO) -> Scene:
    """Two parallel fronto-parallel planes: near (x > 0) at ``distance_mm``, far (x < 0) at
    ``distance_mm + height_mm``, joined by a riser in the plane x = 0."""
    _pos("height_mm", height_mm, 0.1, 300)
    I = np.eye(3)
    w2 = width_mm / 2
    near = Rect(np.array([w2 / 2, 0, distance_mm]), I, (w2, tall_mm), albedo)
    far = Rect(np.array([-w2 / 2, 0, distance_mm + height_mm]), I, (w2, tall_mm), albedo)
    riser_axes = np.array([[0, 0, -1], [0, 1, 0], [-1, 0, 0]], np.float64).T  # u=-z, v=y, n=-x
    riser = Rect(np.array([0, 0, distance_mm + height_mm / 2]), riser_axes, (height_mm, tall_mm), albedo)
    g = {"type": "step", "height_mm": height_mm, "normal": [0.0, 0.0, 1.0],
         "near_offset_mm": distance_mm, "far_offset_mm": distance_mm + height_mm,
         "edge_x_mm": 0.0, "planes": [near.geometry(), far.geometry(), riser.geometry()]}
    return Scene("step", [near, far, riser], {"distance_mm": distance_mm, "seed": seed,
                                             "height_mm": height_mm, "width_mm": width_mm,
                                             "tall_mm": tall_mm, "albedo": albedo}, g)


_FACTORIES: dict[str, Callable[..., Scene]] = {
    "head": make_head,
    "plane": make_plane,
    "sphere": make_sphere,
    "ball_bar": make_ball_bar,
    "step": make_step,
}
SCENE_NAMES = tuple(_FACTORIES)


def register_scene(name: str, factory: Callable[..., Scene]) -> None:
    """Make ``factory(distance_mm, seed, **params) -> Scene`` available to :func:`make_scene`."""
    _FACTORIES[name] = factory


def make_scene(name: str | Scene, distance_mm: float = 350.0, seed: int = 1, **params: Any) -> Scene:
    """Build a scene by name (``head``, ``plane``, ``sphere``, ``ball_bar``, ``step`` or a
    registered one); unknown names and absurd parameters raise :class:`ParameterError`."""
    if isinstance(name, Scene):
        return name
    key = str(name).replace("-", "_")
    if key not in _FACTORIES:
        raise ParameterError(f"unknown scene {name!r} (known: {', '.join(_FACTORIES)})")
    _pos("distance_mm", distance_mm, MIN_DISTANCE_MM, MAX_DISTANCE_MM)
    if isinstance(seed, bool) or not isinstance(seed, (int, np.integer)) or seed < 0:
        raise ParameterError(f"seed {seed!r} must be a non-negative integer")
    try:
        return _FACTORIES[key](float(distance_mm), int(seed), **params)
    except TypeError as exc:
        raise ParameterError(f"scene {key!r}: bad parameter ({exc})") from exc
