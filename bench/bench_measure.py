"""Measurement acceptance on fused meshes of simulated sessions (docs/fusion.md, issue 10).

    python bench/bench_measure.py SESSION [--filler-session SESSION_WITH_FILLER] [--work DIR]

SESSION (and the filler session: the same ``--yaws/--sway/--pitch/--seed`` plus ``--filler ML``)
are what ``scanner sim session`` writes.  Each view is reconstructed once into
SESSION/cloud_XX.ply (not timed here), the views are fused (``scanner.fusion.fuse``) and the
mesh is written with its ``.views.json`` sidecar (poses from the fusion, cameras from the
capture folders' calibration).  Then, against the truth:

* landmarks: every truth landmark is projected to its TRUE PIXEL (sub-pixel, the left camera
  model with distortion) in the view that sees it most frontally, and turned back into a mesh
  point by ``px:VIEW:U,V`` (the pixel's ray, moved by the fused pose, intersected with the
  mesh: :func:`scanner.fusion.viewpose.pixel_point`); 12 landmark distances are compared with
  the same distances between the truth landmarks (RMS error, mm); a landmark that no view
  sees (the truth surface occludes it, or it is grazing: cos < 0.2) is reported, not used;
* nose area: the region of the closed polygon glabella - endocanthion_L - pronasale -
  endocanthion_R (the nasal dorsum; pixel-snapped points on the fused mesh) against the same polygon of truth
  landmarks on the truth mesh (:func:`scanner.fusion.measure.area` both);
* filler: the volume between the fused meshes of both sessions over a 19 mm hexagon around the
  bump's true centre (:func:`scanner.fusion.measure.volume_between`: the second mesh registered
  on the first outside the region) against the bump's exact volume (truth/poses.json).

Timings are wall clock on this shared, loaded 2-core machine (load average printed).
"""

from __future__ import annotations

import argparse
import json
import os
import sys
import time
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

PAIRS = [("endocanthion_L", "endocanthion_R"), ("exocanthion_L", "exocanthion_R"),
         ("cheilion_L", "cheilion_R"), ("nasion", "pronasale"), ("labrale_superius", "pogonion"),
         ("tragion_L", "exocanthion_L"), ("tragion_R", "exocanthion_R"), ("nasion", "pogonion"),
         ("zygion_L", "zygion_R"), ("glabella", "pronasale"), ("exocanthion_L", "cheilion_L"),
         ("exocanthion_R", "cheilion_R")]
# the subnasale (under the nose) is seen by no view of a head turning at the cameras' height:
# the nose region is the dorsum from the glabella to the tip between the inner eye corners
NOSE = ["glabella", "endocanthion_L", "pronasale", "endocanthion_R"]


def _clouds(session: Path) -> list[Path]:
    from scanner.capture import read_capture
    from scanner.pointcloud import write_ply
    from scanner.reconstruct import reconstruct_capture

    out = []
    for view in sorted(session.glob("view_*")):
        ply = session / view.name.replace("view_", "cloud_")
        ply = ply.with_suffix(".ply")
        if not ply.exists():
            write_ply(ply, reconstruct_capture(read_capture(view)).cloud)
        out.append(ply)
    return out


def fuse_session(session: Path, work: Path, tag: str, reuse: bool = False) -> tuple[Path, dict]:
    from scanner.fusion import fuse, load_view, write_mesh
    from scanner.fusion.viewpose import camera_of_input, write_views

    mesh = work / f"{tag}.ply"
    if reuse and mesh.exists() and (work / f"{tag}.ply.views.json").exists():
        print(f"{tag}: reusing {mesh}")
        return mesh, {}
    clouds = _clouds(session)
    views = [load_view(p) for p in clouds]
    t0 = time.perf_counter()
    res = fuse(views)
    dt = time.perf_counter() - t0
    write_mesh(mesh, res.mesh)
    cams = [camera_of_input(session / p.name.replace("cloud_", "view_").replace(".ply", "")) for p in clouds]
    write_views(mesh, res.views, [str(p) for p in clouds], cams)
    s = res.summary()
    print(f"{tag}: {s['registered']}/{len(views)} views registered, {s['vertices']} vertices, "
          f"fusion {dt:.1f} s wall")
    return mesh, s


def main() -> int:
    import cv2
    import open3d as o3d

    from scanner.fusion import measure as m
    from scanner.fusion.viewpose import pixel_point, read_views

    ap = argparse.ArgumentParser()
    ap.add_argument("session")
    ap.add_argument("--filler-session", default=None)
    ap.add_argument("--work", default=None, help="where the meshes go (default SESSION/bench_measure)")
    ap.add_argument("--reuse", action="store_true", help="reuse the meshes of an earlier run in --work")
    a = ap.parse_args()
    session = Path(a.session)
    work = Path(a.work) if a.work else session / "bench_measure"
    work.mkdir(parents=True, exist_ok=True)
    print(f"load average at start {os.getloadavg()[0]:.1f} (2 cores, shared)")
    truth = json.loads((session / "truth" / "poses.json").read_text())
    lm = {k: np.asarray(v) for k, v in json.loads((session / "truth" / "landmarks.json").read_text()).items()}
    mesh_path, _s = fuse_session(session, work, "session", a.reuse)
    surf = m.load_mesh(mesh_path)
    doc = read_views(mesh_path)
    tmesh = o3d.io.read_triangle_mesh(str(session / "truth" / "head.ply"))
    tsurf = m.Surface(tmesh, "truth")
    # truth normals at the landmarks (first frame), to pick the most frontal view
    _, tri = tsurf.closest(np.array(list(lm.values())))
    tnorm = dict(zip(lm, tsurf.tn[tri]))
    picked = {}
    for name, X in lm.items():
        best = None
        for k, v in enumerate(truth["views"]):
            if not doc["views"][k]["registered"]:
                continue
            T = np.linalg.inv(np.asarray(v["view_to_first"]))  # first frame -> view k's camera
            Xk = T[:3, :3] @ X + T[:3, 3]
            nk = T[:3, :3] @ tnorm[name]
            cos = float(-nk @ Xk / np.linalg.norm(Xk))
            # seen at all: the camera's ray to it must not hit the truth surface first
            o = np.asarray(v["view_to_first"])[:3, 3]
            dist = float(np.linalg.norm(X - o))
            ray = np.concatenate([o, (X - o) / dist]).astype(np.float32)[None]
            t_hit = float(tsurf.scene.cast_rays(o3d.core.Tensor(ray))["t_hit"].numpy()[0])
            if not abs(t_hit - dist) < 0.2 or cos < 0.2:
                continue
            if best is None or cos > best[0]:
                best = (cos, k, Xk)
        if best is None:
            print(f"  {name}: seen by no view (occluded or grazing in all): not measured")
            continue
        cos, k, Xk = best
        cam = doc["views"][k]["camera"]
        K, D = np.asarray(cam["K"]), np.asarray(cam["dist"])
        uv, _ = cv2.projectPoints(Xk[None], np.zeros(3), np.zeros(3), K, D)
        u, v = uv[0, 0]
        try:
            picked[name] = pixel_point(surf, doc, str(k), float(u), float(v))
        except Exception as exc:  # report and go on: a landmark the mesh does not hold
            print(f"  {name}: px {u:.2f},{v:.2f} of view {k}: {exc}")
            continue
        print(f"  {name:17s} view {k} px {u:8.2f},{v:7.2f} (cos {cos:.2f}): "
              f"{np.linalg.norm(picked[name] - X):.3f} mm from the truth landmark")
    errs = []
    for p, q in PAIRS:
        if p not in picked or q not in picked:
            print(f"  {p}-{q}: not measured")
            continue
        dm = m.distance(picked[p], picked[q])
        dt = m.distance(lm[p], lm[q])
        errs.append(dm - dt)
        print(f"  {p}-{q}: {dm:.3f} mm, truth {dt:.3f} mm, error {dm - dt:+.4f} mm")
    rms = float(np.sqrt(np.mean(np.square(errs)))) if errs else float("nan")
    print(f"landmark distances: {len(errs)} of {len(PAIRS)}, RMS error {rms:.4f} mm "
          f"(max {np.max(np.abs(errs)):.4f} mm) - target <= 0.05 mm")
    if all(n in picked for n in NOSE):
        am = m.area(surf, np.array([picked[n] for n in NOSE]))
        at = m.area(tsurf, np.array([lm[n] for n in NOSE]))
        print(f"nose area ({' - '.join(NOSE)}): {am:.2f} mm2, truth {at:.2f} mm2, "
              f"error {100 * (am - at) / at:+.3f} % - target within 0.3 %")
    if a.filler_session:
        fs = Path(a.filler_session)
        ft = json.loads((fs / "truth" / "poses.json").read_text())["filler"]
        mesh_b, _sb = fuse_session(fs, work, "filler", a.reuse)
        c = np.asarray(ft["centre_mm"])
        _, tri_c = surf.closest(c[None])
        n = surf.tn[tri_c[0]]
        e1 = np.cross(n, [0.0, 1.0, 0.0])
        e1 /= np.linalg.norm(e1)
        e2 = np.cross(n, e1)
        ang = np.radians(np.arange(0, 360, 60))
        poly = c + 19.0 * (np.cos(ang)[:, None] * e1 + np.sin(ang)[:, None] * e2)
        poly = surf.closest(poly)[0]  # onto the curved cheek
        vol, info = m.volume_between(surf, m.load_mesh(mesh_b), poly)
        print(f"filler: {vol:.2f} mm3, truth {ft['volume_mm3']:.2f} mm3 ({ft['ml']} ml), error "
              f"{100 * (vol - ft['volume_mm3']) / ft['volume_mm3']:+.2f} % - target within 2 %; {info}")
    print(f"load average at end {os.getloadavg()[0]:.1f}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
