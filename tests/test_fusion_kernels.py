"""The fusion pipeline's numba kernels and the implicit-surface mesher against exact answers:
grid normals of an organised plane and sphere, the near-point hash against brute force, voxel
components of separated blobs, the MLS mesh of a noisy sphere (radius, orientation, noise), the
block-grid marching cubes (closed, consistently wound, open3d's vertices)."""

from __future__ import annotations

import numpy as np

from scanner.fusion.kernels import grid_normals, marching_cubes, mesh_components, near_any, voxel_components
from scanner.fusion.mesh import mesh_from_sdf


def _organised_sphere(r: float = 40.0, z0: float = 300.0, f: float = 1400.0, noise: float = 0.0):
    """A sphere seen by a pinhole camera at the origin: one point per pixel, (u, v) pixels."""
    u, v = np.meshgrid(np.arange(-120, 121), np.arange(-120, 121))
    d = np.stack([u / f, v / f, np.ones_like(u, float)], -1).reshape(-1, 3)
    d /= np.linalg.norm(d, axis=1, keepdims=True)
    c = np.array([0.0, 0.0, z0])
    b = d @ c
    disc = b * b - (c @ c - r * r)
    ok = disc > 0
    t = b[ok] - np.sqrt(disc[ok])
    pts = d[ok] * t[:, None]
    if noise:
        pts += d[ok] * np.random.default_rng(0).normal(0, noise, len(t))[:, None]
    pix = np.stack([u.ravel()[ok] + 120, v.ravel()[ok] + 120], 1)
    return pts, pix, c


def test_grid_normals_of_a_sphere_point_outwards_to_the_camera():
    pts, pix, c = _organised_sphere()
    n, ok = grid_normals(pix, pts)
    assert ok.mean() > 0.99
    true = (pts - c) / np.linalg.norm(pts - c, axis=1, keepdims=True)
    cos = np.einsum("ij,ij->i", n[ok], true[ok])
    assert np.percentile(np.degrees(np.arccos(np.clip(cos, -1, 1))), 95) < 1.0
    assert np.all(np.einsum("ij,ij->i", n[ok], -pts[ok]) > 0)  # towards the camera


def test_near_any_matches_brute_force():
    rng = np.random.default_rng(1)
    ref = rng.uniform(-20, 20, (3000, 3))
    q = rng.uniform(-22, 22, (2000, 3))
    d = near_any(q, ref, 1.5)
    brute = np.sqrt(((q[:, None, :] - ref[None]) ** 2).sum(-1)).min(1)
    close = brute < 1.5
    assert np.allclose(d[close], brute[close])
    assert np.all(np.isinf(d[~close]))


def test_voxel_components_separate_blobs_by_gap():
    a = np.stack(np.meshgrid(np.arange(5), np.arange(5), np.arange(2), indexing="ij"), -1).reshape(-1, 3)
    b = a + np.array([8, 0, 0])  # gap of 4 voxels: a separate component at radius 2.5
    c = a + np.array([0, 7, 0])  # gap of 3 voxels (7 - 4 - 1 + 1 > 2.5): separate too
    lab = voxel_components(np.vstack([a, b, c]), 2.5)
    assert len(np.unique(lab)) == 3
    assert len(np.unique(lab[: len(a)])) == 1
    lab2 = voxel_components(np.vstack([a, a + np.array([6, 0, 0])]), 2.5)  # gap 2 voxels: joined
    assert len(np.unique(lab2)) == 1


def test_mls_mesh_of_a_noisy_sphere_is_accurate_and_oriented():
    rng = np.random.default_rng(0)
    c = np.array([3.1, -2.2, 100.3])
    r = 20.0
    d = rng.normal(size=(150000, 3))
    d /= np.linalg.norm(d, axis=1, keepdims=True)
    pts = c + r * d + rng.normal(0, 0.03, (len(d), 1)) * d
    mesh, _facts = mesh_from_sdf(pts, d, np.ones(len(d)), 0.5, 1.1)
    v = np.asarray(mesh.vertices)
    err = np.linalg.norm(v - c, axis=1) - r
    assert np.sqrt(np.mean(err**2)) < 0.012  # mm: noise 0.03 averaged down, curvature bias h^2/8R
    mesh.compute_triangle_normals()
    tc = v[np.asarray(mesh.triangles)].mean(1)
    assert np.mean(np.einsum("ij,ij->i", np.asarray(mesh.triangle_normals), tc - c) > 0) > 0.999
    area = float(mesh.get_surface_area())
    assert abs(area / (4 * np.pi * r * r) - 1) < 0.01
    _lab, areas = mesh_components(v, np.asarray(mesh.triangles))
    assert len(areas) == 1


def test_mls_mesh_covers_only_where_points_are():
    # a half sphere: the mesh must not close the unseen half (no surface where no view saw it)
    rng = np.random.default_rng(2)
    d = rng.normal(size=(80000, 3))
    d[:, 2] = -np.abs(d[:, 2])
    d /= np.linalg.norm(d, axis=1, keepdims=True)
    c = np.array([0.0, 0.0, 200.0])
    mesh, _ = mesh_from_sdf(c + 20.0 * d, d, np.ones(len(d)), 0.5, 1.1)
    v = np.asarray(mesh.vertices)
    assert v[:, 2].max() < c[2] + 1.0


def test_nearest_index_matches_brute_force():
    from scanner.fusion.kernels import PointHash, nearest

    rng = np.random.default_rng(3)
    ref = rng.uniform(0, 10, (3000, 3))
    q = rng.uniform(0, 10, (500, 3))
    d, idx = nearest(q, ref, 0.5)
    full = np.linalg.norm(q[:, None] - ref[None], axis=2)
    best = full.argmin(axis=1)
    close = full.min(axis=1) < 0.5
    assert np.array_equal(idx >= 0, close)
    assert np.array_equal(idx[close], best[close])
    assert np.allclose(d[close], full.min(axis=1)[close])
    _, idx2 = PointHash(ref, 0.5).query(q)
    assert np.array_equal(idx2, idx)


def test_joint_refinement_recovers_known_poses_of_a_noisy_sphere_patchwork():
    """Three overlapping noisy caps of a bumpy sphere, poses perturbed by ~0.05 mm / 0.03 deg:
    the joint refinement brings them back to < 0.02 mm RMS (view 0 fixed; it converges to about
    0.013 mm here, the floor of nearest-point correspondences on this 0.4 mm-spaced cloud)."""
    import cv2

    from scanner.fusion.register import RegisterParams, refine_joint

    rng = np.random.default_rng(5)
    u = rng.normal(size=(120000, 3))
    u /= np.linalg.norm(u, axis=1, keepdims=True)
    r = 40 + 1.5 * np.sin(5 * u[:, 0]) * np.cos(4 * u[:, 1]) + np.sin(3 * u[:, 2])
    pts = u * r[:, None]
    from scanner.fusion.mesh import point_normals

    nrm = point_normals(pts)  # PCA normals (towards the centre; the sign does not matter here)
    caps = [u[:, 2] > 0.2, u[:, 0] > 0.2, (u[:, 0] + u[:, 2]) > 0.3]
    subjects, normals, truth = [], [], []
    for k, cap in enumerate(caps):
        R = cv2.Rodrigues(np.radians([0, 25.0 * k, 5.0 * k]).reshape(3, 1))[0]
        t = np.array([3.0 * k, -2.0 * k, 300.0])
        T = np.eye(4)
        T[:3, :3], T[:3, 3] = R, t  # world (= view 0 frame) -> this view's frame
        p = pts[cap] @ R.T + t + rng.normal(0, 0.02, (int(cap.sum()), 3))
        subjects.append(p)
        normals.append(nrm[cap] @ R.T)
        truth.append(np.linalg.inv(T))
    base = truth[0]
    truth = [np.linalg.inv(base) @ T for T in truth]  # view k -> view 0
    start = [truth[0]]
    for T in truth[1:]:
        d = np.eye(4)
        d[:3, :3] = cv2.Rodrigues(rng.normal(0, np.radians(0.03), (3, 1)))[0]
        d[:3, 3] = rng.normal(0, 0.05, 3)
        start.append(d @ T)
    out = refine_joint(subjects, normals, start, [(0, 1), (0, 2), (1, 2)], RegisterParams())

    def err(P):
        e = []
        for k in (1, 2):
            x = subjects[k][::50]
            d = x @ (P[k][:3, :3] - truth[k][:3, :3]).T + (P[k][:3, 3] - truth[k][:3, 3])
            e.append(np.sqrt(np.mean(np.sum(d * d, 1))))
        return max(e)

    assert err(start) > 0.04
    assert err(out) < 0.02 and err(out) < err(start) / 3
    assert np.allclose(out[0], np.eye(4))


def test_closed_form_smallest_eigenvector_matches_eigh():
    """The grid normals' closed-form 3x3 solver against numpy: random rotations, eigenvalues
    over nine decades (flat patches: the smallest near zero), distinct smallest eigenvalue."""
    from scanner.fusion.kernels import _smallest_eigvec

    rng = np.random.default_rng(3)
    worst = 0.0
    for _ in range(3000):
        R = np.linalg.qr(rng.normal(size=(3, 3)))[0]
        ev = np.sort(rng.uniform(0.1, 1.0, 3)) * rng.choice([1e-4, 1.0, 1e3])
        ev[0] *= rng.choice([1.0, 1e-3, 1e-8])
        ev[0] = min(ev[0], 0.5 * ev[1])
        A = R @ np.diag(ev) @ R.T
        n = np.array(_smallest_eigvec(A[0, 0], A[0, 1], A[0, 2], A[1, 1], A[1, 2], A[2, 2]))
        assert abs(np.linalg.norm(n) - 1) < 1e-9
        worst = max(worst, 1 - abs(float(n @ np.linalg.eigh(A)[1][:, 0])))
    assert worst < 1e-9


def test_neighbours_in_input_order_get_the_global_registration_the_rest_the_composed_pose(monkeypatch):
    """Likely neighbours first: the pairs of consecutive inputs get the global (coarse) stage; when
    their agreeing solutions connect every view, every other pair is verified from the pose
    composed along them (no global registration).  When they do not, every pair gets the coarse
    stage, and a pair whose RANSAC and FGR solutions disagree is refined only if the agreeing
    pairs leave a view unconnected."""
    from scanner.fusion import register as reg

    def run(disagree: set[tuple[int, int]]) -> tuple[list, list, list, list]:
        coarse, fine, composed = [], [], []
        monkeypatch.setattr(reg, "_Levels", lambda s, n, p, rng: None)

        def crs(a, b, i, j, p):
            coarse.append((i, j))
            return "ransac", np.eye(4), 0.5, "fgr", np.eye(4), 0.5, 100.0 if (i, j) in disagree else 0.0

        def fn(a, b, i, j, p, c):
            fine.append((i, j))
            return reg.PairResult(i, j, np.eye(4), 0.5, 0.03, np.eye(6), True)

        def cmp(a, b, i, j, p, T0):
            composed.append((i, j))
            return reg.PairResult(i, j, np.asarray(T0), 0.4, 0.03, np.eye(6), True)

        monkeypatch.setattr(reg, "_coarse_pair", crs)
        monkeypatch.setattr(reg, "_fine_pair", fn)
        monkeypatch.setattr(reg, "composed_pair", cmp)
        pts = [np.random.default_rng(k).normal(size=(200, 3)) for k in range(3)]
        nrm = [np.tile([0.0, 0.0, -1.0], (200, 1)) for _ in range(3)]
        poses, pairs, _ = reg.register_views(pts, nrm, reg.RegisterParams(joint_iterations=0))
        assert all(T is not None for T in poses)
        return sorted(coarse), sorted(fine), sorted(composed), pairs

    coarse, fine, composed, pairs = run(set())
    assert coarse == fine == [(0, 1), (1, 2)] and composed == [(0, 2)]
    assert next(q for q in pairs if (q.i, q.j) == (0, 2)).accepted
    # a neighbour pair disagrees: all pairs get the coarse stage; (0, 2) agrees and connects view 2
    coarse, fine, composed, pairs = run({(1, 2)})
    assert coarse == [(0, 1), (0, 2), (1, 2)] and fine == [(0, 1), (0, 2)] and composed == []
    skipped = next(q for q in pairs if (q.i, q.j) == (1, 2))
    assert not skipped.accepted and "not used" in skipped.note
    coarse, fine, composed, _ = run({(0, 1), (0, 2)})  # view 0 reachable only through disagreeing pairs
    assert fine == [(0, 1), (0, 2), (1, 2)] and composed == []


def test_voxel_average_matches_a_per_voxel_reference():
    """Weighted mean position and unit normal, summed weight and distinct views per voxel, in
    voxel-key order, against a plain per-voxel loop."""
    from scanner.fusion.kernels import voxel_average

    rng = np.random.default_rng(5)
    n = 4000
    pts = rng.uniform(-3, 3, (n, 3))
    nrm = rng.normal(size=(n, 3))
    w = rng.uniform(0.01, 1, n)
    vid = rng.integers(0, 4, n)
    lin = np.floor(pts / 1.0).astype(np.int64) @ np.array([100, 10, 1]) + 555
    fp, fn, ws, seen = voxel_average(np.argsort(lin, kind="stable"), lin, pts, nrm, w, vid, 4)
    keys = np.unique(lin)
    assert len(fp) == len(keys)
    for g, key in enumerate(keys):
        sel = lin == key
        assert np.isclose(ws[g], w[sel].sum())
        assert np.allclose(fp[g], (w[sel, None] * pts[sel]).sum(0) / w[sel].sum())
        m = (w[sel, None] * nrm[sel]).sum(0)
        assert np.allclose(fn[g], m / np.linalg.norm(m))
        assert seen[g] == len(np.unique(vid[sel]))


def test_fuse_points_matches_a_numpy_reference():
    """The fused cloud of posed views (weights ``confidence x cos^2`` of the viewing angle, points
    under 1e-3 dropped, 0.4 mm voxel average) equals a plain numpy computation of the same."""
    from scanner.fusion.mesh import fuse_points
    from scanner.fusion.register import _exp_se3

    rng = np.random.default_rng(11)
    views = []
    for k in range(3):
        pts = rng.uniform(-6, 6, (3000, 3)) + np.array([0.0, 0.0, 300.0])
        nrm = rng.normal(size=(3000, 3))
        nrm /= np.linalg.norm(nrm, axis=1, keepdims=True)
        conf = rng.uniform(0, 1, 3000)
        T = _exp_se3(rng.normal(scale=[0.01, 0.01, 0.01, 1, 1, 1]), np.zeros(3)) if k else np.eye(4)
        views.append((pts, nrm, conf, T))
    fp, fn, fw, seen = fuse_points(views, 0.4)
    P, N, W, V, OK = [], [], [], [], []
    for k, (pts, nrm, conf, T) in enumerate(views):
        cos = np.clip(np.einsum("ij,ij->i", nrm, -pts / np.linalg.norm(pts, axis=1, keepdims=True)), 0, 1)
        w = conf * cos**2
        ok = w > 1e-3
        OK.append(ok)
        P.append(pts[ok] @ T[:3, :3].T + T[:3, 3])
        N.append(nrm[ok] @ T[:3, :3].T)
        W.append(w[ok])
        V.append(np.full(int(ok.sum()), k))
    P, N, W, V = np.vstack(P), np.vstack(N), np.concatenate(W), np.concatenate(V)
    q = np.floor(P / 0.4).astype(np.int64)
    q -= q.min(axis=0)
    d = q.max(axis=0) + 1
    lin = (q[:, 0] * d[1] + q[:, 1]) * d[2] + q[:, 2]
    keys, inv = np.unique(lin, return_inverse=True)
    assert len(fp) == len(keys) and 0 < (seen >= 2).sum() < len(keys)
    ws = np.bincount(inv, weights=W)
    assert np.allclose(fw, ws)
    ref = np.stack([np.bincount(inv, weights=W * P[:, c]) for c in range(3)], 1) / ws[:, None]
    assert np.allclose(fp, ref, atol=1e-9)
    nref = np.stack([np.bincount(inv, weights=W * N[:, c]) for c in range(3)], 1)
    assert np.allclose(fn, nref / np.linalg.norm(nref, axis=1, keepdims=True), atol=1e-9)
    assert np.array_equal(seen, [len(np.unique(V[inv == g])) for g in range(len(keys))])
    # the raw points each fused point stands for (a binned view's counts; None: one each)
    cnts = [rng.integers(1, 5, 3000).astype(float), None, rng.integers(1, 3, 3000).astype(float)]
    raw: list = list(cnts)
    fuse_points(views, 0.4, raw)
    C = np.concatenate([(np.ones(3000) if c is None else c)[OK[k]] for k, c in enumerate(cnts)])
    assert len(raw) == 1 and np.allclose(raw[0], np.bincount(inv, weights=C))


def test_mean_weight_cut_is_a_quality_test_not_a_quantity_test():
    """mesh.mean_weight_keep drops the surface whose raw measurements are all very grazing (mean
    ``confidence x cos^2`` per measurement under 1 % of the median), however finely it is
    sampled; the weighted sum per fused point alone would keep a finely sampled grazing strip."""
    from scanner.fusion.mesh import mean_weight_keep

    x, y = np.meshgrid(np.arange(0, 60, 0.4), np.arange(0, 20, 0.4))
    p = np.stack([x.ravel(), y.ravel(), np.zeros(x.size)], 1)
    grazing = p[:, 0] >= 50  # seen only at about 87 deg (cos^2 0.002), 8 raw points per fused one
    raw = np.where(grazing, 8.0, np.where(p[:, 0] < 25, 4.0, 1.0))
    w = raw * np.where(grazing, 0.002, 0.5)
    keep = mean_weight_keep(p, w, raw, 1.1, 0.01)
    assert keep[p[:, 0] < 49].all() and not keep[p[:, 0] > 51].any()
    # counted per fused point instead (no raw counts), the dense grazing strip would be kept
    assert mean_weight_keep(p, w, None, 1.1, 0.01)[p[:, 0] > 51].all()


def test_point_to_plane_system_matches_numpy(monkeypatch):
    """The ICP's normal equations from one numba pass equal the numpy computation (nearest target
    point within tol, residual along its normal, Tukey weight, small-motion Jacobian); the
    parallel query path gives the serial one's answers."""
    from scanner.fusion import kernels
    from scanner.fusion.register import _exp_se3

    rng = np.random.default_rng(8)
    tgt = rng.uniform(-10, 10, (5000, 3)) * [1, 1, 0.05] + [0, 0, 300]
    nrm = rng.normal(size=(5000, 3)) * [0.1, 0.1, 1]
    nrm /= np.linalg.norm(nrm, axis=1, keepdims=True)
    src = tgt[rng.choice(5000, 2000)] + rng.normal(0, 0.3, (2000, 3))
    T = _exp_se3(np.array([0.002, -0.001, 0.003, 0.2, -0.1, 0.3]), np.zeros(3))
    h = kernels.PointHash(tgt, 1.0)
    H, g, m = kernels.point_to_plane_system(h, nrm, src, T)
    ps = src @ T[:3, :3].T + T[:3, 3]
    _, idx = h.query(ps)
    ok = idx >= 0
    assert m == ok.sum() and 0 < m < len(src)
    ps, nq = ps[ok], nrm[idx[ok]]
    r = np.einsum("ij,ij->i", ps - tgt[idx[ok]], nq)
    w = np.where(np.abs(r) < 1.0, (1 - r**2) ** 2, 0.0)
    J = np.hstack([np.cross(ps, nq), nq])
    assert np.allclose(H, (J * w[:, None]).T @ J, rtol=1e-9, atol=1e-9)
    assert np.allclose(g, (J * w[:, None]).T @ r, rtol=1e-9, atol=1e-9)
    monkeypatch.setattr(kernels, "_PARALLEL_QUERIES", 1)
    _d2, idx2 = h.query(ps)
    assert np.array_equal(idx2, idx[ok])


def test_voxel_runs_match_numpy_unique():
    """Occupied voxels in key order, each point's voxel and the voxel centroids as np.unique and
    bincount give them (points in runs and scattered, negative coordinates)."""
    from scanner.fusion.kernels import voxel_runs

    rng = np.random.default_rng(2)
    pts = np.vstack([np.repeat(rng.uniform(-50, 50, (300, 3)), 4, axis=0), rng.uniform(-50, 50, (3000, 3))])
    cells, inv, cent, dims = voxel_runs(pts, 3.0)
    q = np.floor(pts / 3.0).astype(np.int64)
    q -= q.min(axis=0)
    assert np.array_equal(dims, q.max(axis=0) + 1)
    uq, uinv = np.unique(q, axis=0, return_inverse=True)
    assert np.array_equal(cells, uq) and np.array_equal(inv, uinv.ravel())
    ref = np.stack([np.bincount(inv, weights=pts[:, c]) for c in range(3)], 1) / np.bincount(inv)[:, None]
    assert np.allclose(cent, ref, rtol=0, atol=1e-9)


def test_pixel_bins_average_blocks_and_keep_occluding_edges_apart():
    from scanner.fusion.kernels import pixel_bins

    # a plane z = 300 + 0.1 x, one point per pixel, and a 25 mm step at u >= 100 (an occluding edge
    # that cuts the 3 x 3 blocks of columns 99..101)
    u, v = np.meshgrid(np.arange(0, 201), np.arange(0, 61))
    u, v = u.ravel(), v.ravel()
    x, y = (u - 100) * 0.2, (v - 30) * 0.2
    z = 300 + 0.1 * x + np.where(u >= 100, 25.0, 0.0)
    noisy = np.stack([x, y, z + np.random.default_rng(3).normal(0, 0.03, len(z))], 1)
    p, c, n, pix, par = pixel_bins(np.stack([u, v], 1), noisy, np.ones(len(z)), 3, 0.6, 1.5)
    blocks = par < 0
    assert blocks.sum() == 67 * 21 and np.all(c == 1.0)
    assert np.all(par[~blocks] < blocks.sum())  # kept points come after the block points
    assert np.all(np.isin(n[blocks], (1, 2, 3, 6, 9))) and n.sum() <= len(z)
    # each point lies on one of the two surfaces, never between them
    front = 300 + 0.1 * p[:, 0]
    e0, e1 = p[:, 2] - front, p[:, 2] - front - 25
    err = np.where(np.abs(e0) < np.abs(e1), e0, e1)
    assert np.abs(err).max() < 0.1
    assert np.any(np.abs(e1) < 0.1) and np.any(np.abs(e0) < 0.1)
    full = n == 9  # noise averaged over the 9 raw points of a whole block
    assert np.std(err[full]) < 0.03 / 2.5
    assert np.array_equal(np.unique(pix[blocks, 0]), np.arange(67))
    assert np.array_equal(np.unique(pix[blocks, 1]), np.arange(21))
    # a steep slope (the block spans 0.2 x 3 mm): its points are kept as they are, none averaged
    # across the slope, each with its block point as parent
    steep = np.stack([x, y, 300 + 3.0 * (u % 3) + 0.1 * x], 1)
    p, c, n, pix, par = pixel_bins(np.stack([u, v], 1), steep, np.ones(len(z)), 3, 0.6, 10.0)
    kept = par >= 0
    assert n[~kept].sum() + kept.sum() == len(z)  # nothing left out (all within 10 mm)
    assert np.all(np.isin(n[~kept], (1, 3)))  # only the block point's own column averaged
    dz = np.abs(p[kept, 2] - p[par[kept], 2])
    assert np.all((dz > 2.9) & (dz < 3.1))


def test_bin_view_bins_only_fine_pixels_and_keeps_the_raw_count():
    from scanner.fusion.views import View, bin_view, pixel_footprint, subject_normals

    pts, pix, _c = _organised_sphere(r=40.0, z0=150.0, f=1400.0, noise=0.01)  # ~0.08 mm pixels
    order = np.lexsort((pix[:, 0], pix[:, 1]))  # raster order, as reconstruct writes clouds
    pts, pix = pts[order], pix[order]
    v = View("s", pts.copy(), np.full(len(pts), 0.5), pix.copy())
    fp = pixel_footprint(v)
    assert 0.05 < fp < 0.12
    b = bin_view(v, 0.3)
    assert b == round(0.3 / fp) and v.count is not None and v.parent is not None
    assert len(v.points) < len(pts) / 4
    assert int(v.count.sum()) >= 0.995 * len(pts)  # one surface: (nearly) every raw point counted
    assert np.allclose(v.weight(), 0.5 * v.count)
    r = np.linalg.norm(v.points - np.array([0.0, 0.0, 150.0]), axis=1)
    assert np.abs(r - 40.0).max() < 0.05
    v.subject = np.ones(len(v.points), bool)
    n, ok = subject_normals(v)
    true = (v.points - np.array([0.0, 0.0, 150.0])) / r[:, None]
    assert ok.mean() > 0.99 and np.percentile(np.einsum("ij,ij->i", n[ok], true[ok]), 5) > 0.99
    coarse = View("c", pts.copy(), np.ones(len(pts)), pix.copy())
    assert bin_view(coarse, 0.1) == 1 and coarse.count is None and len(coarse.points) == len(pts)


def _block_field(fn, lo_mm: float, hi_mm: float, vs: float = 0.5, res: int = 8):
    """Every block of res^3 voxels between lo_mm and hi_mm (each axis), in a shuffled order, and
    fn(x, y, z) at the voxels (voxel index x + res*y + res^2*z)."""
    b = np.arange(int(np.floor(lo_mm / (vs * res))), int(np.floor(hi_mm / (vs * res))) + 1)
    keys = np.stack(np.meshgrid(b, b, b, indexing="ij"), -1).reshape(-1, 3)
    keys = keys[np.random.default_rng(5).permutation(len(keys))]
    i = np.arange(res ** 3)
    loc = np.stack([i % res, (i // res) % res, i // (res * res)], -1)
    x = (keys[:, None, :] * res + loc[None]) * vs
    return keys.astype(np.int32), fn(x[..., 0], x[..., 1], x[..., 2]).astype(np.float32)


def _closed_and_wound(tri: np.ndarray) -> bool:
    """Every directed edge once, and its reverse once: closed, consistently oriented."""
    e = np.concatenate([tri[:, [0, 1]], tri[:, [1, 2]], tri[:, [2, 0]]]).astype(np.int64)
    key = e[:, 0] * (tri.max() + 1) + e[:, 1]
    rev = e[:, 1] * (tri.max() + 1) + e[:, 0]
    return len(np.unique(key)) == len(key) and bool(np.all(np.isin(rev, key)))


def test_marching_cubes_closed_oriented_and_as_open3d():
    c, r = np.array([0.37, -0.21, 0.13]), 6.0

    def bumpy(x, y, z):  # a sphere with ripples of about a voxel: ambiguous cells occur
        d = np.sqrt((x - c[0]) ** 2 + (y - c[1]) ** 2 + (z - c[2]) ** 2)
        return d - r + 0.35 * np.sin(3.1 * x) * np.sin(2.7 * y) * np.sin(2.9 * z)

    for fn, tol in ((lambda x, y, z: np.sqrt((x - c[0]) ** 2 + (y - c[1]) ** 2 + (z - c[2]) ** 2) - r, 0.02),
                    (bumpy, None)):
        keys, f = _block_field(fn, -9.0, 9.0)
        v, tri = marching_cubes(keys, f, np.ones(f.shape, bool), 0.5)
        assert len(tri) > 1000 and _closed_and_wound(tri)
        assert np.unique(tri).size == len(v)  # no unused vertices
        n = np.cross(v[tri[:, 1]] - v[tri[:, 0]], v[tri[:, 2]] - v[tri[:, 0]])
        if tol is not None:  # a sphere: vertices on it, normals outwards
            assert np.abs(np.linalg.norm(v - c, axis=1) - r).max() < tol
            assert np.all(np.einsum("ij,ij->i", n, v[tri].mean(1) - c) > 0)
        # the vertices of open3d's block-grid extraction of the same field (its tsdf: f / 1 mm)
        import open3d as o3d
        import open3d.core as o3c

        vbg = o3d.t.geometry.VoxelBlockGrid(("tsdf", "weight"), (o3c.float32, o3c.float32), ((1), (1)),
                                            0.5, 8, len(keys) + 16, o3c.Device("CPU:0"))
        kt = o3c.Tensor(np.ascontiguousarray(keys))
        vbg.hashmap().activate(kt)
        buf = vbg.hashmap().find(kt)[0].to(o3c.int64).numpy()
        vbg.attribute("tsdf").numpy().reshape(-1, 512)[buf] = np.clip(f, -1, 1)
        vbg.attribute("weight").numpy().reshape(-1, 512)[buf] = 1.0
        ref = np.asarray(vbg.extract_triangle_mesh(weight_threshold=0.5).to_legacy().vertices)
        assert len(ref) == len(v)
        a = np.lexsort(np.round(ref, 3).T)
        b = np.lexsort(np.round(v, 3).T)
        assert np.abs(ref[a] - v[b]).max() < 1e-4


def test_marching_cubes_stops_at_unused_voxels():
    # a plane z = 0.3 through the grid; the voxels with x < 0 unused: no triangle there, and the
    # mesh's boundary (edges of one triangle) lies at the first cells whose corners are all used
    keys, f = _block_field(lambda x, y, z: z - 0.3, -6.0, 6.0)
    i = np.arange(512)
    x = (keys[:, None, 0] * 8 + (i % 8)[None]) * 0.5
    v, tri = marching_cubes(keys, f, x >= 0, 0.5)
    assert len(tri) > 0 and v[:, 0].min() >= 0.0
    assert np.allclose(v[:, 2], 0.3, atol=1e-6)
    n = np.cross(v[tri[:, 1]] - v[tri[:, 0]], v[tri[:, 2]] - v[tri[:, 0]])
    assert np.all(n[:, 2] > 0)  # towards the positive side
    area = 0.5 * np.linalg.norm(n, axis=1).sum()
    assert abs(area - (v[:, 0].max() - v[:, 0].min()) * np.ptp(v[:, 1])) < 1e-6


def test_fpfh_matches_open3d():
    """The numba FPFH gives open3d's compute_fpfh_feature (hybrid search) on a bumpy surface: points
    with more than max_nn neighbours in the radius, isolated points with none, normals both ways."""
    import open3d as o3d

    from scanner.fusion.kernels import fpfh

    rng = np.random.default_rng(4)
    xy = rng.uniform(-60, 60, (2500, 2))
    z = 8 * np.sin(xy[:, 0] / 9) * np.cos(xy[:, 1] / 13) + rng.normal(0, 0.3, len(xy))
    pts = np.vstack([np.column_stack([xy, z]), [[500.0, 500.0, 500.0], [900.0, 0.0, 0.0]]])
    pc = o3d.geometry.PointCloud(o3d.utility.Vector3dVector(pts))
    pc.estimate_normals(o3d.geometry.KDTreeSearchParamKNN(15))
    nrm = np.asarray(pc.normals) * rng.choice([-1.0, 1.0], (len(pts), 1))
    pc.normals = o3d.utility.Vector3dVector(nrm)
    for radius, max_nn in ((12.0, 100), (12.0, 30), (5.0, 100)):
        ref = np.asarray(o3d.pipelines.registration.compute_fpfh_feature(
            pc, o3d.geometry.KDTreeSearchParamHybrid(radius=radius, max_nn=max_nn)).data)
        mine = fpfh(pts, nrm, radius, max_nn)
        assert mine.shape == ref.shape == (33, len(pts))
        assert np.abs(mine - ref).max() < 1e-9
        assert not mine[:, -2:].any()  # no neighbours: no histogram


def test_count_near_counts_the_queries_with_a_partner():
    """count_near (first partner found, no nearest search) counts exactly the queries whose
    nearest-point query finds a point within tol, against brute force too."""
    from scanner.fusion.kernels import PointHash, count_near, near_mask

    rng = np.random.default_rng(7)
    ref = rng.uniform(-20, 20, (4000, 3))
    q = np.vstack([ref[:500] + rng.normal(0, 0.6, (500, 3)), rng.uniform(-30, 30, (3000, 3))])
    for tol in (0.3, 1.0, 2.5):
        h = PointHash(ref, tol)
        brute = int((np.sqrt(((q[:, None, :] - ref[None, :, :]) ** 2).sum(-1)).min(1) < tol).sum())
        assert count_near(h, q) == int(np.isfinite(h.query(q)[0]).sum()) == brute
        assert np.array_equal(near_mask(h, q), np.isfinite(h.query(q)[0]))
        assert 0 < brute < len(q)
    assert count_near(PointHash(ref, 1.0), np.zeros((0, 3))) == 0


def test_joint_blocks_match_the_dense_normal_equations():
    """joint_blocks gives the blocks of J^T W J and J^T W r of the stacked (source, target)
    Jacobians with Tukey weights, rows beyond the kernel left out."""
    from scanner.fusion.kernels import joint_blocks

    rng = np.random.default_rng(3)
    m = 500
    ps = rng.normal(0, 40, (m, 3))
    q = ps + rng.normal(0, 0.1, (m, 3))
    nt = rng.normal(size=(m, 3))
    nt /= np.linalg.norm(nt, axis=1, keepdims=True)
    r = rng.normal(0, 0.05, m)
    r[:20] = 0.5  # beyond the kernel: no weight
    w = rng.uniform(0.2, 1.0, m)
    k = 0.2
    Hss, Hst, Htt, gs, gt = joint_blocks(ps, q, nt, w, r, k)
    wt = w * np.where(np.abs(r) < k, (1 - (r / k) ** 2) ** 2, 0.0)
    J = np.hstack([np.cross(ps, nt), nt, -np.cross(q, nt), -nt])
    H = (J * wt[:, None]).T @ J
    g = J.T @ (wt * r)
    assert np.allclose(Hss, H[:6, :6], rtol=1e-10, atol=1e-9)
    assert np.allclose(Hst, H[:6, 6:], rtol=1e-10, atol=1e-9)
    assert np.allclose(Htt, H[6:, 6:], rtol=1e-10, atol=1e-9)
    assert np.allclose(gs, g[:6], rtol=1e-10, atol=1e-12) and np.allclose(gt, g[6:], rtol=1e-10, atol=1e-12)
    assert not np.allclose(joint_blocks(ps, q, nt, w, r, 1.0)[0], Hss)  # the far rows count at k = 1


def test_one_per_pixel_finds_a_repeated_pixel():
    from scanner.fusion.kernels import one_per_pixel

    pix = np.stack(np.meshgrid(np.arange(30), np.arange(20)), -1).reshape(-1, 2)
    assert one_per_pixel(pix) and one_per_pixel(pix[::-1]) and one_per_pixel(pix[:0])
    assert not one_per_pixel(np.vstack([pix, pix[123:124]]))
    assert not one_per_pixel(np.vstack([pix, [[-1, 0]]]))


def test_point_hash_cells_are_a_stable_sort_of_the_cell_keys():
    """PointHash's numba cell sort gives what a stable argsort of the linear cell keys gives
    (points in runs and scattered, negative coordinates, more cells than its first table)."""
    from scanner.fusion.kernels import PointHash

    rng = np.random.default_rng(5)
    ref = np.vstack([np.repeat(rng.uniform(-40, 40, (2000, 3)), 3, axis=0), rng.uniform(-60, 10, (9000, 3))])
    h = PointHash(ref, 0.7)
    c = np.floor(ref / 1.4).astype(np.int64)
    q = c - c.min(axis=0)
    dims = q.max(axis=0) + 1
    lin = (q[:, 0] * dims[1] + q[:, 1]) * dims[2] + q[:, 2]
    order = np.argsort(lin, kind="stable")
    first = np.flatnonzero(np.diff(lin[order], prepend=-1))
    assert np.array_equal(h.order, order) and np.array_equal(h.dims, dims)
    assert np.array_equal(h.lo, c.min(axis=0)) and np.array_equal(h.keys, lin[order][first])
    assert np.array_equal(h.start, np.append(first, len(ref)))
