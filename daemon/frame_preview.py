"""Camera previews of several frames per scan (topic ``preview``, docs/stream.md).

The scan preview (daemon.preview, published after processing) shows one frame per scan, so
the camera images refresh at most at the scan rate (a 120 fps unit with 18-frame sequences:
6.7 /s).  This thread adds previews of more frames of each capture, so a viewer's camera
images refresh faster than the scan rate while the daemon scans:

* the capture loop :meth:`FramePreviews.offer` s each completed capture (newest only: one slot,
  never waits; nothing at all unless someone subscribes to ``preview`` and ``preview_every``
  > 0), and the subsampling and encoding run on this thread, off the capture path;
* of a capture of ``n`` frames it publishes frames ``preview_frame + j * preview_every`` (mod
  ``n``), the chosen frame itself excluded (the scan preview carries it, with the decode maps),
  at most :data:`MAX_PER_SCAN` of them, spread over the capture's own duration and never more
  than :data:`MAX_RATE_HZ` per second; a newer capture replaces the rest of an older one.

Each message is a ``preview`` (docs/formats.md) with only ``left`` / ``right`` and
``frame_preview: true`` in its header.
"""

from __future__ import annotations

import logging
import threading
import time
from typing import Any

from daemon.preview import preview_images
from daemon.runtime import Runtime
from scanner.stream import TOPIC_PREVIEW, encode_preview

__all__ = ["MAX_PER_SCAN", "MAX_RATE_HZ", "FramePreviews", "frame_indices"]

log = logging.getLogger("scanner.daemon")

#: frame previews published per capture at most
MAX_PER_SCAN = 8
#: frame previews published per second at most (1/s)
MAX_RATE_HZ = 30.0


def frame_indices(frames: int, chosen: int, every: int) -> list[int]:
    """Sequence frames to preview for a capture of ``frames`` frames (see module docstring).

    ``chosen`` is the ``preview_frame`` parameter (clamped to the last frame like the scan
    preview), ``every`` the ``preview_every`` parameter (0: none).
    """
    if every <= 0 or frames <= 1:
        return []
    k = min(max(0, chosen), frames - 1)
    out: list[int] = []
    for j in range(1, frames):
        if j * every >= frames:
            break
        out.append((k + j * every) % frames)
    return out[:MAX_PER_SCAN]


class FramePreviews:
    """The frame-preview thread: one newest-only slot, fed by the capture loop."""

    def __init__(self, runtime: Runtime) -> None:
        self._rt = runtime
        self._cond = threading.Condition()
        self._slot: tuple[int, Any, float] | None = None  # (scan id, capture, capture duration s)
        self._last_sent = 0.0
        #: frame previews published since start (for tests and status readers)
        self.published = 0

    def wanted(self) -> bool:
        """True while frame previews are asked for: ``preview_every`` > 0 and a ``preview`` subscriber."""
        pub = self._rt.publisher
        every = int(self._rt.params.get("preview_every", 0))
        return pub is not None and every > 0 and pub.wants(TOPIC_PREVIEW)

    def offer(self, scan_id: int, capture: Any, capture_s: float) -> None:
        """Hand a completed capture over (never blocks; replaces one not yet previewed)."""
        if not self.wanted():
            return
        with self._cond:
            self._slot = (scan_id, capture, max(0.0, capture_s))
            self._cond.notify()

    def _take(self, timeout_s: float) -> tuple[int, Any, float] | None:
        with self._cond:
            if self._slot is None:
                self._cond.wait(timeout_s)
            item, self._slot = self._slot, None
            return item

    def _newer_waiting(self) -> bool:
        with self._cond:
            return self._slot is not None

    def loop(self) -> None:
        """The thread: preview each offered capture's frames, paced, until shutdown."""
        while not self._rt.shutdown.is_set():
            item = self._take(0.25)
            if item is None:
                continue
            try:
                self._publish(*item)
            except Exception:  # a preview must never cost anything else
                log.exception("scan %d: cannot make its frame previews", item[0])

    def _publish(self, scan_id: int, capture: Any, capture_s: float) -> None:
        n = int(capture.left.shape[0])
        idx = frame_indices(n, int(self._rt.params["preview_frame"]), int(self._rt.params["preview_every"]))
        if not idx:
            return
        spacing = max(1.0 / MAX_RATE_HZ, min(capture_s, 1.0) / (len(idx) + 1))
        for k in idx:
            if self._rt.shutdown.is_set() or self._newer_waiting() or not self.wanted():
                return
            wait = self._last_sent + spacing - time.monotonic()
            if wait > 0 and self._rt.shutdown.wait(wait):
                return
            images, meta = preview_images(capture, None, k)
            meta.update({"session": self._rt.session, "scan_id": scan_id, "frame_preview": True})
            pub = self._rt.publisher
            if pub is None:
                return
            pub.send(encode_preview(images, meta))
            self._last_sent = time.monotonic()
            self.published += 1
