"""``scanner reconstruct CAPTURE --out cloud.ply`` or ``CAP1 CAP2 ... --out-dir DIR``.

Options: ``[--json] [--calibration FILE] [--params JSON]``.

Reads a capture folder (docs/formats.md: the sequence comes from capture.json, never from a
default), reconstructs it and writes a binary little-endian PLY (x, y, z float mm in the left
camera frame, then confidence, intensity, pixel_0/pixel_1), atomically; ``--out x.pcd`` writes
PCL's PCD (binary) with the same fields, ``--out x.mcap`` a ROS 2 MCAP file (PointCloud2 +
CameraInfo, docs/formats.md).  ``--json`` prints one
JSON object: ``points``, ``timings_ms``, ``stats``, ``out``.  Bad input ends with a one-line
error naming the file or key and a non-zero exit; nothing is written then.

Batch mode (``--out-dir``): many captures in one process, so the numba kernels load and the
per-rig set-up is computed once (:meth:`scanner.stereo.Rectification.cached`); each capture
``.../NAME`` is written to ``DIR/NAME.ply``; a progress line per capture goes to stderr
(``[i/n] NAME: points, ms``; rewritten in place on a terminal).  ``--json`` prints one JSON
object per capture (one line each).  The first bad capture ends the run with its error; the
clouds already written stay.
"""

from __future__ import annotations

import argparse
import json
import sys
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


_OUT_SUFFIXES = (".ply", ".pcd", ".mcap")


def _outputs(args: argparse.Namespace) -> list[tuple[str, Path]]:
    """(capture folder, output .ply) pairs, validated (and checked writable) before anything is read."""
    from scanner.errors import FileAccessError
    from scanner.fsutil import check_writable_file

    caps = list(args.capture)
    if (args.out is None) == (args.out_dir is None):
        raise ParameterError("give exactly one of --out FILE.ply (one capture) or --out-dir DIR")
    if args.out is not None:
        if len(caps) != 1:
            raise ParameterError(f"--out takes one capture, got {len(caps)}: use --out-dir DIR")
        out = Path(args.out)
        if out.is_dir():
            raise ParameterError(f"--out {out}: is a folder, expected a .ply file path")
        if out.suffix.lower() not in _OUT_SUFFIXES:
            raise ParameterError(f"--out {out}: expected a file name ending in "
                                 f"{', '.join(_OUT_SUFFIXES)}")
        check_writable_file(out, f"--out {out}")  # now, not after the whole reconstruction
        return [(caps[0], out)]
    d = Path(args.out_dir)
    if d.exists() and not d.is_dir():
        raise ParameterError(f"--out-dir {d}: exists and is not a folder")
    pairs: list[tuple[str, Path]] = []
    seen: dict[str, str] = {}
    for c in caps:
        name = Path(c).resolve().name
        if name in seen:
            raise ParameterError(f"captures {seen[name]!r} and {c!r} would both be written to "
                                 f"{d / (name + '.ply')}")
        seen[name] = c
        pairs.append((c, d / f"{name}.ply"))
    try:
        d.mkdir(parents=True, exist_ok=True)
    except OSError as exc:
        raise FileAccessError.from_os_error(exc, f"--out-dir {d}") from exc
    for _c, out in pairs:
        check_writable_file(out, f"--out-dir {d}: {out.name}")
    return pairs


def _progress(i: int, n: int, text: str) -> None:
    """One progress line on stderr (rewritten in place on a terminal)."""
    tty = sys.stderr.isatty()
    width = 24
    bar = "#" * round(width * i / n) + "." * (width - round(width * i / n))
    line = f"[{bar}] {i}/{n} {text}"
    sys.stderr.write(("\r" + line + ("\n" if i == n else "")) if tty else line + "\n")
    sys.stderr.flush()


def run(args: argparse.Namespace) -> int:
    pairs = _outputs(args)
    params = _params(args.params)
    batch = args.out_dir is not None
    for i, (capture, out) in enumerate(pairs, 1):
        _one(args, capture, out, params)
        if batch:
            _progress(i, len(pairs), f"{Path(capture).name} -> {out}")
    return 0


def _one(args: argparse.Namespace, capture: str, out: Path, params) -> None:
    from scanner.calib import load_calibration
    from scanner.capture import read_capture
    from scanner.errors import FileAccessError
    from scanner.pointcloud import write_cloud
    from scanner.reconstruct import reconstruct_capture

    t0 = time.perf_counter()
    calib = load_calibration(args.calibration) if args.calibration else None
    cap = read_capture(capture, calibration=calib)
    t_read = (time.perf_counter() - t0) * 1e3
    rec = reconstruct_capture(cap, params)
    t1 = time.perf_counter()
    cid = cap.calibration.calibration_id if cap.calibration else ""
    cloud, rec_timings, rec_stats = rec.cloud, rec.timings_ms, rec.stats
    del rec  # its decode and point maps (~60 MB at 1280x1024) are not written
    try:
        if out.suffix.lower() == ".mcap":
            from scanner.mcap_io import write_capture_mcap

            write_capture_mcap(out, cloud, cap, source=Path(capture).name)
        else:
            del cap  # nor are the frames (100 MB for 19 frames at 1280x1024): the peak is not the write's
            write_cloud(out, cloud, comments=[f"source {Path(capture).name}", f"calibration_id {cid}"])
    except OSError as exc:  # full disk, quota, the medium gone since the check
        raise FileAccessError.from_os_error(exc, f"--out {out}") from exc
    t_write = (time.perf_counter() - t1) * 1e3
    timings = {"read": round(t_read, 2), **{k: round(v, 2) for k, v in rec_timings.items()},
               "write": round(t_write, 2)}
    if args.json:
        print(json.dumps({"ok": True, "capture": str(capture), "points": len(cloud), "out": str(out),
                          "timings_ms": timings, "stats": rec_stats}), flush=True)
    else:
        total = sum(v for k, v in rec_timings.items() if k != "setup")
        print(f"{len(cloud)} points -> {out} (reconstruction {total:.1f} ms, read {t_read:.0f} ms)",
              flush=True)


def register(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser("reconstruct", help="reconstruct capture folders into PLY point clouds")
    p.add_argument("capture", nargs="+",
                   help="capture folder(s) (capture.json, calibration.yaml, left/, right/)")
    p.add_argument("--out", default=None,
                   help="output file for one capture: .ply (binary little-endian), .pcd (PCL binary) or "
                        ".mcap (ROS 2 PointCloud2); mm, left camera frame")
    p.add_argument("--out-dir", default=None,
                   help="output folder for many captures: DIR/NAME.ply per capture folder NAME, "
                        "one process (kernels and per-rig set-up loaded once), progress on stderr")
    p.add_argument("--calibration", default=None,
                   help="calibration YAML to use instead of the capture's calibration.yaml")
    p.add_argument("--params", default=None,
                   help="reconstruction parameters: a JSON object or file (see ReconstructParams)")
    p.add_argument("--json", action="store_true", help="print one JSON object (points, timings_ms, stats)")
    p.set_defaults(func=run)
