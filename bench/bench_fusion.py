"""Fusion accuracy and speed on a simulated session (docs/fusion.md).

    python bench/bench_fusion.py SESSION_DIR [--still] [--out MESH.ply] [--param KEY=VALUE ...]

SESSION_DIR is what ``scanner sim session`` writes (view_XX/ capture folders + truth/).  The
views are reconstructed once into SESSION_DIR/cloud_XX.ply (not timed); the fusion is timed from
the cloud PLYs.  Prints, against the truth: per view the pose error (RMS displacement of the
truth mesh's vertices under estimated^-1 * true, mm, and the rotation angle, deg; view 0 is the
gauge), the mesh's RMS distance to the truth surface (mesh vertices within 1 mm of it), the
coverage (truth area seen by some view, i.e. within 0.5 mm of a registered input point, that
the mesh covers within 0.5 mm), the spurious area (mesh area > 1 mm from the truth) and whether
backdrop points reached the mesh; then the stage timings.  ``--still``: reconstruct the views
without the motion compensation (SESSION_DIR/still_cloud_XX.ply): a session's head does not move
during a capture, and a spurious velocity estimate (about 1 mm/s on the still simulated head)
shifts a whole view by a few hundredths of a millimetre, which the pose error then shows.  The
machine is shared and loaded (2 cores): timings are indicative.
"""

from __future__ import annotations

import argparse
import json
import sys
import time
import tracemalloc
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))


def _dist(query: np.ndarray, mesh_or_pts) -> np.ndarray:
    import open3d as o3d

    if isinstance(mesh_or_pts, np.ndarray):
        nns = o3d.core.nns.NearestNeighborSearch(o3d.core.Tensor(mesh_or_pts.astype(np.float32)))
        nns.knn_index()
        _, d2 = nns.knn_search(o3d.core.Tensor(query.astype(np.float32)), 1)
        return np.sqrt(d2.numpy()[:, 0])
    sc = o3d.t.geometry.RaycastingScene()
    sc.add_triangles(o3d.t.geometry.TriangleMesh.from_legacy(mesh_or_pts))
    return sc.compute_distance(o3d.core.Tensor(query.astype(np.float32))).numpy()


def _tri_area(mesh) -> np.ndarray:
    v = np.asarray(mesh.vertices)
    t = np.asarray(mesh.triangles)
    return 0.5 * np.linalg.norm(np.cross(v[t[:, 1]] - v[t[:, 0]], v[t[:, 2]] - v[t[:, 0]]), axis=1)


def _raw_subject(v, raw_pts: np.ndarray, raw_pix: np.ndarray | None) -> np.ndarray:
    """The raw points of a view's subject: a binned view's subject blocks mapped back to their
    raw pixels (views.bin_view)."""
    b = (v.info.get("pixel_bin") or {}).get("factor", 1)
    if b == 1 or raw_pix is None:
        return v.points[v.subject]
    w = int(v.pixels[:, 0].max()) + 1
    blk = np.zeros((int(v.pixels[:, 1].max()) + 1) * w, bool)
    blk[v.pixels[v.subject, 1].astype(np.int64) * w + v.pixels[v.subject, 0].astype(np.int64)] = True
    bu = raw_pix[:, 0].astype(np.int64) // b
    bv = raw_pix[:, 1].astype(np.int64) // b
    ok = (bu < w) & (bv * w + bu < len(blk))
    keep = np.zeros(len(raw_pts), bool)
    keep[ok] = blk[bv[ok] * w + bu[ok]]
    return raw_pts[keep]


def _params(pairs: list[str]):
    import dataclasses

    from scanner.fusion import FuseParams, RegisterParams
    from scanner.fusion.live import LiveParams

    top: dict = {}
    reg: dict = {}
    fields = {f.name: f for f in dataclasses.fields(FuseParams)}
    rfields = {f.name: f for f in dataclasses.fields(RegisterParams)}
    lfields = {f.name for f in dataclasses.fields(LiveParams)}
    for kv in pairs:
        k, _, v = kv.partition("=")
        if k in lfields:
            continue  # _live_params
        if k in fields and k != "register":
            top[k] = type(getattr(FuseParams(), k))(v)
        elif k in rfields:
            reg[k] = type(getattr(RegisterParams(), k))(v)
        else:
            raise SystemExit(f"--param {kv}: no such FuseParams / RegisterParams / LiveParams field")
    if pairs:
        print("parameters other than the defaults:", {**top, **reg})
    return FuseParams(register=RegisterParams(**reg), **top)


def _live_params(pairs: list[str]):
    import dataclasses

    from scanner.fusion.live import LiveParams

    d = LiveParams()
    kw = {}
    for kv in pairs:
        k, _, v = kv.partition("=")
        if k in {f.name for f in dataclasses.fields(LiveParams)}:
            t = type(getattr(d, k))
            kw[k] = (v.lower() in ("1", "true", "yes")) if t is bool else t(v)
    return LiveParams(**kw)


def _pose_error(Te: np.ndarray, Tt: np.ndarray, tv: np.ndarray) -> tuple[float, float]:
    """(RMS displacement of the truth vertices, mm; rotation angle, deg) of estimated^-1 * true."""
    import cv2

    E = np.linalg.inv(Te) @ Tt
    src = tv @ np.linalg.inv(Tt)[:3, :3].T + np.linalg.inv(Tt)[:3, 3]  # truth in view k's frame
    d = src @ E[:3, :3].T + E[:3, 3] - src
    return (float(np.sqrt(np.mean(np.sum(d * d, 1)))),
            float(np.degrees(np.linalg.norm(cv2.Rodrigues(E[:3, :3])[0]))))


def _live(clouds: list[Path], truth: dict, params, lparams) -> int:
    import os

    import open3d as o3d

    from scanner.fusion.live import LiveFusion
    from scanner.fusion.views import view_from_cloud
    from scanner.pointcloud import read_ply

    truth_mesh = o3d.io.read_triangle_mesh(str(Path(clouds[0]).parent / "truth" / "head.ply"))
    tv = np.asarray(truth_mesh.vertices)
    for run in range(2):
        live = LiveFusion(params, lparams)
        for k, c in enumerate(clouds):
            cloud = read_ply(c)  # not timed: the stream delivers a decoded cloud
            c0 = time.process_time()
            r = live.add_cloud(c.name, cloud)
            cpu = (time.process_time() - c0) * 1e3
            err = ""
            if r.registered and k:
                e = _pose_error(live.poses[k], np.array(truth["views"][k]["view_to_first"]), tv)
                err = f", pose error {e[0]:.4f} mm / {e[1]:.4f} deg"
            steps = {n: round(v) for n, v in r.timings_ms.items()}
            starts = ", ".join(f"{q['views'][0]}: {q['start']}{'' if q['accepted'] else ' (rejected)'}"
                               for q in r.pairs)
            print(f"pass {run} view {k}: {'registered' if r.registered else 'NOT registered'}, work "
                  f"{r.work_ms:.0f} ms wall, {cpu:.0f} ms CPU {steps}{err}; load average "
                  f"{os.getloadavg()[0]:.1f}; pairs onto {starts or '-'}" + (f"; {r.note}" if r.note else ""))
        _live_pose_rms(live, truth, tv, f"pass {run}", "after the last view")
        if run == 0:
            continue
        # the end of a live session: every pose refined at once, then fused and meshed (finish)
        t0, c0 = time.perf_counter(), time.process_time()
        res = live.finish()
        wall, cpu = 1e3 * (time.perf_counter() - t0), 1e3 * (time.process_time() - c0)
        steps = {k: round(v) for k, v in res.timings_ms.items()}
        print(f"pass {run}: finish (joint refinement of every pose, fuse, mesh) {wall:.0f} ms wall, "
              f"{cpu:.0f} ms CPU {steps}")
        _live_pose_rms(live, truth, tv, f"pass {run}", "after finish")
        raw = [(r.points, r.pixels) for r in (view_from_cloud(c.name, read_ply(c)) for c in clouds)]
        _evaluate(res, live.views, raw, truth, truth_mesh,
                  [None if T is None else T.tolist() for T in live.poses])
    return 0


def _live_pose_rms(live, truth: dict, tv: np.ndarray, label: str, what: str) -> None:
    errs = [_pose_error(live.poses[k], np.array(truth["views"][k]["view_to_first"]), tv)
            for k in range(1, len(live.poses)) if live.poses[k] is not None]
    if errs:
        rms_mm = np.sqrt(np.mean([e[0] ** 2 for e in errs]))
        rms_deg = np.sqrt(np.mean([e[1] ** 2 for e in errs]))
        print(f"{label}: pose error RMS (views 1..) {what} {rms_mm:.4f} mm, {rms_deg:.4f} deg (per view "
              f"{', '.join(f'{e[0]:.4f}' for e in errs)} mm); yaw coverage {live.coverage()[0]:.2f}")


def _evaluate(res, views, raw, truth, tm, poses) -> None:
    """Mesh RMS to the truth, coverage of the truth area some view saw, spurious area, backdrop."""
    tv = np.asarray(tm.vertices)
    seen_pts = []
    for k, (vw, T) in enumerate(zip(truth["views"], poses)):
        if T is None:
            continue
        Tt = np.array(vw["view_to_first"])
        seen_pts.append(_raw_subject(views[k], *raw[k]) @ Tt[:3, :3].T + Tt[:3, 3])
    mv = np.asarray(res.mesh.vertices)
    dmesh = _dist(mv, tm)
    near = dmesh < 1.0
    print(f"mesh: {len(mv)} vertices, {len(res.mesh.triangles)} triangles; RMS to truth "
          f"{np.sqrt(np.mean(dmesh[near] ** 2)):.4f} mm over {near.mean() * 100:.2f} % of vertices")
    allseen = np.vstack(seen_pts)
    # area-weighted: each truth vertex stands for a third of its triangles' area; "seen" = within
    # 0.5 mm of a subject point of a view that registered (placed by its TRUE pose); "covered" =
    # within 0.5 mm of the mesh SURFACE (not just of a mesh vertex)
    tt = np.asarray(tm.triangles)
    ta = _tri_area(tm)
    varea = np.bincount(tt.ravel(), weights=np.repeat(ta / 3, 3), minlength=len(tv))
    seen = _dist(tv, allseen) < 0.5
    covered = _dist(tv[seen], res.mesh) < 0.5
    cov_area = float(varea[seen][covered].sum() / varea[seen].sum())
    tri = np.asarray(res.mesh.triangles)
    area = _tri_area(res.mesh)
    cent = mv[tri].mean(axis=1)
    spur = _dist(cent, tm) > 1.0
    print(f"coverage: {cov_area * 100:.2f} % of the truth area some view saw ({varea[seen].sum():.0f} mm2; "
          f"{covered.mean() * 100:.2f} % of its {seen.sum()} vertices); "
          f"spurious area {area[spur].sum() / area.sum() * 100:.3f} % ({area[spur].sum():.1f} mm2)")
    bd = truth.get("backdrop_mm", 0)
    if bd:
        far = float(mv[:, 2].max())
        print(f"backdrop: deepest mesh vertex z = {far:.1f} mm (backdrop at {bd} mm)")


def main() -> int:
    import open3d as o3d

    global cv2
    import cv2

    from scanner.fusion import fuse, load_views, write_mesh

    ap = argparse.ArgumentParser()
    ap.add_argument("session")
    ap.add_argument("--out", default=None, help="write the mesh here")
    ap.add_argument("--still", action="store_true", help="reconstruct without the motion compensation")
    ap.add_argument("--param", action="append", default=[], metavar="KEY=VALUE",
                    help="a FuseParams or RegisterParams field other than its default (trade-off runs)")
    ap.add_argument("--live", action="store_true",
                    help="instead: feed the views one at a time to LiveFusion (twice in one process: "
                         "the second pass has the numba kernels loaded); each view's work and pose error")
    ap.add_argument("--tracemalloc", action="store_true",
                    help="also trace the Python heap's peak (slows numpy's allocations: times inflated)")
    a = ap.parse_args()
    ses = Path(a.session)
    params = _params(a.param)
    truth = json.loads((ses / "truth" / "poses.json").read_text())
    clouds = []
    for k, vw in enumerate(truth["views"]):
        c = ses / f"{'still_' if a.still else ''}cloud_{k:02d}.ply"
        if not c.exists():
            from scanner.capture import read_capture
            from scanner.pointcloud import write_ply
            from scanner.reconstruct import ReconstructParams, reconstruct_capture

            cap = read_capture(ses / vw["folder"])
            rp = None
            if a.still:
                fps = cap.metadata.get("fps")
                rate = {"frame_rate_hz": float(fps)} if isinstance(fps, (int, float)) else {}
                rp = ReconstructParams(motion_compensate=False, **rate)
            write_ply(c, reconstruct_capture(cap, rp).cloud)
        clouds.append(c)
    if a.live:
        return _live(clouds, truth, params, _live_params(a.param))
    if a.tracemalloc:
        tracemalloc.start()
    t0 = time.perf_counter()
    c0 = time.process_time()
    views = load_views(clouds)  # as scanner fuse loads them
    t_load = (time.perf_counter() - t0) * 1e3
    # the raw points and pixels: the truth's "seen" set is counted on them, not on binned views
    raw = [(v.points, v.pixels) for v in views]
    res = fuse(views, params)
    total = (time.perf_counter() - t0) * 1e3
    cpu = time.process_time() - c0
    peak = tracemalloc.get_traced_memory()[1] if a.tracemalloc else None
    tracemalloc.stop()
    import resource

    rss_fuse = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024
    if a.out:
        write_mesh(a.out, res.mesh)
    tm = o3d.io.read_triangle_mesh(str(ses / "truth" / "head.ply"))
    tv = np.asarray(tm.vertices)
    print(f"views: {len(views)}, points per view: {[len(r[0]) for r in raw]}, "
          f"subject points: {[int(v.subject.sum()) for v in views]}, pixel bins: "
          f"{[v.info.get('pixel_bin') for v in views]}")
    perr, aerr = [], []
    for k, (vw, rv) in enumerate(zip(truth["views"], res.views)):
        Tt = np.array(vw["view_to_first"])
        if rv["pose"] is None:
            print(f"  view {k}: LEFT OUT ({rv['note']})")
            continue
        Te = np.array(rv["pose"])
        E = np.linalg.inv(Te) @ Tt  # identity when exact; acts on view k's frame
        src = tv @ np.linalg.inv(Tt)[:3, :3].T + np.linalg.inv(Tt)[:3, 3]  # truth in view k's frame
        d = src @ E[:3, :3].T + E[:3, 3] - src
        rms = float(np.sqrt(np.mean(np.sum(d * d, 1))))
        ang = float(np.degrees(np.linalg.norm(cv2.Rodrigues(E[:3, :3])[0])))
        if k:
            perr.append(rms)
            aerr.append(ang)
        print(f"  view {k}: fitness {rv['fitness']:.3f} residual {rv['residual_mm']} mm, "
              f"pose error {rms:.4f} mm / {ang:.4f} deg")
    if perr:
        print(f"pose error RMS (views 1..): {np.sqrt(np.mean(np.square(perr))):.4f} mm, "
              f"{np.sqrt(np.mean(np.square(aerr))):.4f} deg")
    _evaluate(res, views, raw, truth, tm, [rv["pose"] for rv in res.views])
    tms = {"load": round(t_load), **{k: round(v) for k, v in res.timings_ms.items()},
           "end_to_end": round(total)}
    print("timings_ms (from cloud PLYs, wall clock):", tms)
    print("CPU time per step, ms (process_time, all threads; load not included):", res.facts.get("cpu_ms"))
    import os

    print(f"CPU time of the fusion (all threads, load included): {cpu:.1f} s; load average "
          f"{os.getloadavg()[0]:.1f} on {os.cpu_count()} cores (a shared machine: the wall clock above "
          f"is inflated by the other processes)")
    import resource

    if peak is not None:
        print(f"peak Python-heap memory (tracemalloc, excludes open3d's C++ heap): {peak / 1e6:.0f} MB")
    print(f"process peak RSS (ru_maxrss, includes the truth evaluation): "
          f"{resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024:.0f} MB, "
          f"at fusion end {rss_fuse:.0f} MB")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
