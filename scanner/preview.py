"""Pictures people would rather look at than read: shaded clouds and error heatmaps.

A cloud reconstructed on the left image grid (field ``pixel`` = (u, v)) is shaded by its own
surface normals (finite differences of neighbouring points, Lambertian light from upper left
of the camera) and cropped to where it has points.  With an error map (mm per left pixel) the
picture puts the shaded view beside a colour heatmap with a colour bar.
"""

from __future__ import annotations

import os
from pathlib import Path

import numpy as np

from scanner.pointcloud import PointCloud

__all__ = ["grid_points", "save_preview", "shaded_view"]


def grid_points(cloud: PointCloud, image_size: tuple[int, int]) -> np.ndarray:
    """The cloud's points on the left image grid: (H, W, 3) float32 mm, NaN where none."""
    w, h = image_size
    grid = np.full((h, w, 3), np.nan, np.float32)
    if "pixel" not in cloud.fields:
        raise ValueError("cloud has no 'pixel' field; cannot place it on the image grid")
    px = cloud.fields["pixel"].astype(np.int64)
    ok = (px[:, 0] >= 0) & (px[:, 0] < w) & (px[:, 1] >= 0) & (px[:, 1] < h)
    grid[px[ok, 1], px[ok, 0]] = cloud.points[ok]
    return grid


def shaded_view(grid: np.ndarray, light: tuple[float, float, float] = (-0.4, -0.5, -1.0)) -> np.ndarray:
    """Lambert shading of an (H, W, 3) point grid; NaN where there is no surface."""
    dx = np.full_like(grid, np.nan)
    dy = np.full_like(grid, np.nan)
    dx[:, 1:-1] = grid[:, 2:] - grid[:, :-2]
    dy[1:-1, :] = grid[2:, :] - grid[:-2, :]
    n = np.cross(dx, dy)
    norm = np.linalg.norm(n, axis=2, keepdims=True)
    with np.errstate(invalid="ignore", divide="ignore"):
        n = n / norm
    L = np.asarray(light, np.float64)
    L = L / np.linalg.norm(L)
    # cross(d/du, d/dv) points away from the camera (x right, y down); face it towards it
    shade = np.clip(-(n @ L), 0.0, 1.0)
    return 0.12 + 0.88 * shade


def _crop(mask: np.ndarray, pad: int = 12) -> tuple[slice, slice]:
    ys, xs = np.nonzero(mask)
    if len(ys) == 0:
        return slice(None), slice(None)
    return (slice(max(0, ys.min() - pad), ys.max() + pad + 1),
            slice(max(0, xs.min() - pad), xs.max() + pad + 1))


def save_preview(path: str | os.PathLike[str], cloud: PointCloud, image_size: tuple[int, int], *,
                 error_map: np.ndarray | None = None, title: str = "", caption: str = "",
                 error_range_mm: float = 0.3) -> Path:
    """Write a PNG: shaded view of ``cloud`` (and the signed error map in mm, if given)."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    path = Path(path)
    grid = grid_points(cloud, image_size)
    shade = shaded_view(grid)
    rows, cols = _crop(np.isfinite(grid[..., 2]))
    ncols = 2 if error_map is not None else 1
    fig, axes = plt.subplots(1, ncols, figsize=(6.2 * ncols, 6.4), dpi=110, squeeze=False)
    ax = axes[0, 0]
    ax.imshow(np.ma.masked_invalid(shade[rows, cols]), cmap="gray", vmin=0, vmax=1,
              interpolation="nearest")
    ax.set_title(f"shaded cloud ({len(cloud):,} points)")
    ax.set_axis_off()
    if error_map is not None:
        ax = axes[0, 1]
        im = ax.imshow(np.ma.masked_invalid(error_map[rows, cols]), cmap="RdBu_r",
                       vmin=-error_range_mm, vmax=error_range_mm, interpolation="nearest")
        ax.set_title("error vs. ground truth along the ray (mm)")
        ax.set_axis_off()
        fig.colorbar(im, ax=ax, fraction=0.046, pad=0.03, label="mm (+ = too far)")
    if title:
        fig.suptitle(title, fontsize=12)
    if caption:
        fig.text(0.5, 0.02, caption, ha="center", va="bottom", fontsize=9, family="monospace")
    fig.tight_layout(rect=(0, 0.06 if caption else 0, 1, 0.95 if title else 1))
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_name(f".{path.name}.tmp.png")
    fig.savefig(tmp)
    plt.close(fig)
    os.replace(tmp, path)
    return path
