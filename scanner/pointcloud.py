"""Point clouds: points in mm in the left camera's optical frame, plus per-point fields.

A :class:`PointCloud` holds ``points`` (M x 3 float32, mm) and named per-point fields, each a
1-D or 2-D array with M rows (``confidence`` float32 in [0, 1], ``intensity`` float32 in
[0, 1] of full scale, ``pixel`` uint16 M x 2 left-image (u, v), ...).  PLY files are binary
little-endian with float x, y, z first (docs/formats.md), written atomically.

PLY property types are restricted to those every common reader takes, Open3D's tensor reader
(``open3d.t.io``) included: ``uchar``, ``int``, ``float``, ``double``.  Narrower integer fields
(``pixel`` is uint16) are widened to ``int`` on disk and a ``comment sl_dtype NAME DTYPE`` line
records the in-memory dtype, so :func:`read_ply` gives back the same arrays; older files with
``ushort`` properties still read.  PCD files (PCL 0.7, ``DATA binary``) keep every dtype natively.
:func:`write_cloud` / :func:`read_cloud` pick the format from the file extension.
"""

from __future__ import annotations

import os
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from scanner.errors import CaptureFormatError, ParameterError
from scanner.fsutil import atomic_path, current_umask

__all__ = [
    "CLOUD_SUFFIXES",
    "PointCloud",
    "file_mode",
    "read_cloud",
    "read_pcd",
    "read_ply",
    "write_cloud",
    "write_pcd",
    "write_ply",
]

_PLY_TYPES = {
    np.dtype("float32"): "float", np.dtype("float64"): "double",
    np.dtype("uint8"): "uchar", np.dtype("int8"): "char",
    np.dtype("uint16"): "ushort", np.dtype("int16"): "short",
    np.dtype("uint32"): "uint", np.dtype("int32"): "int",
}
_PLY_DTYPES = {v: k for k, v in _PLY_TYPES.items()}
# On-disk type of each in-memory dtype: only types open3d.t.io (0.18-0.20) reads without skipping
# the property ("unsupported datatype"): uchar, int, float, double.  Widening is exact.
_PLY_STORE = {
    np.dtype("float32"): np.dtype("float32"), np.dtype("float64"): np.dtype("float64"),
    np.dtype("uint8"): np.dtype("uint8"), np.dtype("int32"): np.dtype("int32"),
    np.dtype("int8"): np.dtype("int32"), np.dtype("uint16"): np.dtype("int32"),
    np.dtype("int16"): np.dtype("int32"), np.dtype("uint32"): np.dtype("float64"),
}
CLOUD_SUFFIXES = (".ply", ".pcd")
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
        if arr.dtype not in _PLY_STORE:
            raise ValueError(f"field {name!r} has dtype {arr.dtype}, which PLY cannot hold")
    store = [(n, _PLY_STORE[a.dtype]) for n, a in cols]
    dtype = np.dtype([(n, d.newbyteorder("<")) for n, d in store])
    head = ["ply", "format binary_little_endian 1.0"]
    head += [f"comment {_one_line(c)}" for c in (comments or [])]
    head += ["comment units mm", "comment frame left_camera_optical"]
    head += [f"comment sl_dtype {n} {a.dtype.name}" for n, a in cols if _PLY_STORE[a.dtype] != a.dtype]
    head.append(f"element vertex {len(cloud)}")
    head += [f"property {_PLY_TYPES[d]} {n}" for n, d in store]
    head.append("end_header")
    _write_atomic(path, ("\n".join(head) + "\n").encode("ascii"), cols, dtype)
    return path


def _one_line(text: str) -> str:
    """A header comment on one line (a newline would end the comment and corrupt the header)."""
    return " ".join(str(text).split())


def file_mode() -> int:
    """The mode a plain ``open()`` would give a new file (0o666 less the umask); mkstemp gives 0o600."""
    return 0o666 & ~current_umask()


#: points interleaved per block written (a block of 24-byte points is 1.5 MB)
_WRITE_BLOCK = 1 << 16


def _write_atomic(path: Path, head: bytes, cols: list[tuple[str, np.ndarray]], dtype: np.dtype) -> None:
    """``head``, then the columns interleaved as ``dtype`` records, a block at a time: a 1.3M-point
    cloud no longer needs two whole interleaved copies (62 MB) on top of itself."""
    n = len(cols[0][1]) if cols else 0
    rec = np.empty(min(n, _WRITE_BLOCK), dtype)
    with atomic_path(path) as tmp, open(tmp, "wb") as fh:
        fh.write(head)
        for i in range(0, n, _WRITE_BLOCK):
            block = rec[:min(_WRITE_BLOCK, n - i)]
            for name, a in cols:
                block[name] = a[i:i + len(block)]
            fh.write(block.data)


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
    restore: dict[str, np.dtype] = {}
    for line in header:
        parts = line.split()
        if parts[:2] == ["comment", "sl_dtype"] and len(parts) == 4:
            try:
                restore[parts[2]] = np.dtype(parts[3])
            except TypeError as exc:
                raise CaptureFormatError(f"{path}: bad dtype in {line!r}") from exc
        elif parts[:2] == ["element", "vertex"]:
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
    start = end + len(b"end_header\n")
    if len(data) - start < count * dtype.itemsize:
        raise CaptureFormatError(f"{path}: truncated ({len(data) - start} bytes for {count} vertices)")
    rec = np.frombuffer(data, dtype, count, offset=start)  # no copy of the body
    pts = np.stack([rec["x"], rec["y"], rec["z"]], axis=1).astype(np.float32)
    fields = {n: np.array(rec[n]).astype(restore.get(n, rec.dtype[n].newbyteorder("=")))
              for n, _ in props if n not in ("x", "y", "z")}
    return PointCloud(pts, fields)


_PCD_TYPES = {np.dtype(t): (c, np.dtype(t).itemsize) for t, c in [
    ("float32", "F"), ("float64", "F"), ("uint8", "U"), ("uint16", "U"), ("uint32", "U"),
    ("int8", "I"), ("int16", "I"), ("int32", "I"), ("int64", "I"), ("uint64", "U")]}


def write_pcd(path: str | os.PathLike[str], cloud: PointCloud, *, comments: list[str] | None = None) -> Path:
    """Write a PCL PCD v0.7 file (``DATA binary``, unorganised: HEIGHT 1) atomically.

    Fields as in :func:`write_ply`: x, y, z float32 mm in the left camera frame, then one PCD
    field per column (2-D fields split into ``NAME_0``, ``NAME_1``, ...), dtypes kept as they are.
    """
    path = Path(path)
    cols = _columns(cloud)
    for name, arr in cols:
        if arr.dtype not in _PCD_TYPES:
            raise ValueError(f"field {name!r} has dtype {arr.dtype}, which PCD cannot hold")
    dtype = np.dtype([(n, a.dtype.newbyteorder("<")) for n, a in cols])
    head = [f"# {_one_line(c)}" for c in (comments or [])]
    head += ["# units mm, frame left_camera_optical", "VERSION 0.7",
             "FIELDS " + " ".join(n for n, _ in cols),
             "SIZE " + " ".join(str(_PCD_TYPES[a.dtype][1]) for _, a in cols),
             "TYPE " + " ".join(_PCD_TYPES[a.dtype][0] for _, a in cols),
             "COUNT " + " ".join("1" for _ in cols),
             f"WIDTH {len(cloud)}", "HEIGHT 1", "VIEWPOINT 0 0 0 1 0 0 0", f"POINTS {len(cloud)}",
             "DATA binary"]
    _write_atomic(path, ("\n".join(head) + "\n").encode("ascii"), cols, dtype)
    return path


def read_pcd(path: str | os.PathLike[str]) -> PointCloud:
    """Read a PCD v0.7 file with ``DATA binary`` (or ``ascii``), e.g. from :func:`write_pcd` or PCL."""
    path = Path(path)
    data = path.read_bytes()
    head: dict[str, list[str]] = {}
    pos = 0
    while "DATA" not in head:
        nl = data.find(b"\n", pos)
        if nl < 0:
            raise CaptureFormatError(f"{path}: not a PCD file (no DATA line)")
        line = data[pos:nl].decode("ascii", "replace").strip()
        pos = nl + 1
        if line and not line.startswith("#"):
            key, *vals = line.split()
            head[key.upper()] = vals
    try:
        names = head["FIELDS"]
        sizes = [int(v) for v in head["SIZE"]]
        types = head["TYPE"]
        counts = [int(v) for v in head.get("COUNT", ["1"] * len(names))]
        n = int(head["POINTS"][0]) if "POINTS" in head else int(head["WIDTH"][0]) * int(head["HEIGHT"][0])
    except (KeyError, ValueError, IndexError) as exc:
        raise CaptureFormatError(f"{path}: bad PCD header ({exc!r})") from exc
    if not (len(names) == len(sizes) == len(types) == len(counts)):
        raise CaptureFormatError(f"{path}: FIELDS, SIZE, TYPE and COUNT differ in length")
    kinds = {"F": "f", "I": "i", "U": "u"}
    try:
        dts = [np.dtype(f"<{kinds[t]}{s}") for t, s in zip(types, sizes)]
    except (KeyError, TypeError) as exc:
        raise CaptureFormatError(f"{path}: unsupported PCD field type in TYPE {types} SIZE {sizes}") from exc
    if not {"x", "y", "z"} <= set(names):
        raise CaptureFormatError(f"{path}: no x, y, z fields")
    mode = head["DATA"][0].lower() if head["DATA"] else ""
    if mode == "binary":
        dtype = np.dtype([(nm, dt, (c,)) if c > 1 else (nm, dt) for nm, dt, c in zip(names, dts, counts)])
        if len(data) - pos < n * dtype.itemsize:
            raise CaptureFormatError(f"{path}: truncated ({len(data) - pos} bytes for {n} points)")
        rec = np.frombuffer(data, dtype, n, offset=pos)
        cols = {nm: np.array(rec[nm]) for nm in names}
    elif mode == "ascii":
        vals = np.loadtxt(data[pos:].decode("ascii").splitlines(), dtype=np.float64, ndmin=2)
        if vals.shape != (n, sum(counts)):
            raise CaptureFormatError(f"{path}: {vals.shape} ascii values for {n} points x {sum(counts)}")
        cols, j = {}, 0
        for nm, dt, c in zip(names, dts, counts):
            v = vals[:, j:j + c].astype(dt.newbyteorder("="))
            cols[nm], j = (v[:, 0] if c == 1 else v), j + c
    else:
        raise CaptureFormatError(f"{path}: DATA {mode!r} not supported (binary or ascii)")
    pts = np.stack([cols["x"], cols["y"], cols["z"]], axis=1).astype(np.float32)
    fields = {nm: v.astype(v.dtype.newbyteorder("=")) for nm, v in cols.items() if nm not in ("x", "y", "z")}
    return PointCloud(pts, fields)


def _suffix(path: Path) -> str:
    suf = path.suffix.lower()
    if suf not in CLOUD_SUFFIXES:
        raise ParameterError(f"{path}: unknown point-cloud format {suf or '(no extension)'!r}; "
                         f"use one of {', '.join(CLOUD_SUFFIXES)}")
    return suf


def write_cloud(path: str | os.PathLike[str], cloud: PointCloud, *,
                comments: list[str] | None = None) -> Path:
    """Write ``cloud`` as PLY or PCD, chosen by the extension of ``path`` (.ply / .pcd)."""
    path = Path(path)
    fn = write_pcd if _suffix(path) == ".pcd" else write_ply
    return fn(path, cloud, comments=comments)


def read_cloud(path: str | os.PathLike[str]) -> PointCloud:
    """Read a PLY or PCD file, chosen by the extension of ``path``."""
    path = Path(path)
    return read_pcd(path) if _suffix(path) == ".pcd" else read_ply(path)
