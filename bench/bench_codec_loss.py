"""Benchmark: which truth-valid left pixels a short codec loses against the default code, and where.

For each head seed the head is rendered at ``--distance`` mm under the default 18-frame code and
under each short codec (``heterodyne``, ``stereo-phase``), reconstructed with the default
:class:`scanner.reconstruct.ReconstructParams`, and the clouds' left pixels are compared over the
ground truth's valid left pixels.  A pixel the default covers and the codec does not ("lost"),
and one the codec covers and the default does not ("gained", counted against the default), is
put at the first pipeline stage that dropped it:

* ``decode``: the codec's own per-camera decode flags it (shadow / low modulation / saturation,
  or its order check: the fine-period check of stereo-phase, the beat consistency of heterodyne);
* ``unwrap``: stereo-phase only, the stereo order resolution found no (or several) candidates;
* ``unmatched``: valid on the left, no match in the right camera's rectified phase;
* ``lr/projector``: matched, not triangulated (left-right consistency, projector check, range);
* the clean-up, rule by rule (the chain :func:`scanner.stereo.remove_outliers` ->
  :func:`~scanner.stereo.reject_edge_pixels` -> :func:`~scanner.stereo.reject_grazing` that the
  fused clean-up reproduces bit for bit, run here on the triangulated map of a second
  reconstruction with the three rules off): ``support`` (outlier support), ``edge`` (flying
  pixels), ``grazing`` (grazing views).

Each stage prints its count, the median distance to the truth's silhouette (px) and the share
of pixels that the right camera sees at grazing incidence (cosine of the view angle < 0.2,
from the truth's normals); the clean-up rules also the median error (mm) of the points they
drop (are they bad points?).  A second table puts every truth-valid pixel that the codec itself
loses (not only against the default) at its stage.  ``--noise 0`` renders noise-free (what
the codec loses by geometry, not sensor noise).  Renders take tens of seconds each (a minute
or more on a loaded machine).

    PYTHONPATH=. python bench/bench_codec_loss.py [--seeds 2] [--distance 350] [--noise 1]
"""

from __future__ import annotations

import argparse
from dataclasses import replace

import cv2
import numpy as np

from hil_sim.render import simulate_capture
from scanner.codecs.base import FLAG_ORDER
from scanner.codecs.heterodyne import heterodyne_sequence
from scanner.codecs.stereo_phase import stereo_phase_sequence
from scanner.patterns import default_pattern_set
from scanner.reconstruct import Reconstructor
from scanner.stereo import reject_edge_pixels, reject_grazing, remove_outliers

STAGES = ("decode", "unwrap", "unmatched", "lr/projector", "support", "edge", "grazing")
CLEANUP = ("support", "edge", "grazing")


def _run(seq, seed: int, distance: float, noise: float):
    res = simulate_capture("head", distance, seed=seed, pattern_set=seq, noise=noise)
    rec = Reconstructor(res.capture.calibration, seq)
    out = rec.reconstruct(res.capture.left, res.capture.right)
    pre = rec.decode(res.capture.left).flags  # before any stereo unwrap
    pix = out.cloud.fields["pixel"].astype(np.int64)
    cov = np.zeros(pre.shape, bool)
    cov[pix[:, 1], pix[:, 0]] = True
    # the triangulated map before the clean-up: the same reconstruction with its rules off
    p = rec.params
    off = Reconstructor(res.capture.calibration, seq, params=replace(
        p, outlier_min_support=0, edge_tolerance_mm=0.0, min_view_cos=0.0))
    tri = off.reconstruct(res.capture.left, res.capture.right).point_map
    have = ~np.isnan(tri[..., 2])
    sup = remove_outliers(tri, p.outlier_radius, p.outlier_max_dz_mm, p.outlier_min_support) & have
    edge = reject_edge_pixels(tri, sup, p.edge_tolerance_mm)
    graz = edge.copy()
    reject_grazing(tri, graz, rec.right_centre, p.min_view_cos)
    return res, out, pre, cov, (tri, have, sup, edge, graz)


def _stage(out, pre: np.ndarray, rules) -> np.ndarray:
    """(H, W) int: the index into STAGES of the first stage that drops each pixel (-1: kept)."""
    st = np.full(pre.shape, -1, np.int8)
    fl = out.left_decode.flags
    m = out.masks
    _, have, sup, edge, graz = rules
    st[have & ~graz] = 6
    st[have & ~edge] = 5
    st[have & ~sup] = 4
    st[~m["triangulated"]] = 3
    st[~m["matched"]] = 2
    st[(pre == 0) & (fl != 0)] = 1
    st[pre != 0] = 0
    return st


def _describe(m: np.ndarray, i: int, rules, dist: np.ndarray, rcos: np.ndarray, gt: np.ndarray) -> str:
    """The pixels ``m`` dropped at stage ``i``: silhouette distance, right grazing share and, for
    a clean-up rule, the median error (mm) of the points it drops."""
    extra = f" ({np.median(dist[m]):.1f} px, {100 * np.mean(rcos[m] < 0.2):.0f} %"
    if STAGES[i] in CLEANUP:
        err = np.linalg.norm(rules[0][m].astype(np.float64) - gt[m], axis=1)
        extra += f", {np.nanmedian(err):.2f} mm"
    return extra + ")"


def _view_cos(points: np.ndarray, centre: np.ndarray) -> np.ndarray:
    p = points.astype(np.float64)
    n = np.cross(np.gradient(p, axis=1), np.gradient(p, axis=0))
    n /= np.linalg.norm(n, axis=-1, keepdims=True)
    v = centre - p
    v /= np.linalg.norm(v, axis=-1, keepdims=True)
    return np.abs(np.sum(n * v, -1))


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--seeds", default="2", help="comma-separated head seeds")
    ap.add_argument("--distance", type=float, default=350.0, help="head distance, mm")
    ap.add_argument("--noise", type=float, default=1.0, help="sensor noise scale (0: noise-free)")
    args = ap.parse_args()
    w, h = 1280, 800
    codecs = {"heterodyne": heterodyne_sequence(w, h), "stereo-phase": stereo_phase_sequence(w, h)}
    print(f"head at {args.distance:g} mm, full rig 1280x800, noise x{args.noise:g}, default params")
    print("| seed | codec | complete % (default) | lost | gained | net pt | stage: lost / gained "
          "(silhouette px median, right grazing %[, dropped points' median error mm]) |")
    print("|---:|---|---:|---:|---:|---:|---|")
    own = []
    for seed in (int(s) for s in args.seeds.split(",")):
        res, dout, dpre, dcov, drules = _run(default_pattern_set(w, h).sequence(), seed, args.distance,
                                             args.noise)
        truth = res.ground_truth.left
        valid = truth.valid
        calib = res.capture.calibration
        rcos = _view_cos(truth.points, -calib.R.T @ calib.T)
        dist = cv2.distanceTransform(valid.astype(np.uint8), cv2.DIST_L2, 3)
        dstage = _stage(dout, dpre, drules)
        n = int(valid.sum())

        def describe(m, i, rules, dist=dist, rcos=rcos, gt=truth.points) -> str:
            return _describe(m, i, rules, dist, rcos, gt)

        runs = [("default", dout, dpre, dcov, drules, dstage)]
        for name, seq in codecs.items():
            _, out, pre, cov, rules = _run(seq, seed, args.distance, args.noise)
            stage = _stage(out, pre, rules)
            runs.append((name, out, pre, cov, rules, stage))
            lost = valid & dcov & ~cov
            gain = valid & cov & ~dcov
            parts = []
            for i, s in enumerate(STAGES):
                lm, gm = lost & (stage == i), gain & (dstage == i)
                if not (lm.any() or gm.any()):
                    continue
                why = describe(lm, i, rules) if lm.any() else ""
                parts.append(f"{s} {int(lm.sum())}{why} / {int(gm.sum())}")
            order = int(np.count_nonzero(valid & ((pre & FLAG_ORDER) != 0)))
            print(f"| {seed} | {name} | {100 * np.count_nonzero(cov & valid) / n:.2f} "
                  f"({100 * np.count_nonzero(dcov & valid) / n:.2f}) | {int(lost.sum())} | {int(gain.sum())} "
                  f"| {100 * (int(gain.sum()) - int(lost.sum())) / n:+.3f} | {'; '.join(parts)}; "
                  f"decode order flags on valid px: {order}; orders repaired: "
                  f"{out.stats.get('repaired_orders')} |", flush=True)
        for name, _out, _pre, cov, rules, stage in runs:
            lost = valid & ~cov
            parts = [f"{s} {100 * np.count_nonzero(lost & (stage == i)) / n:.2f}"
                     + (describe(lost & (stage == i), i, rules) if (lost & (stage == i)).any() else "")
                     for i, s in enumerate(STAGES) if (lost & (stage == i)).any()]
            own.append(f"| {seed} | {name} | {100 * np.count_nonzero(lost) / n:.2f} | {'; '.join(parts)} |")
    print()
    print("Every truth-valid pixel a code loses, % of the valid pixels by stage "
          "(silhouette px median, right grazing %[, dropped points' median error mm]):")
    print("| seed | codec | lost % | stages |")
    print("|---:|---|---:|---|")
    for line in own:
        print(line)

if __name__ == "__main__":
    main()
