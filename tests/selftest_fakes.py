"""Helpers shared by the self-test tests: synthetic results (no device, no renderer)."""

from __future__ import annotations

import uuid

from scanner.selftest.result import CheckResult, SelftestResult


def make_result(serial: str = "SN-TEST-1", *, passed: bool = True, station: str = "st1",
                n_checks: int = 4) -> SelftestResult:
    checks = []
    for i in range(n_checks):
        ok = passed or i != 1
        checks.append(CheckResult(
            id=f"check_{i}", name=f"Check {i}", group="metrology" if i % 2 else "device",
            status="pass" if ok else "fail", value=0.01 * (i + 1) if i != 3 else "1.2.3",
            unit="mm" if i != 3 else "",
            limit={"min": None, "max": 0.05, "unit": "mm", "text": "<= 0.05 mm"} if i != 3 else None,
            reason=f"reason {i} ({'ok' if ok else 'too large'})",
            details={"positions": [{"distance_mm": 300.0 + 100 * i, "value": 0.01 * i}]},
            duration_s=0.25 * i))
    return SelftestResult(
        run_id=str(uuid.uuid4()), started_at="2026-12-13T01:00:00.000+00:00",
        finished_at="2026-12-13T01:02:00.000+00:00", device_url="sim://?scene=plane",
        unit={"serial": serial, "model": "sl-face-scanner", "firmware": "1.2.0", "hardware_revision": "B"},
        limits={"revision": "v1", "sha256": "ab" * 32, "version": 1, "source": "limits-v1.toml"},
        checks=checks, station=station, operator="tester", software={"version": "0.1.0"})


# ----------------------------------------------------------------------------------------------
# a fake scanner: analytic images and clouds, defects on request (no renderer, no decoder)
# ----------------------------------------------------------------------------------------------
import cv2  # noqa: E402
import numpy as np  # noqa: E402

from hil_sim.rig import default_rig  # noqa: E402
from scanner.capabilities import InterlockTest, SceneControl  # noqa: E402
from scanner.capture import Capture  # noqa: E402
from scanner.device import DeviceInfo, ScanResult  # noqa: E402
from scanner.patterns import default_pattern_set, render_frame  # noqa: E402
from scanner.pointcloud import PointCloud  # noqa: E402


def fake_geometry(kind: str, z: float) -> dict:
    """The simulator's artefact conventions (hil_sim.scenes), without the renderer."""
    if kind == "sphere":
        return {"center_mm": [0.0, 0.0, z + 20.0], "diameter_mm": 40.0}
    if kind == "ball_bar":
        return {"centers_mm": [[-60.0, 0.0, z + 15.0], [60.0, 0.0, z + 15.0]], "diameter_mm": 30.0}
    return {"normal": [0.0, 0.0, 1.0], "offset_mm": z, "center_mm": [0.0, 0.0, z], "size_mm": [700.0, 500.0]}


class FakeReconstruction:
    def __init__(self, cloud: PointCloud) -> None:
        self.cloud = cloud
        self.stats: dict = {}
        self.timings_ms: dict = {}


def _rotate_about_x(calib, mrad: float):
    R_extra, _ = cv2.Rodrigues(np.array([mrad * 1e-3, 0.0, 0.0]))
    from dataclasses import replace
    return replace(calib, R=R_extra @ calib.R, T=R_extra @ calib.T)


def scaled_rig(scale: float):
    """The simulator's rig with images (and projector) scaled by ``scale`` (fast fakes)."""
    from dataclasses import replace

    rig = default_rig()
    S = np.diag([scale, scale, 1.0])
    w, h = round(1280 * scale), round(800 * scale)
    p = rig.projector
    proj = replace(p, width=w, height=h, K=S @ p.K)
    return replace(rig, image_width=w, image_height=h, K1=S @ rig.K1, K2=S @ rig.K2, projector=proj)


class FakeScanner(SceneControl, InterlockTest):
    """Duck-typed Scanner that declares the capabilities it offers (scene control for the
    artefact stage, the interlock test): ``defects`` from {"defocus", "dead_stripe",
    "late_right", "interlock_stuck", "laser_high", "scale", "epipolar", "drops"}."""

    def __init__(self, defects=(), *, seed: int = 0, noise_mm: float = 0.005, scale: float = 0.25) -> None:
        self.url = "fake://unit"
        self.defects = set(defects)
        self.rng = np.random.default_rng(seed)
        self.noise_mm = noise_mm
        self.true_calib = scaled_rig(scale)
        self.w, self.h = self.true_calib.image_size
        self._calib = _rotate_about_x(self.true_calib, 3.0) if "epipolar" in self.defects else self.true_calib
        self.seq = default_pattern_set(self.w, self.h).sequence()
        self.scene = ("plane", 400.0)
        self.scans = 0
        self._closed = False

    # --- Scanner surface used by the self-test ---
    @property
    def info(self):
        return DeviceInfo(self.url, "fake", "FAKE001", firmware="1.2.0", hardware_revision="A")

    @property
    def calibration(self):
        return self._calib

    def status(self):
        return {"laser_current_ma": 1020.0 if "laser_high" in self.defects else 610.0,
                "temperature_c": 34.5, "interlock_closed": True, "laser_on": False}

    def interlock_test(self, timeout_s=0.5):
        if "interlock_stuck" in self.defects:
            return {"laser_was_on": True, "cut_off": False, "cutoff_ms": None, "interlock_seen_open": False}
        return {"laser_was_on": True, "cut_off": True, "cutoff_ms": 11.5, "interlock_seen_open": True}

    def set_scene(self, kind, distance_mm, **params):
        self.scene = (kind, float(distance_mm))

    def scene_geometry(self):
        return fake_geometry(*self.scene)

    def close(self):
        self._closed = True

    def __enter__(self):
        return self

    def __exit__(self, *exc):
        self.close()

    def scan(self, reconstruct=True, params=None):  # params: ReconstructParams (unused here)
        from scanner.selftest.stage import convert_scene_geometry

        self.scans += 1
        kind, z = self.scene
        geo = convert_scene_geometry(kind, fake_geometry(kind, z))
        left, right = self._images(kind, geo)
        cloud = self._cloud(kind, geo)
        cap = Capture(self.seq, left, right, self._calib, 10,
                      {"pattern_indices": {"left": list(range(len(self.seq))),
                                           "right": list(range(len(self.seq)))}})
        counters = {"usb_frames_dropped": 3 if "drops" in self.defects else 0}
        return ScanResult(self.scans, cap, FakeReconstruction(cloud), counters=counters)

    # --- synthesis ---
    def _pattern_stack(self):
        sigma = 6.0 if "defocus" in self.defects else 1.2
        out = []
        for i in range(len(self.seq)):
            img = render_frame(self.seq, i).astype(np.float32) / 255.0
            if "dead_stripe" in self.defects:
                c0 = self.w // 2
                img[int(0.375 * self.h):int(0.575 * self.h), c0:c0 + max(2, self.w // 640)] = 0.0
            out.append(cv2.GaussianBlur(img, (0, 0), sigma))
        return np.stack(out)

    def _silhouette(self, kind, geo, cam):
        h, w = self.h, self.w
        if kind == "plane":
            return np.ones((h, w), np.float32)
        c = self.true_calib
        centres = [geo["center_mm"]] if kind == "sphere" else geo["centers_mm"]
        r = geo["diameter_mm"] / 2
        mask = np.zeros((h, w), np.uint8)
        for ctr in centres:
            ctr = np.asarray(ctr, float)
            # rim points of the sphere as seen from the camera centre
            if cam == "left":
                K, D, rvec, tvec = c.K1, c.D1, np.zeros(3), np.zeros(3)
                cam_c = np.zeros(3)
            else:
                K, D = c.K2, c.D2
                rvec, _ = cv2.Rodrigues(c.R)
                tvec = c.T
                cam_c = -c.R.T @ c.T
            v = ctr - cam_c
            dist = np.linalg.norm(v)
            v /= dist
            a = np.cross(v, [0, 1, 0])
            a /= np.linalg.norm(a)
            b = np.cross(v, a)
            ang = np.linspace(0, 2 * np.pi, 180, endpoint=False)
            rr = r * np.sqrt(1 - (r / dist) ** 2)
            rim = ctr - v * (r * r / dist) + rr * (np.cos(ang)[:, None] * a + np.sin(ang)[:, None] * b)
            uv, _ = cv2.projectPoints(rim.reshape(-1, 1, 3), rvec, np.asarray(tvec, float), K, D)
            cv2.fillPoly(mask, [np.round(uv.reshape(-1, 2) * 16).astype(np.int32)], 1, cv2.LINE_AA, 4)
        return cv2.GaussianBlur(mask.astype(np.float32), (0, 0), 0.7)

    def _images(self, kind, geo):
        pat = self._pattern_stack()
        cams = {}
        for cam, shift in (("left", 0), ("right", self.w // 32)):
            sil = self._silhouette(kind, geo, cam)
            p = np.roll(pat, shift, axis=2)
            dn = 20.0 + 600.0 * p * sil[None]
            dn = dn + self.rng.normal(0, 2.0, dn.shape)
            cams[cam] = np.clip(np.rint(dn), 0, 1023).astype(np.uint16)
        if "late_right" in self.defects:
            r = cams["right"].copy()
            r[1:] = cams["right"][:-1]
            r[0] = 20
            cams["right"] = r
        return cams["left"], cams["right"]

    def _cloud(self, kind, geo):
        s = 1.003 if "scale" in self.defects else 1.0
        if kind == "plane":
            uu, vv = np.meshgrid(np.arange(self.w), np.arange(self.h))
            uv = np.column_stack([uu.ravel(), vv.ravel()]).astype(np.float64)
            c = self.true_calib
            rays = cv2.undistortPoints(uv.reshape(-1, 1, 2), c.K1, c.D1).reshape(-1, 2)
            rays = np.column_stack([rays, np.ones(len(rays))])
            n = np.asarray(geo["normal"])
            t = geo["offset_mm"] / (rays @ n)
            pts = rays * t[:, None]
            pts[:, 2] += self.rng.normal(0, self.noise_mm, len(pts))
            return PointCloud(pts * s, {"pixel": uv.astype(np.uint16)})
        centres = [geo["center_mm"]] if kind == "sphere" else geo["centers_mm"]
        r = geo["diameter_mm"] / 2
        parts = []
        for ctr in centres:
            n = 8000
            u = self.rng.uniform(np.cos(np.radians(75)), 1.0, n)
            phi = self.rng.uniform(0, 2 * np.pi, n)
            q = np.sqrt(1 - u * u)
            d = np.column_stack([q * np.cos(phi), q * np.sin(phi), -u])
            rad = r + self.rng.normal(0, self.noise_mm, n)
            parts.append(np.asarray(ctr) + d * rad[:, None])
        pts = np.vstack(parts) * s
        return PointCloud(pts, {"pixel": np.zeros((len(pts), 2), np.uint16)})


def open_fake(url, parsed, **kwargs):
    """Registry opener for ``fake://?defects=a,b`` (tests register it as a backend)."""
    defects = [d for d in parsed.params.get("defects", "").split(",") if d]
    return FakeScanner(defects)


QUICK_PLAN = {"sphere_positions_mm": [300.0, 600.0], "ball_bar_positions_mm": [450.0],
              "plane_positions_mm": [400.0, 550.0], "health_plane_mm": 400.0}
