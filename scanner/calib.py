"""The stereo calibration model and its file format (OpenCV FileStorage YAML).

Frames and units: millimetres; the left camera's optical frame is the reference (OpenCV
convention: x right, y down, z forward).  ``R``, ``T`` map left-camera coordinates to the right
camera: ``x_right = R @ x_left + T``.  The optional projector block maps the left frame to the
projector the same way: ``x_proj = R_P @ x_left + T_P``.  Intrinsics follow OpenCV (pixel
centres on integer coordinates), distortion is OpenCV's (k1 k2 p1 p2 k3 [k4 k5 k6 ...]).

The format is defined in docs/formats.md; :func:`load_calibration` validates every key.
"""

from __future__ import annotations

import hashlib
import os
from dataclasses import dataclass, field, replace
from pathlib import Path
from typing import Any

import numpy as np

from scanner.errors import CalibrationError
from scanner.fsutil import atomic_path

__all__ = [
    "CALIBRATION_FORMAT",
    "CALIBRATION_VERSION",
    "ProjectorModel",
    "StereoCalibration",
    "load_calibration",
    "save_calibration",
]

CALIBRATION_FORMAT = "sl-stereo-calibration"
CALIBRATION_VERSION = 1


def _as_matrix(name: str, value: Any, shape: tuple[int, ...]) -> np.ndarray:
    try:
        arr = np.asarray(value, dtype=np.float64)
    except (TypeError, ValueError) as exc:
        raise CalibrationError(f"calibration key {name!r} is not numeric") from exc
    if arr.size == int(np.prod(shape)) and arr.shape != shape:
        arr = arr.reshape(shape)
    if arr.shape != shape:
        raise CalibrationError(f"calibration key {name!r} has shape {arr.shape}, expected {shape}")
    if not np.all(np.isfinite(arr)):
        raise CalibrationError(f"calibration key {name!r} holds non-finite values")
    return arr


def _as_distortion(name: str, value: Any) -> np.ndarray:
    try:
        arr = np.asarray(value, dtype=np.float64).ravel()
    except (TypeError, ValueError) as exc:
        raise CalibrationError(f"calibration key {name!r} is not numeric") from exc
    if arr.size not in (4, 5, 8, 12, 14):
        raise CalibrationError(
            f"calibration key {name!r} has {arr.size} coefficients; OpenCV takes 4, 5, 8, 12 or 14"
        )
    if not np.all(np.isfinite(arr)):
        raise CalibrationError(f"calibration key {name!r} holds non-finite values")
    return arr


def _check_intrinsics(name: str, K: np.ndarray) -> None:
    if K[0, 0] <= 0 or K[1, 1] <= 0 or K[2, 2] != 1.0 or K[1, 0] != 0 or K[2, 0] != 0 or K[2, 1] != 0:
        raise CalibrationError(
            f"calibration key {name!r} is not a camera matrix (fx, fy > 0, last row 0 0 1)"
        )


def _check_rotation(name: str, R: np.ndarray) -> None:
    if not np.allclose(R @ R.T, np.eye(3), atol=1e-6) or abs(np.linalg.det(R) - 1.0) > 1e-6:
        raise CalibrationError(f"calibration key {name!r} is not a rotation matrix")


@dataclass(frozen=True)
class ProjectorModel:
    """The stripe projector as an inverse camera: pinhole ``K`` + OpenCV distortion ``D``.

    ``R``, ``T`` (mm) map left-camera coordinates into the projector frame.  ``width`` and
    ``height`` are the pattern resolution in projector pixels.
    """

    width: int
    height: int
    K: np.ndarray
    D: np.ndarray
    R: np.ndarray
    T: np.ndarray


@dataclass(frozen=True)
class StereoCalibration:
    """A validated stereo calibration (see module docstring for frames and units)."""

    image_width: int
    image_height: int
    K1: np.ndarray
    D1: np.ndarray
    K2: np.ndarray
    D2: np.ndarray
    R: np.ndarray
    T: np.ndarray
    projector: ProjectorModel | None = None
    metadata: dict[str, str] = field(default_factory=dict)

    def __post_init__(self) -> None:
        if not (16 <= int(self.image_width) <= 16384 and 16 <= int(self.image_height) <= 16384):
            raise CalibrationError(
                f"calibration image size {self.image_width}x{self.image_height} is implausible"
            )
        for name in ("K1", "K2"):
            object.__setattr__(self, name, _as_matrix(name, getattr(self, name), (3, 3)))
            _check_intrinsics(name, getattr(self, name))
        for name in ("D1", "D2"):
            object.__setattr__(self, name, _as_distortion(name, getattr(self, name)))
        object.__setattr__(self, "R", _as_matrix("R", self.R, (3, 3)))
        _check_rotation("R", self.R)
        object.__setattr__(self, "T", _as_matrix("T", self.T, (3,)))
        if float(np.linalg.norm(self.T)) < 1.0:
            raise CalibrationError(
                f"calibration baseline |T| = {np.linalg.norm(self.T):.3f} mm is implausible"
            )
        if self.projector is not None:
            p = self.projector
            K = _as_matrix("projector.K", p.K, (3, 3))
            _check_intrinsics("projector.K", K)
            R = _as_matrix("projector.R", p.R, (3, 3))
            _check_rotation("projector.R", R)
            object.__setattr__(
                self,
                "projector",
                ProjectorModel(int(p.width), int(p.height), K, _as_distortion("projector.D", p.D), R,
                               _as_matrix("projector.T", p.T, (3,))),
            )
        object.__setattr__(self, "metadata", {str(k): str(v) for k, v in self.metadata.items()})

    @property
    def image_size(self) -> tuple[int, int]:
        """(width, height) in pixels, OpenCV's order."""
        return int(self.image_width), int(self.image_height)

    @property
    def baseline_mm(self) -> float:
        return float(np.linalg.norm(self.T))

    @property
    def calibration_id(self) -> str:
        """A short stable hash of the geometry (not the metadata), used in stream headers."""
        h = hashlib.sha256()
        for arr in (self.K1, self.D1, self.K2, self.D2, self.R, self.T):
            h.update(np.ascontiguousarray(arr, dtype="<f8").tobytes())
        h.update(f"{self.image_width}x{self.image_height}".encode())
        return h.hexdigest()[:16]

    def with_metadata(self, **items: str) -> StereoCalibration:
        meta = dict(self.metadata)
        meta.update({k: str(v) for k, v in items.items()})
        return replace(self, metadata=meta)

    def to_dict(self) -> dict[str, Any]:
        """JSON-friendly dict with the same keys as the YAML file."""
        d: dict[str, Any] = {
            "format": CALIBRATION_FORMAT,
            "version": CALIBRATION_VERSION,
            "image_width": int(self.image_width),
            "image_height": int(self.image_height),
            "K1": self.K1.tolist(), "D1": self.D1.tolist(),
            "K2": self.K2.tolist(), "D2": self.D2.tolist(),
            "R": self.R.tolist(), "T": self.T.tolist(),
        }
        if self.projector is not None:
            p = self.projector
            d["projector"] = {"width": p.width, "height": p.height, "K": p.K.tolist(),
                              "D": p.D.tolist(), "R": p.R.tolist(), "T": p.T.tolist()}
        if self.metadata:
            d["metadata"] = dict(self.metadata)
        return d

    @classmethod
    def from_dict(cls, d: dict[str, Any], *, source: str = "calibration") -> StereoCalibration:
        if not isinstance(d, dict):
            raise CalibrationError(f"{source}: not a mapping")
        if d.get("format") != CALIBRATION_FORMAT:
            raise CalibrationError(
                f"{source}: format is {d.get('format')!r}, expected {CALIBRATION_FORMAT!r}"
            )
        if d.get("version") != CALIBRATION_VERSION:
            raise CalibrationError(f"{source}: unsupported version {d.get('version')!r}")
        missing = [k for k in ("image_width", "image_height", "K1", "D1", "K2", "D2", "R", "T") if k not in d]
        if missing:
            raise CalibrationError(f"{source}: missing key(s) {', '.join(missing)}")
        proj = None
        if d.get("projector") is not None:
            p = d["projector"]
            pm = [k for k in ("width", "height", "K", "D", "R", "T") if k not in p]
            if pm:
                raise CalibrationError(f"{source}: projector block misses {', '.join(pm)}")
            proj = ProjectorModel(int(p["width"]), int(p["height"]), p["K"], p["D"], p["R"], p["T"])
        try:
            return cls(int(d["image_width"]), int(d["image_height"]), d["K1"], d["D1"], d["K2"], d["D2"],
                       d["R"], d["T"], proj, dict(d.get("metadata") or {}))
        except CalibrationError as exc:
            raise CalibrationError(f"{source}: {exc.message}") from exc
        except (TypeError, ValueError) as exc:
            raise CalibrationError(f"{source}: {exc}") from exc


def save_calibration(calib: StereoCalibration, path: str | os.PathLike[str]) -> Path:
    """Write ``calib`` as OpenCV FileStorage YAML, atomically (temp file + rename)."""
    import cv2

    path = Path(path)
    with atomic_path(path, suffix=".yaml") as tmp:
        fs = cv2.FileStorage(str(tmp), cv2.FILE_STORAGE_WRITE | cv2.FILE_STORAGE_FORMAT_YAML)
        fs.write("format", CALIBRATION_FORMAT)
        fs.write("version", CALIBRATION_VERSION)
        fs.write("image_width", int(calib.image_width))
        fs.write("image_height", int(calib.image_height))
        fs.write("K1", calib.K1)
        fs.write("D1", calib.D1.reshape(1, -1))
        fs.write("K2", calib.K2)
        fs.write("D2", calib.D2.reshape(1, -1))
        fs.write("R", calib.R)
        fs.write("T", calib.T.reshape(3, 1))
        if calib.projector is not None:
            p = calib.projector
            fs.startWriteStruct("projector", cv2.FileNode_MAP)
            fs.write("width", int(p.width))
            fs.write("height", int(p.height))
            fs.write("K", p.K)
            fs.write("D", p.D.reshape(1, -1))
            fs.write("R", p.R)
            fs.write("T", p.T.reshape(3, 1))
            fs.endWriteStruct()
        if calib.metadata:
            fs.startWriteStruct("metadata", cv2.FileNode_MAP)
            for k, v in calib.metadata.items():
                fs.write(k, str(v))
            fs.endWriteStruct()
        fs.release()
    return path


def _node_value(node: Any) -> Any:
    import cv2

    if node.isMap() and {"rows", "cols", "data"} <= set(node.keys()):
        mat = node.mat()
        if mat is None:
            raise CalibrationError(f"matrix node {node.name()!r} is malformed")
        return mat
    if node.isMap():
        return {k: _node_value(node.getNode(k)) for k in node.keys()}
    if node.isSeq():
        return [_node_value(node.at(i)) for i in range(node.size())]
    if node.isString():
        return node.string()
    if node.isInt():
        return int(node.real())
    if node.isReal():
        return float(node.real())
    if node.type() == cv2.FileNode_NONE:
        return None
    return node.mat()


def load_calibration(path: str | os.PathLike[str]) -> StereoCalibration:
    """Read and validate a calibration YAML; any defect raises :class:`CalibrationError`."""
    import cv2

    path = Path(path)
    if not path.is_file():
        raise CalibrationError(f"{path}: calibration file not found")
    try:
        text = path.read_text(errors="replace")
    except OSError as exc:
        raise CalibrationError(f"{path}: cannot read ({exc})") from exc
    if not text.strip():
        raise CalibrationError(f"{path}: calibration file is empty")
    # cv2.FileStorage's parser errors surface as cv2.error or, from the bindings, as a
    # SystemError ("returned a result with an exception set") wrapping one
    try:
        fs = cv2.FileStorage(str(path), cv2.FILE_STORAGE_READ)
    except (cv2.error, SystemError, ValueError) as exc:
        why = getattr(exc, "err", None) or getattr(exc.__cause__, "err", None) or "parse error"
        raise CalibrationError(f"{path}: not a readable OpenCV FileStorage YAML file ({why})") from exc
    try:
        if not fs.isOpened():
            raise CalibrationError(f"{path}: not a readable OpenCV FileStorage file")
        root = fs.root()
        d = {k: _node_value(root.getNode(k)) for k in root.keys()}
    except (cv2.error, SystemError, ValueError) as exc:  # ValueError: UnicodeDecodeError of a key
        raise CalibrationError(f"{path}: not a readable OpenCV FileStorage YAML file ({exc})"[:500]) from exc
    finally:
        fs.release()
    return StereoCalibration.from_dict(d, source=str(path))
