"""Point clouds: points in mm in the left camera's optical frame, plus per-point fields.

A :class:`PointCloud` holds ``points`` (M x 3 float32, mm) and named per-point fields, each a
1-D or 2-D array with M rows (``confidence`` float32 in [0, 1], ``intensity`` float32 in
[0, 1] of full scale, ``pixel`` uint16 M x 2 left-image (u, v), ...).  PLY files are binary
little-endian with float x, y, z first (docs/formats.md), written atomically.
"""

from __future__ import annotations

import os
import tempfile
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from scanner.errors import CaptureFormatError
from scanner.fsutil import apply_umask

__all__ = ["PointCloud", "read_ply", "write_ply"]

_PLY_TYPES = {
    np.dtype("float32"): "float", np.dtype("float64"): "double",
    np.dtype("uint8"): "uchar", np.dtype("int8"): "char",
    np.dtype("uint16"): "ushort", np.dtype("int16"): "short",
    np.dtype("uint32"): "uint", np.dtype("int32"): "int",
}
_PLY_DTYPES = {v: k for k, v in _PLY_TYPES.items()}
_PLY_DTYPES.update({"float32": np.dtype("float32"), "float64": np.dtype("float64"),
                    "uint8": np.dtype("uint8"), "int8": np.dtype("int8"),
                    "uint16": np.dtype("uint16"), "int16": np.dtype("int16"),
                    "uint32": np.dtype("uint32"), "int32": np.dtype("int32")})


@dataclass
class PointCloud:
    """Points (mm, left camera frame) with per-point fields and free-form metadata."""

    points: np.ndarray
    fields: dict[str, np.ndarray] = field(default_factory=dict)
    metadata: dict[str, Any] = field(default_factory=dict)

    def __post_init__(self) -> None:
        self.points = np.ascontiguousarray(self.points, dtype=np.float32).reshape(-1, 3)
        for k, v in list(self.fields.items()):
            v = np.ascontiguousarray(v)
            if v.shape[0] != len(self.points):
                raise ValueError(f"field {k!r} has {v.shape[0]} rows, expected {len(self.points)}")
            self.fields[k] = v

    def __len__(self) -> int:
        return int(self.points.shape[0])

    def subset(self, mask: np.ndarray) -> PointCloud:
        return PointCloud(self.points[mask], {k: v[mask] for k, v in self.fields.items()},
                          dict(self.metadata))

    def to_open3d(self) -> Any:
        import open3d as o3d

        pc = o3d.geometry.PointCloud(o3d.utility.Vector3dVector(self.points.astype(np.float64)))
        if "intensity" in self.fields:
            g = np.clip(self.fields["intensity"].astype(np.float64), 0, 1)
            pc.colors = o3d.utility.Vector3dVector(np.repeat(g[:, None], 3, axis=1))
        return pc


def _columns(cloud: PointCloud) -> list[tuple[str, np.ndarray]]:
    cols: list[tuple[str, np.ndarray]] = [("x", cloud.points[:, 0]), ("y", cloud.points[:, 1]),
                                          ("z", cloud.points[:, 2])]
    for name, arr in cloud.fields.items():
        if arr.ndim == 1:
            cols.append((name, arr))
        else:
            for j in range(arr.shape[1]):
                cols.append((f"{name}_{j}", arr[:, j]))
    return cols


def write_ply(path: str | os.PathLike[str], cloud: PointCloud, *, comments: list[str] | None = None) -> Path:
    """Write a binary little-endian PLY (x, y, z float mm, then the fields) atomically."""
    path = Path(path)
    cols = _columns(cloud)
    for name, arr in cols:
        if arr.dtype not in _PLY_TYPES:
            raise ValueError(f"field {name!r} has dtype {arr.dtype}, which PLY cannot hold")
    dtype = np.dtype([(n, a.dtype.newbyteorder("<")) for n, a in cols])
    rec = np.empty(len(cloud), dtype)
    for n, a in cols:
        rec[n] = a
    head = ["ply", "format binary_little_endian 1.0"]
    head += [f"comment {c}" for c in (comments or [])]
    head += ["comment units mm", "comment frame left_camera_optical", f"element vertex {len(cloud)}"]
    head += [f"property {_PLY_TYPES[a.dtype]} {n}" for n, a in cols]
    head.append("end_header")
    path.parent.mkdir(parents=True, exist_ok=True)
    fd, tmp = tempfile.mkstemp(prefix=f".{path.name}.", dir=path.parent)
    try:
        with os.fdopen(fd, "wb") as fh:
            fh.write(("\n".join(head) + "\n").encode("ascii"))
            fh.write(rec.tobytes())
            fh.flush()
            os.fsync(fh.fileno())
        apply_umask(tmp)  # mkstemp makes 0600; the final file gets the user's mode
        os.replace(tmp, path)
    except BaseException:
        Path(tmp).unlink(missing_ok=True)
        raise
    return path


def read_ply(path: str | os.PathLike[str]) -> PointCloud:
    """Read a binary little-endian vertex-only PLY written by :func:`write_ply` (or similar)."""
    path = Path(path)
    data = path.read_bytes()
    end = data.find(b"end_header\n")
    if not data.startswith(b"ply\n") or end < 0:
        raise CaptureFormatError(f"{path}: not a PLY file")
    header = data[:end].decode("ascii", "replace").splitlines()
    if "format binary_little_endian 1.0" not in header:
        raise CaptureFormatError(f"{path}: only binary little-endian PLY is supported")
    count = None
    props: list[tuple[str, np.dtype]] = []
    for line in header:
        parts = line.split()
        if parts[:2] == ["element", "vertex"]:
            count = int(parts[2])
        elif parts[:1] == ["element"]:
            raise CaptureFormatError(f"{path}: element {parts[1]!r} not supported")
        elif parts[:1] == ["property"]:
            if parts[1] not in _PLY_DTYPES:
                raise CaptureFormatError(f"{path}: property type {parts[1]!r} not supported")
            props.append((parts[2], _PLY_DTYPES[parts[1]].newbyteorder("<")))
    if count is None:
        raise CaptureFormatError(f"{path}: no vertex element")
    dtype = np.dtype(props)
    body = data[end + len(b"end_header\n"):]
    if len(body) < count * dtype.itemsize:
        raise CaptureFormatError(f"{path}: truncated ({len(body)} bytes for {count} vertices)")
    rec = np.frombuffer(body, dtype, count)
    pts = np.stack([rec["x"], rec["y"], rec["z"]], axis=1).astype(np.float32)
    fields = {n: np.array(rec[n]) for n, _ in props if n not in ("x", "y", "z")}
    return PointCloud(pts, fields)
