"""``scanner reconstruct CAPTURE --out cloud.ply [--json] [--calibration FILE]``.

Reads a capture folder (docs/formats.md: the sequence comes from capture.json, never from a
default), reconstructs it and writes a binary little-endian PLY (x, y, z float mm in the left
camera frame, then confidence, intensity, pixel_0/pixel_1), atomically.  ``--json`` prints one
JSON object: ``points``, ``timings_ms``, ``stats``, ``out``.  Bad input ends with a one-line
error naming the file or key and a non-zero exit; nothing is written then.
"""

from __future__ import annotations

import argparse
import json
import time
from pathlib import Path

from scanner.errors import ParameterError

__all__ = ["register", "run"]


def _params(text: str | None):  # -> ReconstructParams | None
    from scanner.reconstruct import ReconstructParams

    if not text:
        return None
    try:
        d = json.loads(Path(text).read_text()) if Path(text).is_file() else json.loads(text)
    except (OSError, json.JSONDecodeError) as exc:
        raise ParameterError(f"--params {text!r} is neither a JSON file nor a JSON object ({exc})") from exc
    if not isinstance(d, dict):
        raise ParameterError("--params must be a JSON object")
    return ReconstructParams.from_dict(d)


def run(args: argparse.Namespace) -> int:
    from scanner.calib import load_calibration
    from scanner.capture import read_capture
    from scanner.errors import FileAccessError
    from scanner.fsutil import check_writable_file
    from scanner.pointcloud import write_ply
    from scanner.reconstruct import reconstruct_capture

    out = Path(args.out)
    if out.is_dir():
        raise ParameterError(f"--out {out}: is a folder, expected a .ply file path")
    if out.suffix.lower() != ".ply":
        raise ParameterError(f"--out {out}: expected a .ply file name")
    check_writable_file(out, f"--out {out}")  # now, not after the whole reconstruction
    params = _params(args.params)
    t0 = time.perf_counter()
    calib = load_calibration(args.calibration) if args.calibration else None
    cap = read_capture(args.capture, calibration=calib)
    t_read = (time.perf_counter() - t0) * 1e3
    rec = reconstruct_capture(cap, params)
    t1 = time.perf_counter()
    cid = cap.calibration.calibration_id if cap.calibration else ""
    try:
        write_ply(out, rec.cloud, comments=[f"source {Path(args.capture).name}", f"calibration_id {cid}"])
    except OSError as exc:  # full disk, quota, the medium gone since the check
        raise FileAccessError.from_os_error(exc, f"--out {out}") from exc
    t_write = (time.perf_counter() - t1) * 1e3
    timings = {"read": round(t_read, 2), **{k: round(v, 2) for k, v in rec.timings_ms.items()},
               "write": round(t_write, 2)}
    if args.json:
        print(json.dumps({"ok": True, "points": len(rec.cloud), "out": str(out), "timings_ms": timings,
                          "stats": rec.stats}))
    else:
        total = sum(v for k, v in rec.timings_ms.items() if k != "setup")
        print(f"{len(rec.cloud)} points -> {out} (reconstruction {total:.1f} ms, read {t_read:.0f} ms)")
    return 0


def register(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser("reconstruct", help="reconstruct a capture folder into a PLY point cloud")
    p.add_argument("capture", help="capture folder (capture.json, calibration.yaml, left/, right/)")
    p.add_argument("--out", required=True,
                   help="output .ply file (binary little-endian, mm, left camera frame)")
    p.add_argument("--calibration", default=None,
                   help="calibration YAML to use instead of the capture's calibration.yaml")
    p.add_argument("--params", default=None,
                   help="reconstruction parameters: a JSON object or file (see ReconstructParams)")
    p.add_argument("--json", action="store_true", help="print one JSON object (points, timings_ms, stats)")
    p.set_defaults(func=run)
