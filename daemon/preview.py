"""Preview images of a scan for live viewers (topic ``preview``, docs/stream.md).

Made on the processing thread after the scan's cloud is published, and only while someone
subscribes to ``preview`` (:meth:`daemon.publisher.Publisher.wants`), so a daemon without a
viewer does no extra work.  Images are the full-resolution arrays subsampled by an integer
``stride`` (every stride-th pixel of every stride-th row; no averaging, so raw values,
saturation and invalid pixels stay exact):

* ``left``, ``right``: uint16 raw camera values of sequence frame ``frame_index``;
* ``modulation`` (float32 DN), ``phase`` (unwrapped, rad, NaN where invalid), ``wrapped``
  (phase mod 2 pi, rad) and ``flags`` (uint8, 0 = valid; scanner.decode ``FLAG_*``) of the left
  camera, from the reconstruction's own decode (scanner.decode / the sequence's codec);
* ``depth``: z (mm, left camera optical frame) of the kept points on the left grid, NaN where none.

The ``view`` topic (published by the processing thread right after the scan's cloud, only
while someone subscribes to ``view``) is that cloud decimated for a live display: every k-th
point, at most :data:`VIEW_MAX_POINTS` (scanner.stream.encode_view), so a viewer receives
and decodes what its canvas draws, not the full cloud.

Decode maps are present only when the processor returned its
:class:`scanner.reconstruct.Reconstruction` (the default processor does).
"""

from __future__ import annotations

import math
from typing import Any

import numpy as np

from scanner.capture import Capture

__all__ = ["PREVIEW_MAX_WIDTH", "VIEW_MAX_POINTS", "preview_images"]

#: previews are subsampled to at most this many pixels across (px)
PREVIEW_MAX_WIDTH = 320
#: ``view`` clouds have at most this many points: a 640 x 420 canvas drawn with 2 x 2 px
#: splats is covered by fewer (the bring-up viewer's cloud panel)
VIEW_MAX_POINTS = 30_000


def _sub(a: np.ndarray, stride: int) -> np.ndarray:
    return np.ascontiguousarray(a[::stride, ::stride])


def _wrap(phase: np.ndarray) -> np.ndarray:
    """``phase`` mod 2 pi in [0, 2 pi] (float32, NaN kept): phase - 2 pi floor(phase / 2 pi),
    within float32 rounding of ``np.mod`` and ~30x cheaper (np.mod's float path took 0.8 ms of
    the daemon's processing thread per scan preview)."""
    two_pi = np.float32(2 * math.pi)
    with np.errstate(invalid="ignore"):
        q = np.multiply(phase, np.float32(1 / (2 * math.pi)), dtype=np.float32)
        np.floor(q, out=q)
        q *= two_pi
        np.subtract(phase, q, out=q)
        return np.clip(q, np.float32(0), two_pi, out=q)


def preview_images(capture: Capture, reconstruction: Any, frame_index: int,
                   max_width: int = PREVIEW_MAX_WIDTH) -> tuple[dict[str, np.ndarray], dict[str, Any]]:
    """(images, header keys) of one scan's preview (see module docstring).

    ``frame_index`` past the sequence's end is clamped to its last frame; the header's
    ``frame_index`` says which frame the images show.
    """
    n, h, w = capture.left.shape
    stride = max(1, math.ceil(w / max_width))
    k = min(max(0, int(frame_index)), n - 1)
    images: dict[str, np.ndarray] = {
        "left": _sub(capture.left[k], stride).astype(np.uint16, copy=False),
        "right": _sub(capture.right[k], stride).astype(np.uint16, copy=False),
    }
    dl = getattr(reconstruction, "left_decode", None)
    if dl is not None:
        phase = _sub(dl.phase, stride).astype(np.float32, copy=False)
        images["modulation"] = _sub(dl.modulation, stride).astype(np.float32, copy=False)
        images["phase"] = phase
        images["wrapped"] = _wrap(phase)
        images["flags"] = _sub(dl.flags, stride).astype(np.uint8, copy=False)
    pm = getattr(reconstruction, "point_map", None)
    masks = getattr(reconstruction, "masks", None) or {}
    if pm is not None:
        # subsampled first: the mask is applied to the preview's pixels only, not the full image
        z = _sub(pm[..., 2], stride)
        keep = masks.get("kept")
        if keep is not None:
            z = np.where(_sub(keep, stride), z, np.nan)  # a new array: the point map is not written
        images["depth"] = z.astype(np.float32, copy=False)
    meta = {"stride": stride, "frame_index": k, "frames": int(n), "image_width": int(w),
            "image_height": int(h), "bit_depth": int(capture.bit_depth)}
    return images, meta
