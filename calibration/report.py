"""Calibration report PNG: per-view reprojection error, coverage heatmap, rectified pair with
epipolar lines.  Drawn with matplotlib's Agg backend (no display needed)."""

from __future__ import annotations

import logging
import os
import tempfile
from pathlib import Path
from typing import TYPE_CHECKING

import cv2
import numpy as np

from calibration.solve import CalibrationResult

if TYPE_CHECKING:
    from matplotlib.axes import Axes
    from matplotlib.figure import Figure
    from matplotlib.gridspec import GridSpec

__all__ = ["write_report"]

log = logging.getLogger("scanner.calibration.report")


def _heat(views: list, cam: int, size: tuple[int, int], bins: tuple[int, int] = (20, 32)) -> np.ndarray:
    w, h = size
    pts = [(v.left if cam == 0 else v.right).corners for v in views]
    if not pts:
        return np.zeros(bins)
    p = np.concatenate(pts)
    H, _, _ = np.histogram2d(p[:, 1], p[:, 0], bins=list(bins), range=[[0, h], [0, w]])
    return H


def _error_panel(ax: Axes, result: CalibrationResult) -> None:
    """Top panel: per-view RMS reprojection error (px) of both cameras, rejected views in red."""
    names = [v["name"] for v in result.per_view]
    x = np.arange(len(names))
    el = np.array([v["rms_left_px"] for v in result.per_view], float)
    er = np.array([v["rms_right_px"] for v in result.per_view], float)
    used = np.array([v["used"] for v in result.per_view])
    ax.bar(x - 0.2, np.nan_to_num(el), 0.4, color=np.where(used, "tab:blue", "tab:red"), label="left")
    ax.bar(x + 0.2, np.nan_to_num(er), 0.4, color=np.where(used, "tab:cyan", "salmon"), label="right")
    ax.axhline(result.rms_px, color="k", ls="--", lw=1, label=f"stereo RMS {result.rms_px:.3f} px")
    for i, v in enumerate(result.per_view):
        if not v["used"]:
            ax.text(i, 0.0, "x", color="red", ha="center", va="bottom", fontsize=9)
    ax.set_xticks(x, names, rotation=90, fontsize=7)
    ax.set_ylabel("RMS reprojection error (px)")
    ax.set_title("Per-view reprojection error (red: rejected view)")
    ax.legend(fontsize=8, loc="upper right")


def _coverage_panels(fig: Figure, gs: GridSpec, result: CalibrationResult, size: tuple[int, int]) -> None:
    """Middle row: heatmap of the used corners over each camera's image (``size``: (w, h) px)."""
    for cam in (0, 1):
        a = fig.add_subplot(gs[1, cam])
        H = _heat(result.views_used, cam, size)
        im = a.imshow(H, extent=(0, size[0], size[1], 0), cmap="viridis", aspect="equal")
        a.set_title(
            f"Coverage: corners used, {'left' if cam == 0 else 'right'} camera "
            f"({int((H > 0).mean() * 100)}% of cells)"
        )
        fig.colorbar(im, ax=a, fraction=0.03)


def _rectified_panel(a: Axes, result: CalibrationResult, pair: tuple[np.ndarray, np.ndarray] | None) -> None:
    """Bottom panel: the rectified ``pair`` side by side (contrast-stretched), epipolar lines every
    40 rows and the first used view's corners mapped into the rectified images (px)."""
    calib = result.calibration
    size = calib.image_size
    rect = result.rectification
    (m1x, m1y), (m2x, m2y) = rect.maps(calib)
    if pair is not None:
        imgs = []
        for img, (mx, my) in zip(pair, ((m1x, m1y), (m2x, m2y))):
            f = np.asarray(img, np.float32)
            lo, hi = np.percentile(f, (1, 99.5))
            f = np.clip((f - lo) / max(hi - lo, 1e-6), 0, 1)
            imgs.append(cv2.remap(f, mx, my, cv2.INTER_LINEAR))
        canvas = np.concatenate(imgs, axis=1)
    else:
        canvas = np.zeros((size[1], 2 * size[0]), np.float32)
    a.imshow(canvas, cmap="gray", vmin=0, vmax=1)
    for y in range(20, size[1], 40):
        a.axhline(y, color="lime", lw=0.5, alpha=0.7)
    if result.views_used:
        v = result.views_used[0]
        ids = v.common()
        pl = cv2.undistortPoints(
            v.left.subset(ids).reshape(-1, 1, 2), calib.K1, calib.D1, R=rect.R1, P=rect.P1
        ).reshape(-1, 2)
        pr = cv2.undistortPoints(
            v.right.subset(ids).reshape(-1, 1, 2), calib.K2, calib.D2, R=rect.R2, P=rect.P2
        ).reshape(-1, 2)
        a.plot(pl[:, 0], pl[:, 1], "r+", ms=4)
        a.plot(pr[:, 0] + size[0], pr[:, 1], "r+", ms=4)
    a.set_title(
        f"Rectified pair with epipolar lines (corner row difference RMS "
        f"{result.epipolar_rms_px:.3f} px over all used views)"
    )
    a.set_axis_off()


def _header(result: CalibrationResult, title: str, truth_figures: dict[str, float] | None) -> str:
    """The figure title: views, RMS (px), focal lengths (px), baseline (mm), calibration id and,
    with ``truth_figures``, the errors against the known calibration."""
    s = result.summary()
    head = (
        f"{title}: {s['views_used']} views used, {len(s['views_rejected'])} rejected; RMS "
        f"{s['rms_px']:.3f} px; fx {s['fx1']:.2f}/{s['fx2']:.2f} px; baseline {s['baseline_mm']:.3f} mm; "
        f"calibration id {s['calibration_id']}"
    )
    if truth_figures:
        _dd = max(truth_figures["distortion_diff_max_left_px"], truth_figures["distortion_diff_max_right_px"])
        head += (
            f"\nvs truth: focal {truth_figures['focal_rel_error_max'] * 100:.4f}%, baseline "
            f"{truth_figures['baseline_rel_error'] * 100:.4f}%, distortion diff max "
            f"{_dd:.3f} px"
        )
    return head


def write_report(
    path: str | os.PathLike[str],
    result: CalibrationResult,
    pair: tuple[np.ndarray, np.ndarray] | None = None,
    *,
    title: str = "Stereo calibration",
    truth_figures: dict[str, float] | None = None,
) -> Path:
    """Write the report PNG (atomically) and return its path.

    ``pair``: one raw (left, right) view to show rectified with epipolar lines (every 40 rows)
    and the matched corners of that view; without it the panel shows corner rows only.
    ``truth_figures``: optional errors against a known calibration, printed in the header.
    """
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    size = result.calibration.image_size
    fig = plt.figure(figsize=(16, 11), dpi=90)
    gs = fig.add_gridspec(3, 2, height_ratios=[1.0, 1.0, 1.3])
    _error_panel(fig.add_subplot(gs[0, :]), result)
    _coverage_panels(fig, gs, result, size)
    _rectified_panel(fig.add_subplot(gs[2, :]), result, pair)
    fig.suptitle(_header(result, title, truth_figures), fontsize=11)
    fig.tight_layout(rect=(0, 0, 1, 0.95))
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    fd, tmp = tempfile.mkstemp(prefix=".report-", suffix=".png", dir=path.parent)
    os.close(fd)
    try:
        fig.savefig(tmp, format="png")
        os.replace(tmp, path)
    except BaseException:
        Path(tmp).unlink(missing_ok=True)
        raise
    finally:
        plt.close(fig)
    return path
