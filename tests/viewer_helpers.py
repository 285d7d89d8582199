"""Shared pieces of the viewer's browser tests: headless Debian chromium through Playwright."""

from __future__ import annotations

import math
import os
import shutil
import types
from typing import Any

import numpy as np

from scanner.capture import Capture
from scanner.pointcloud import PointCloud

CHROMIUM = os.environ.get("SCANNER_CHROMIUM", "/usr/bin/chromium")
CHROMIUM_ARGS = ["--headless=new", "--no-sandbox", "--disable-gpu", "--disable-background-networking",
                 "--disable-dev-shm-usage", "--use-angle=swiftshader", "--enable-unsafe-swiftshader",
                 "--no-first-run", "--disable-extensions"]


def chromium_available() -> bool:
    return shutil.which(CHROMIUM) is not None or os.path.exists(CHROMIUM)


def dome_processor(points: int = 5000):
    """A processor making a dome of ``points`` points 400 mm away whose height follows the
    capture's marker, and a Reconstruction-like object carrying decode maps (for previews)."""

    maps: dict[tuple[int, int], Any] = {}  # per image size, made once (a real decode is per scan)

    def process(scanner: Any, capture: Capture) -> tuple[PointCloud, dict[str, Any]]:
        marker = float(capture.metadata.get("marker", 1))
        k = np.arange(points)
        ang = k * math.pi * (3 - math.sqrt(5))
        r = 60.0 * np.sqrt(k / points)
        x, y = r * np.cos(ang), r * np.sin(ang)
        z = 400.0 - np.sqrt(np.maximum(0, 70.0 ** 2 - r ** 2)) + 0.01 * marker
        pts = np.stack([x, y, z], 1).astype(np.float32)
        conf = (1 - r / 60.0).astype(np.float32)
        _n, h, w = capture.left.shape
        rec = maps.get((h, w))
        if rec is None:
            yy, xx = np.mgrid[0:h, 0:w].astype(np.float32)
            phase = (xx * 0.3).astype(np.float32)
            dec = types.SimpleNamespace(phase=phase, modulation=np.full((h, w), 50.0, np.float32),
                                        flags=(xx < 2).astype(np.uint8))
            pm = np.dstack([xx, yy, 400 + yy]).astype(np.float32)
            rec = maps[(h, w)] = types.SimpleNamespace(left_decode=dec, point_map=pm, masks={})
        return PointCloud(pts, {"confidence": conf}), {"reconstruction": rec, "marker": int(marker)}

    return process


def lit_pixels(png: bytes, background: tuple[int, int, int]) -> int:
    """Pixels of a PNG screenshot that differ from ``background`` (RGB) by more than 24 levels."""
    import cv2

    img = cv2.imdecode(np.frombuffer(png, np.uint8), cv2.IMREAD_COLOR)[..., ::-1].astype(int)
    return int(np.count_nonzero(np.abs(img - np.array(background)).max(axis=2) > 24))
