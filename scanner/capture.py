"""Capture folders: what a scan leaves on disk and what ``scanner reconstruct`` reads.

Layout (docs/formats.md)::

    capture.json       {"format": "sl-capture", "version": 1, "sequence": {...},
                        "bit_depth": 10, "cameras": ["left", "right"], "frames": N, ...}
    calibration.yaml   stereo calibration (scanner.calib)
    left/000.png ...   grayscale PNG per frame, 8- or 16-bit; frame i under sequence frame i
    right/000.png ...

Frames are held in memory as ``uint16`` arrays of shape (frames, height, width) holding raw
sensor values in ``[0, 2**bit_depth - 1]``.  Writing is atomic: the folder is assembled under a
temporary name beside the target and renamed into place, so a reader never sees half a capture.
"""

from __future__ import annotations

import json
import os
import shutil
import tempfile
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from scanner.calib import StereoCalibration, load_calibration, save_calibration
from scanner.errors import CalibrationError, CaptureFormatError
from scanner.fsutil import apply_umask, sweep_dead_writers
from scanner.patterns import Sequence

__all__ = ["CAPTURE_FORMAT", "CAPTURE_VERSION", "Capture", "read_capture", "write_capture"]

CAPTURE_FORMAT = "sl-capture"
CAPTURE_VERSION = 1
CAMERAS = ("left", "right")


@dataclass
class Capture:
    """One structured-light capture: both cameras' frames under one sequence.

    ``left``/``right``: uint16 (frames, height, width) raw values; ``bit_depth``: ADC bits of the
    raw values (8..16); ``metadata``: extra capture.json keys (device serial, timestamps, ...).
    """

    sequence: Sequence
    left: np.ndarray
    right: np.ndarray
    calibration: StereoCalibration | None
    bit_depth: int = 10
    metadata: dict[str, Any] = field(default_factory=dict)

    def __post_init__(self) -> None:
        for name in CAMERAS:
            arr = getattr(self, name)
            if not isinstance(arr, np.ndarray) or arr.ndim != 3:
                raise CaptureFormatError(f"{name} frames must be a (frames, height, width) array")
        if self.left.shape != self.right.shape:
            raise CaptureFormatError(
                f"left frames {self.left.shape} and right frames {self.right.shape} differ in size"
            )
        if self.left.shape[0] != len(self.sequence):
            raise CaptureFormatError(
                f"{self.left.shape[0]} frames per camera but the sequence has {len(self.sequence)}"
            )
        if not (1 <= int(self.bit_depth) <= 16):
            raise CaptureFormatError(f"bit_depth {self.bit_depth} must be in [1, 16]")

    @property
    def image_size(self) -> tuple[int, int]:
        """(width, height) in pixels."""
        return int(self.left.shape[2]), int(self.left.shape[1])

    def header(self) -> dict[str, Any]:
        h = dict(self.metadata)
        h.update({
            "format": CAPTURE_FORMAT,
            "version": CAPTURE_VERSION,
            "sequence": self.sequence.to_dict(),
            "bit_depth": int(self.bit_depth),
            "cameras": list(CAMERAS),
            "frames": int(self.left.shape[0]),
            "image_width": self.image_size[0],
            "image_height": self.image_size[1],
        })
        return h


def write_capture(out: str | os.PathLike[str], capture: Capture, *, overwrite: bool = False,
                  extra_dirs: dict[str, Path] | None = None) -> Path:
    """Write ``capture`` as a capture folder at ``out`` atomically.

    ``extra_dirs`` maps sub-folder names (e.g. ``ground_truth``) to already-written folders to
    move into the capture before it is renamed into place.
    """
    import cv2

    out = Path(out)
    if out.exists() and not overwrite and any(out.iterdir()):
        raise CaptureFormatError(f"{out}: exists and is not empty (use overwrite)")
    out.parent.mkdir(parents=True, exist_ok=True)
    for f in capture.sequence.frames:
        _plain_name(f["image"], "sequence")
    # the temporary is named after this process, so the next writer can tell it from a live one
    sweep_dead_writers(out.parent, f".{out.name}.")
    tmp = Path(tempfile.mkdtemp(prefix=f".{out.name}.{os.getpid()}.", dir=out.parent))
    try:
        depth16 = capture.bit_depth > 8
        for cam in CAMERAS:
            frames = getattr(capture, cam)
            (tmp / cam).mkdir()
            vmax = (1 << capture.bit_depth) - 1
            if frames.size and int(frames.max()) > vmax:
                raise CaptureFormatError(f"{cam} frames hold values above 2**bit_depth - 1 = {vmax}")
            for i, f in enumerate(capture.sequence.frames):
                img = frames[i].astype(np.uint16 if depth16 else np.uint8, copy=False)
                if not cv2.imwrite(str(tmp / cam / f["image"]), img, [cv2.IMWRITE_PNG_COMPRESSION, 1]):
                    raise OSError(f"cannot write {cam}/{f['image']}")
        if capture.calibration is not None:
            save_calibration(capture.calibration, tmp / "calibration.yaml")
        for name, src in (extra_dirs or {}).items():
            shutil.move(str(src), str(tmp / name))
        (tmp / "capture.json").write_text(json.dumps(capture.header(), indent=2) + "\n")
        apply_umask(tmp)  # mkdtemp makes 0700: the folder gets the user's mode like any tool's
        if out.exists():
            shutil.rmtree(out)
        os.replace(tmp, out)
    except BaseException:
        shutil.rmtree(tmp, ignore_errors=True)
        raise
    return out


_PNG_SIGNATURE = b"\x89PNG\r\n\x1a\n"
_PNG_END = b"\x00\x00\x00\x00IEND\xaeB`\x82"


def _plain_name(name: object, where: str) -> str:
    """``name`` if it is a plain file name inside the camera folder, else CaptureFormatError."""
    if (not isinstance(name, str) or not name or name != Path(name).name or "\\" in name
            or name.startswith(".") or "\x00" in name):
        raise CaptureFormatError(f"{where}: frame image {str(name)[:80]!r} must be a plain file name "
                                 "inside the camera folder (no folders, no leading dot)")
    return name


def _check_png_complete(fp: Path) -> None:
    """A PNG must start with the signature and end with the IEND chunk (else: truncated)."""
    try:
        with open(fp, "rb") as fh:
            head = fh.read(8)
            fh.seek(max(fp.stat().st_size - 12, 0))
            tail = fh.read(12)
    except OSError as exc:
        raise CaptureFormatError(f"{fp}: cannot read ({exc.strerror})") from exc
    if head != _PNG_SIGNATURE:
        raise CaptureFormatError(f"{fp}: not a PNG file")
    if tail != _PNG_END:
        raise CaptureFormatError(f"{fp}: truncated PNG (no IEND chunk at the end)")


def read_capture(path: str | os.PathLike[str], *, calibration: StereoCalibration | None = None,
                 require_calibration: bool = True) -> Capture:
    """Read and validate a capture folder; every defect raises a ``ScannerError`` naming it."""
    import cv2

    path = Path(path)
    if not path.is_dir():
        raise CaptureFormatError(f"{path}: capture folder not found")
    cj = path / "capture.json"
    try:
        header = json.loads(cj.read_text())
    except FileNotFoundError as exc:
        raise CaptureFormatError(f"{cj}: missing") from exc
    except (OSError, UnicodeDecodeError, json.JSONDecodeError) as exc:
        raise CaptureFormatError(f"{cj}: not valid JSON ({exc})") from exc
    if not isinstance(header, dict):
        raise CaptureFormatError(f"{cj}: not a JSON object")
    if header.get("format") != CAPTURE_FORMAT:
        raise CaptureFormatError(f"{cj}: format is {header.get('format')!r}, expected {CAPTURE_FORMAT!r}")
    if header.get("version") != CAPTURE_VERSION:
        raise CaptureFormatError(f"{cj}: unsupported version {header.get('version')!r}")
    if "sequence" not in header:
        raise CaptureFormatError(f"{cj}: missing key 'sequence'")
    seq = Sequence.from_dict(header["sequence"], source=f"{cj} key 'sequence'")
    bit_depth = header.get("bit_depth")
    if not isinstance(bit_depth, int) or not (1 <= bit_depth <= 16):
        raise CaptureFormatError(f"{cj}: bit_depth {bit_depth!r} must be an integer in [1, 16]")
    cams = header.get("cameras", list(CAMERAS))
    if list(cams) != list(CAMERAS):
        raise CaptureFormatError(f"{cj}: cameras {cams!r}, expected {list(CAMERAS)!r}")
    nframes = header.get("frames", len(seq))
    if nframes != len(seq):
        raise CaptureFormatError(f"{cj}: frames={nframes!r} but the sequence lists {len(seq)} frames")
    stacks: dict[str, np.ndarray] = {}
    shape: tuple[int, int] | None = None
    for cam in CAMERAS:
        folder = path / cam
        if not folder.is_dir():
            raise CaptureFormatError(f"{folder}: camera folder missing")
        names = {_plain_name(f["image"], str(cj)) for f in seq.frames}
        extra = sorted(p.name for p in folder.glob("*.png") if p.name not in names)
        missing = [(i, f["image"]) for i, f in enumerate(seq.frames) if not (folder / f["image"]).is_file()]
        if missing:
            i, name = missing[0]
            more = f" ({len(missing)} frames missing)" if len(missing) > 1 else ""
            also = f"; frames not in the sequence: {', '.join(extra[:5])}" if extra else ""
            raise CaptureFormatError(f"{folder / name}: frame {i} missing{more}{also}")
        if extra:
            raise CaptureFormatError(f"{folder}: frames not in the sequence: {', '.join(extra[:5])}")
        stack: np.ndarray | None = None
        for i, f in enumerate(seq.frames):
            fp = folder / f["image"]
            if fp.stat().st_size == 0:
                raise CaptureFormatError(f"{fp}: empty file")
            _check_png_complete(fp)  # before libpng, which prints its own line on a truncated file
            img = cv2.imread(str(fp), cv2.IMREAD_UNCHANGED)
            if img is None:
                raise CaptureFormatError(f"{fp}: not a readable PNG")
            if img.ndim != 2:
                raise CaptureFormatError(f"{fp}: not a single-channel grayscale image")
            if img.dtype == np.uint8:
                if bit_depth > 8:
                    raise CaptureFormatError(
                        f"{fp}: 8-bit PNG cannot hold bit_depth={bit_depth} raw values"
                    )
            elif img.dtype == np.uint16:
                vmax = (1 << bit_depth) - 1
                if int(img.max()) > vmax:
                    raise CaptureFormatError(f"{fp}: value {int(img.max())} above 2**bit_depth - 1 = {vmax}")
            else:
                raise CaptureFormatError(f"{fp}: unsupported pixel type {img.dtype}")
            if shape is None:
                shape = img.shape
            elif img.shape != shape:
                raise CaptureFormatError(
                    f"{fp}: size {img.shape[1]}x{img.shape[0]} differs from {shape[1]}x{shape[0]}"
                )
            if stack is None:
                stack = np.empty((len(seq), *img.shape), np.uint16)
            stack[i] = img
        assert stack is not None
        stacks[cam] = stack
    calib = calibration
    if calib is None:
        cy = path / "calibration.yaml"
        if cy.exists():
            calib = load_calibration(cy)
        elif require_calibration:
            raise CalibrationError(f"{cy}: missing (pass a calibration file)")
    if calib is not None and shape is not None and (calib.image_height, calib.image_width) != shape:
        raise CalibrationError(
            f"calibration is for {calib.image_width}x{calib.image_height} images, "
            f"the capture's are {shape[1]}x{shape[0]}"
        )
    meta = {k: v for k, v in header.items()
            if k not in ("format", "version", "sequence", "bit_depth", "cameras", "frames")}
    return Capture(seq, stacks["left"], stacks["right"], calib, bit_depth, meta)
