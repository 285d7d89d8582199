"""numba kernels of the fusion pipeline (mm, the frame of the points given).

* :func:`grid_normals` - normals of an organised cloud from its pixel grid (PCA over a
  ``(2r+1)^2`` pixel window, neighbours farther than ``max_dist_mm`` excluded), no k-d tree;
* :func:`voxel_components` - connected components of occupied voxels (two voxels are connected
  when their integer offsets lie within ``radius`` voxels), union-find on sorted keys;
* :func:`near_any` / :func:`nearest` - for each query point, the distance to (and index of) its
  nearest reference point within ``tol`` mm (a hash of ``tol``-sized cells, 27 neighbour cells
  searched);
* :func:`splat_sdf` - the implicit moving-least-squares surface of oriented points
  (``f(x) = sum_i w_i phi(|x - p_i|) n_i.(x - p_i) / sum_i w_i phi``, ``phi`` a compact
  ``(1 - d^2/h^2)^2`` kernel) splatted onto the voxels of a block-sparse grid;
* :func:`marching_cubes` - the zero level of such a grid as a triangle mesh (case table built
  here from the cube's faces, vertices shared between cells and blocks).
"""

from __future__ import annotations

import threading

import numpy as np
from numba import njit, prange

__all__ = ["PointHash", "grid_normals", "marching_cubes", "mesh_components", "near_any", "nearest",
           "pair_rows", "point_to_plane_system", "splat_sdf", "voxel_average", "voxel_components"]



def col_min(a: np.ndarray) -> np.ndarray:
    """Per-column minimum of an (N, k) array, a column at a time: numpy's ``a.min(axis=0)`` of a
    C-ordered (N, 3) array is about 10x slower (7 ms against 0.6 ms for 200k points)."""
    return np.array([a[:, c].min() for c in range(a.shape[1])], a.dtype)


def col_max(a: np.ndarray) -> np.ndarray:
    """Per-column maximum (see :func:`col_min`)."""
    return np.array([a[:, c].max() for c in range(a.shape[1])], a.dtype)


@njit(cache=True, nogil=True, parallel=True)
def _grid_normals(u: np.ndarray, v: np.ndarray, pts: np.ndarray, h: int, w: int, r: int,
                  max_d2: float) -> tuple[np.ndarray, np.ndarray]:  # pragma: no cover - numba
    n = len(pts)
    idx = np.full((h, w), -1, np.int64)
    for k in range(n):
        idx[v[k], u[k]] = k
    out = np.zeros((n, 3))
    ok = np.zeros(n, np.bool_)
    for k in prange(n):  # each point writes its own row: no conflicts
        px, py, pz = pts[k, 0], pts[k, 1], pts[k, 2]
        s0 = 0.0
        sx = sy = sz = 0.0
        sxx = sxy = sxz = syy = syz = szz = 0.0
        for dv in range(-r, r + 1):
            yy = v[k] + dv
            if yy < 0 or yy >= h:
                continue
            for du in range(-r, r + 1):
                xx = u[k] + du
                if xx < 0 or xx >= w:
                    continue
                j = idx[yy, xx]
                if j < 0:
                    continue
                dx = pts[j, 0] - px
                dy = pts[j, 1] - py
                dz = pts[j, 2] - pz
                if dx * dx + dy * dy + dz * dz > max_d2:
                    continue
                s0 += 1.0
                sx += dx
                sy += dy
                sz += dz
                sxx += dx * dx
                sxy += dx * dy
                sxz += dx * dz
                syy += dy * dy
                syz += dy * dz
                szz += dz * dz
        if s0 < 3:
            continue
        mx, my, mz = sx / s0, sy / s0, sz / s0
        a00 = sxx / s0 - mx * mx
        a01 = sxy / s0 - mx * my
        a02 = sxz / s0 - mx * mz
        a11 = syy / s0 - my * my
        a12 = syz / s0 - my * mz
        a22 = szz / s0 - mz * mz
        if a00 + a11 + a22 <= 0:
            continue
        nx, ny, nz = _smallest_eigvec(a00, a01, a02, a11, a12, a22)
        if nx * px + ny * py + nz * pz > 0:  # towards the camera at the origin
            nx, ny, nz = -nx, -ny, -nz
        out[k, 0] = nx
        out[k, 1] = ny
        out[k, 2] = nz
        ok[k] = True
    return out, ok


@njit(cache=True, nogil=True)
def _smallest_eigvec(a00: float, a01: float, a02: float, a11: float, a12: float,
                     a22: float) -> tuple[float, float, float]:  # pragma: no cover - numba
    """Unit eigenvector of the smallest eigenvalue of a symmetric 3x3 (closed-form eigenvalue,
    vector = the largest cross product of two rows of ``A - lambda I``)."""
    scale = max(abs(a00), abs(a01), abs(a02), abs(a11), abs(a12), abs(a22))
    a00 /= scale
    a01 /= scale
    a02 /= scale
    a11 /= scale
    a12 /= scale
    a22 /= scale
    q = (a00 + a11 + a22) / 3.0
    b00, b11, b22 = a00 - q, a11 - q, a22 - q
    p2 = (b00 * b00 + b11 * b11 + b22 * b22 + 2.0 * (a01 * a01 + a02 * a02 + a12 * a12)) / 6.0
    if p2 <= 1e-30:  # isotropic: any direction
        return 0.0, 0.0, 1.0
    pp = np.sqrt(p2)
    det = (b00 * (b11 * b22 - a12 * a12) - a01 * (a01 * b22 - a12 * a02) + a02 * (a01 * a12 - b11 * a02))
    r = det / (2.0 * pp * pp * pp)
    r = min(1.0, max(-1.0, r))
    phi = np.arccos(r) / 3.0
    lam = q + 2.0 * pp * np.cos(phi + 2.0 * np.pi / 3.0)  # the smallest of the three
    r0x, r0y, r0z = a00 - lam, a01, a02
    r1x, r1y, r1z = a01, a11 - lam, a12
    r2x, r2y, r2z = a02, a12, a22 - lam
    c0x, c0y, c0z = r0y * r1z - r0z * r1y, r0z * r1x - r0x * r1z, r0x * r1y - r0y * r1x
    c1x, c1y, c1z = r0y * r2z - r0z * r2y, r0z * r2x - r0x * r2z, r0x * r2y - r0y * r2x
    c2x, c2y, c2z = r1y * r2z - r1z * r2y, r1z * r2x - r1x * r2z, r1x * r2y - r1y * r2x
    d0 = c0x * c0x + c0y * c0y + c0z * c0z
    d1 = c1x * c1x + c1y * c1y + c1z * c1z
    d2 = c2x * c2x + c2y * c2y + c2z * c2z
    if d0 >= d1 and d0 >= d2:
        vx, vy, vz, d = c0x, c0y, c0z, d0
    elif d1 >= d2:
        vx, vy, vz, d = c1x, c1y, c1z, d1
    else:
        vx, vy, vz, d = c2x, c2y, c2z, d2
    if d <= 1e-300:  # two smallest eigenvalues equal: a line-like patch, pick any normal to it
        return 0.0, 0.0, 1.0
    d = np.sqrt(d)
    return vx / d, vy / d, vz / d


def grid_normals(pixels: np.ndarray, points: np.ndarray, radius_px: int = 3,
                 max_dist_mm: float = 2.0) -> tuple[np.ndarray, np.ndarray]:
    """Unit normals (N, 3) towards the camera (the frame's origin) and a validity mask (N,).

    ``pixels`` (N, 2) integer (u, v) of each point in its camera's image (one point per pixel)."""
    u = np.ascontiguousarray(pixels[:, 0], np.int64)
    v = np.ascontiguousarray(pixels[:, 1], np.int64)
    pts = np.ascontiguousarray(points, np.float64)
    return _grid_normals(u, v, pts, int(v.max()) + 1, int(u.max()) + 1, int(radius_px),
                         float(max_dist_mm) ** 2)


@njit(cache=True, nogil=True)
def _find(parent: np.ndarray, a: int) -> int:  # pragma: no cover - numba
    while parent[a] != a:
        parent[a] = parent[parent[a]]
        a = parent[a]
    return a


@njit(cache=True, nogil=True)
def _components(lin: np.ndarray, q: np.ndarray, dims: np.ndarray, offs: np.ndarray, tk: np.ndarray,
                tv: np.ndarray) -> np.ndarray:  # pragma: no cover - numba
    m = len(lin)
    mask = len(tk) - 1
    parent = np.arange(m)
    for a in range(m):
        for o in range(len(offs)):
            x = q[a, 0] + offs[o, 0]
            y = q[a, 1] + offs[o, 1]
            z = q[a, 2] + offs[o, 2]
            if x < 0 or y < 0 or z < 0 or x >= dims[0] or y >= dims[1] or z >= dims[2]:
                continue
            key = (x * dims[1] + y) * dims[2] + z
            h = _hash_slot(key, mask)
            b = -1
            while tk[h] >= 0:
                if tk[h] == key:
                    b = tv[h]
                    break
                h = (h + 1) & mask
            if b >= 0:
                ra = _find(parent, a)
                rb = _find(parent, b)
                if ra != rb:
                    parent[max(ra, rb)] = min(ra, rb)
    lab = np.empty(m, np.int64)
    for a in range(m):
        lab[a] = _find(parent, a)
    return lab


def voxel_components(cells: np.ndarray, radius: float) -> np.ndarray:
    """Component label (M,) of each occupied voxel ``cells`` (M, 3) int, unique rows; labels are
    0..K-1 ordered by first appearance."""
    q = cells - col_min(cells)
    dims = col_max(q) + 1
    lin = (q[:, 0] * dims[1] + q[:, 1]) * dims[2] + q[:, 2]
    order = np.argsort(lin)
    r = int(np.floor(radius))
    g = np.arange(-r, r + 1)
    offs = np.stack(np.meshgrid(g, g, g, indexing="ij"), -1).reshape(-1, 3)
    fwd = (offs[:, 0] > 0) | ((offs[:, 0] == 0) & ((offs[:, 1] > 0) | ((offs[:, 1] == 0) & (offs[:, 2] > 0))))
    offs = offs[(np.sum(offs * offs, 1) <= radius * radius) & fwd]  # half: unions are symmetric
    lin_s = np.ascontiguousarray(lin[order], np.int64)
    bits = max(4, int(np.ceil(np.log2(2 * len(lin_s) + 1))))
    tk, tv = _build_table(lin_s, (1 << bits) - 1)  # key -> sorted index (no binary searches)
    lab_sorted = _components(lin_s, q[order].astype(np.int64), dims.astype(np.int64),
                             offs.astype(np.int64), tk, tv)
    lab = np.empty(len(lin), np.int64)
    lab[order] = lab_sorted
    _, first, inv = np.unique(lab, return_index=True, return_inverse=True)
    rank = np.argsort(np.argsort(first))
    return rank[inv.ravel()]


@njit(cache=True, nogil=True)
def _hash_slot(key: int, mask: int) -> int:  # pragma: no cover - numba
    h = (key * 0x9E3779B1) ^ (key >> 16)
    return h & mask


@njit(cache=True, nogil=True)
def _build_table(keys: np.ndarray, mask: int) -> tuple[np.ndarray, np.ndarray]:  # pragma: no cover
    """Open-addressing table (linear probing) of the unique ``keys``: slot -> key, slot -> index."""
    tk = np.full(mask + 1, -1, np.int64)
    tv = np.full(mask + 1, -1, np.int64)
    for b in range(len(keys)):
        h = _hash_slot(keys[b], mask)
        while tk[h] >= 0:
            h = (h + 1) & mask
        tk[h] = keys[b]
        tv[h] = b
    return tk, tv


@njit(cache=True, nogil=True)
def _near_range(query: np.ndarray, ref: np.ndarray, tk: np.ndarray, tv: np.ndarray, start: np.ndarray,
                lo: np.ndarray, dims: np.ndarray, cell: float, tol: float, k0: int, k1: int,
                out: np.ndarray, arg: np.ndarray) -> None:  # pragma: no cover - numba
    """Queries ``k0..k1-1``: nearest reference point within ``tol`` on cells of ``cell`` = 2 ``tol``:
    the ball lies in the query's cell and its 7 neighbours on the query's side per axis; the own
    cell first, a neighbour only when its box is nearer than the best distance so far (exact)."""
    mask = len(tk) - 1
    inv = 1.0 / cell
    for k in range(k0, k1):
        best = tol * tol
        fx = query[k, 0] * inv
        fy = query[k, 1] * inv
        fz = query[k, 2] * inv
        cx = int(np.floor(fx))
        cy = int(np.floor(fy))
        cz = int(np.floor(fz))
        rx, ry, rz = fx - cx, fy - cy, fz - cz  # position in the cell, 0..1
        sx = -1 if rx < 0.5 else 1  # the neighbour side per axis
        sy = -1 if ry < 0.5 else 1
        sz = -1 if rz < 0.5 else 1
        ex = (rx if sx < 0 else 1.0 - rx) * cell  # distance (mm) to that side's face
        ey = (ry if sy < 0 else 1.0 - ry) * cell
        ez = (rz if sz < 0 else 1.0 - rz) * cell
        for o in range(8):
            ox, oy, oz = o & 1, (o >> 1) & 1, (o >> 2) & 1
            bb = ox * ex * ex + oy * ey * ey + oz * ez * ez
            if bb >= best:
                continue
            x = cx + ox * sx - lo[0]
            y = cy + oy * sy - lo[1]
            z = cz + oz * sz - lo[2]
            if x < 0 or x >= dims[0] or y < 0 or y >= dims[1] or z < 0 or z >= dims[2]:
                continue
            key = (x * dims[1] + y) * dims[2] + z
            h = _hash_slot(key, mask)
            b = -1
            while tk[h] >= 0:
                if tk[h] == key:
                    b = tv[h]
                    break
                h = (h + 1) & mask
            if b < 0:
                continue
            for j in range(start[b], start[b + 1]):
                d0 = ref[j, 0] - query[k, 0]
                d1 = ref[j, 1] - query[k, 1]
                d2 = ref[j, 2] - query[k, 2]
                d = d0 * d0 + d1 * d1 + d2 * d2
                if d < best:
                    best = d
                    arg[k] = j
        if arg[k] >= 0:
            out[k] = np.sqrt(best)


@njit(cache=True, nogil=True, parallel=True)
def _near_par(query: np.ndarray, ref: np.ndarray, tk: np.ndarray, tv: np.ndarray, start: np.ndarray,
              lo: np.ndarray, dims: np.ndarray, cell: float, tol: float, out: np.ndarray,
              arg: np.ndarray) -> None:  # pragma: no cover - numba
    n = len(query)
    step = 4096
    for c in prange((n + step - 1) // step):  # each chunk writes its own entries: no conflicts
        k1 = min(n, (c + 1) * step)
        _near_range(query, ref, tk, tv, start, lo, dims, cell, tol, c * step, k1, out, arg)


#: below this many queries one thread answers them: a parallel region costs more than it saves on
#: the per-iteration queries of an ICP (25k points: 8.8 ms CPU with 2 threads, 4.9 ms with one)
_PARALLEL_QUERIES = 60000


def near_any(query: np.ndarray, ref: np.ndarray, tol: float) -> np.ndarray:
    """Distance (mm) from each query point to its nearest reference point where that is below
    ``tol`` (``inf`` otherwise; exact for every distance < ``tol``)."""
    return nearest(query, ref, tol)[0]


def nearest(query: np.ndarray, ref: np.ndarray | PointHash, tol: float) -> tuple[np.ndarray, np.ndarray]:
    """(distance (mm), index into ``ref``) of each query point's nearest reference point where
    that is below ``tol``; (``inf``, -1) otherwise.  ``ref``: points (M, 3) or a prebuilt
    :class:`PointHash` of cell ``tol`` (reused across queries)."""
    h = ref if isinstance(ref, PointHash) else PointHash(ref, tol)
    return h.query(query)


class PointHash:
    """Reference points hashed on cells of 2 ``tol`` (an open-addressing table of the occupied
    cells) for repeated :func:`nearest` queries within ``tol``."""

    def __init__(self, ref: np.ndarray, tol: float) -> None:
        self.tol = float(tol)
        self.cell = 2.0 * self.tol
        self.ref = np.ascontiguousarray(ref, np.float64)
        if len(self.ref) == 0:
            return
        # one numba pass (cells hashed, then a counting sort): the order a stable argsort of
        # the cell keys gave, at about half its cost
        self.order, self.keys, self.start, self.lo, self.dims = _cell_sort(self.ref, self.cell)
        self.sorted = np.ascontiguousarray(self.ref[self.order])
        bits = max(4, int(np.ceil(np.log2(2 * len(self.keys) + 1))))
        self.table = _build_table(self.keys, (1 << bits) - 1)

    def query(self, query: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        query = np.ascontiguousarray(query, np.float64)
        if len(self.ref) == 0 or len(query) == 0:
            return np.full(len(query), np.inf), np.full(len(query), -1, np.int64)
        d = np.full(len(query), np.inf)
        arg = np.full(len(query), -1, np.int64)
        args = (query, self.sorted, self.table[0], self.table[1], self.start, self.lo, self.dims, self.cell,
                self.tol)
        # the parallel kernel only from the main thread: the fusion's own worker threads (two
        # pairs at once) run the serial one, which releases the GIL, so no two threads launch a
        # parallel region at once (numba's workqueue threading layer, where it is the only one,
        # does not allow that)
        if len(query) >= _PARALLEL_QUERIES and threading.current_thread() is threading.main_thread():
            _near_par(*args, d, arg)
        else:
            _near_range(*args, 0, len(query), d, arg)
        idx = np.where(arg < 0, -1, self.order[np.maximum(arg, 0)])
        return d, idx


@njit(cache=True, nogil=True)
def _p2p_system(src: np.ndarray, T: np.ndarray, ref: np.ndarray, tk: np.ndarray, tv: np.ndarray,
                start: np.ndarray, lo: np.ndarray, dims: np.ndarray, cell: float, tol: float,
                order: np.ndarray, tgt: np.ndarray, tnrm: np.ndarray
                ) -> tuple[np.ndarray, np.ndarray, int]:  # pragma: no cover - numba
    n = len(src)
    ps = np.empty((n, 3))
    for k in range(n):
        for a in range(3):
            ps[k, a] = T[a, 0] * src[k, 0] + T[a, 1] * src[k, 1] + T[a, 2] * src[k, 2] + T[a, 3]
    d = np.full(n, np.inf)
    arg = np.full(n, -1, np.int64)
    _near_range(ps, ref, tk, tv, start, lo, dims, cell, tol, 0, n, d, arg)
    H = np.zeros((6, 6))
    g = np.zeros(6)
    J = np.empty(6)
    m = 0
    for k in range(n):
        if arg[k] < 0:
            continue
        m += 1
        j = order[arg[k]]
        nx, ny, nz = tnrm[j, 0], tnrm[j, 1], tnrm[j, 2]
        px, py, pz = ps[k, 0], ps[k, 1], ps[k, 2]
        r = (px - tgt[j, 0]) * nx + (py - tgt[j, 1]) * ny + (pz - tgt[j, 2]) * nz
        if abs(r) >= tol:
            continue
        u = 1.0 - (r / tol) ** 2
        w = u * u
        J[0] = py * nz - pz * ny
        J[1] = pz * nx - px * nz
        J[2] = px * ny - py * nx
        J[3] = nx
        J[4] = ny
        J[5] = nz
        for a in range(6):
            wa = w * J[a]
            g[a] += wa * r
            for b in range(a, 6):
                H[a, b] += wa * J[b]
    for a in range(6):
        for b in range(a):
            H[a, b] = H[b, a]
    return H, g, m


@njit(cache=True, nogil=True)
def _pair_rows(x: np.ndarray, Ts: np.ndarray, Tt: np.ndarray, c: np.ndarray, ref: np.ndarray, tk: np.ndarray,
               tv: np.ndarray, start: np.ndarray, lo: np.ndarray, dims: np.ndarray, cell: float, tol: float,
               order: np.ndarray, tgt: np.ndarray, tnrm: np.ndarray
               ) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray, np.ndarray]:  # pragma: no cover
    n = len(x)
    # source points into the target's own frame: inv(Tt) @ Ts (rigid: the inverse is R^T, -R^T t)
    M = np.empty((3, 4))
    for a in range(3):
        for b in range(4):
            acc = 0.0
            for e in range(3):
                acc += Tt[e, a] * (Ts[e, b] - (Tt[e, 3] if b == 3 else 0.0))
            M[a, b] = acc
    xt = np.empty((n, 3))
    for k in range(n):
        for a in range(3):
            xt[k, a] = M[a, 0] * x[k, 0] + M[a, 1] * x[k, 1] + M[a, 2] * x[k, 2] + M[a, 3]
    d = np.full(n, np.inf)
    arg = np.full(n, -1, np.int64)
    _near_range(xt, ref, tk, tv, start, lo, dims, cell, tol, 0, n, d, arg)
    m = 0
    for k in range(n):
        if arg[k] >= 0:
            m += 1
    ps = np.empty((m, 3))
    q = np.empty((m, 3))
    nt = np.empty((m, 3))
    r = np.empty(m)
    sel = np.empty(m, np.int64)
    i = 0
    for k in range(n):
        if arg[k] < 0:
            continue
        j = order[arg[k]]
        rr = 0.0
        for a in range(3):
            ps[i, a] = Ts[a, 0] * x[k, 0] + Ts[a, 1] * x[k, 1] + Ts[a, 2] * x[k, 2] + Ts[a, 3] - c[a]
            q[i, a] = Tt[a, 0] * tgt[j, 0] + Tt[a, 1] * tgt[j, 1] + Tt[a, 2] * tgt[j, 2] + Tt[a, 3] - c[a]
            nt[i, a] = Tt[a, 0] * tnrm[j, 0] + Tt[a, 1] * tnrm[j, 1] + Tt[a, 2] * tnrm[j, 2]
        for a in range(3):
            rr += (ps[i, a] - q[i, a]) * nt[i, a]
        r[i] = rr
        sel[i] = k
        i += 1
    return ps, q, nt, r, sel


def pair_rows(target: PointHash, target_normals: np.ndarray, source: np.ndarray, Ts: np.ndarray,
              Tt: np.ndarray, centre: np.ndarray
              ) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """The point-to-plane rows of a directed pair of posed views: ``source`` (N, 3, its own
    frame, pose ``Ts``) matched to the nearest target point within ``target.tol`` (the hash's
    points in the target's own frame, pose ``Tt``, ``target_normals`` their unit normals).
    Returns, for the M source points with a partner, in the common frame less ``centre``: the
    source points (M, 3), their partners (M, 3), the partners' normals (M, 3), the residuals
    ``n.(p - q)`` (M,) and the source rows' indices (M,)."""
    c = np.ascontiguousarray(centre, np.float64)
    if len(target.ref) == 0 or len(source) == 0:
        e = np.zeros((0, 3))
        return e, e, e, np.zeros(0), np.zeros(0, np.int64)
    return _pair_rows(np.ascontiguousarray(source, np.float64), np.ascontiguousarray(Ts, np.float64),
                      np.ascontiguousarray(Tt, np.float64), c, target.sorted, target.table[0],
                      target.table[1], target.start, target.lo, target.dims, target.cell, target.tol,
                      target.order, target.ref, np.ascontiguousarray(target_normals, np.float64))


def point_to_plane_system(target: PointHash, target_normals: np.ndarray, source: np.ndarray,
                          T: np.ndarray) -> tuple[np.ndarray, np.ndarray, int]:
    """One point-to-plane ICP linearisation: ``source`` (N, 3) moved by the 4x4 ``T``, each point's
    nearest target point within ``target.tol`` (the hash's points, ``target_normals`` their unit
    normals), residual ``r = n.(T x - y)`` with the Tukey weight ``(1 - (r/tol)^2)^2`` (0 beyond
    ``tol``) and the Jacobian ``(T x  cross  n, n)`` of the small motion (rotation, translation).
    Returns ``H = sum w J J^T`` (6, 6), ``g = sum w J r`` (6,) and the number of points that found a
    partner."""
    if len(target.ref) == 0 or len(source) == 0:
        return np.zeros((6, 6)), np.zeros(6), 0
    H, g, m = _p2p_system(np.ascontiguousarray(source, np.float64), np.ascontiguousarray(T, np.float64),
                          target.sorted, target.table[0], target.table[1], target.start, target.lo,
                          target.dims, target.cell, target.tol, target.order,
                          target.ref, np.ascontiguousarray(target_normals, np.float64))
    return H, g, int(m)


@njit(cache=True, nogil=True)
def _mark_blocks(pts: np.ndarray, lo: np.ndarray, dims: np.ndarray, block_mm: float, h: float,
                 occ: np.ndarray) -> None:  # pragma: no cover - numba
    for k in range(len(pts)):
        b0 = np.empty(3, np.int64)
        b1 = np.empty(3, np.int64)
        for a in range(3):
            b0[a] = int(np.floor((pts[k, a] - h) / block_mm)) - lo[a]
            b1[a] = int(np.floor((pts[k, a] + h) / block_mm)) - lo[a]
        for x in range(b0[0], b1[0] + 1):
            for y in range(b0[1], b1[1] + 1):
                for z in range(b0[2], b1[2] + 1):
                    occ[x, y, z] = 1


@njit(cache=True, nogil=True)
def _splat_point(k: int, pts: np.ndarray, nrm: np.ndarray, wts: np.ndarray, lo: np.ndarray,
                 slot: np.ndarray, res: int, vs: float, h: float, acc: np.ndarray
                 ) -> None:  # pragma: no cover - numba
    """One point's kernel onto the voxels within ``h``; the accumulators are z-fastest per block
    (``z + res*y + res^2*x``) so that a column of the kernel writes one cache line, not one per
    voxel, and a voxel's three sums (weighted signed distance, weight, geometric support) are
    adjacent (``acc[block, 3 * voxel + 0..2]``: one cache line per voxel, not three).  The
    support is rounded to float32 at each addition, as its float32 array was.  ``res`` is a
    power of two: block and in-block indices by shift and mask (a run-time ``//`` and ``%`` by
    ``res`` are integer divisions, once per voxel)."""
    h2 = h * h
    sh = 0
    while (1 << sh) < res:
        sh += 1
    rm = res - 1
    px, py, pz = pts[k, 0], pts[k, 1], pts[k, 2]
    nx, ny, nz = nrm[k, 0], nrm[k, 1], nrm[k, 2]
    wk0 = wts[k]
    x0 = int(np.ceil((px - h) / vs))
    x1 = int(np.floor((px + h) / vs))
    y0 = int(np.ceil((py - h) / vs))
    y1 = int(np.floor((py + h) / vs))
    # one z range for every column (the distance test below bounds each column's run): a
    # column's own bounds cost a square root, two divisions and a ceil and floor per column,
    # about as much as its voxels
    z0 = int(np.ceil((pz - h) / vs))
    z1 = int(np.floor((pz + h) / vs))
    for x in range(x0, x1 + 1):
        dx = x * vs - px
        bx = (x >> sh) - lo[0]
        lx = (x & rm) << (2 * sh)
        for y in range(y0, y1 + 1):
            dy = y * vs - py
            rz2 = h2 - dx * dx - dy * dy
            if rz2 <= 0:
                continue
            by = (y >> sh) - lo[1]
            lxy = lx + ((y & rm) << sh)
            pxy = nx * dx + ny * dy
            dxy2 = dx * dx + dy * dy
            for z in range(z0, z1 + 1):
                dz = z * vs - pz
                d2 = dxy2 + dz * dz
                if d2 >= h2:
                    continue
                s = slot[bx, by, (z >> sh) - lo[2]]
                if s < 0:
                    continue
                t = 1.0 - d2 / h2
                tt = t * t
                wk = wk0 * t * t  # (w t) t: the rounding of the earlier version
                li = 3 * (lxy + (z & rm))
                acc[s, li] += wk * (pxy + nz * dz)
                acc[s, li + 1] += wk
                acc[s, li + 2] = np.float32(acc[s, li + 2] + tt)


@njit(cache=True, nogil=True, parallel=True)
def _splat(pts: np.ndarray, nrm: np.ndarray, wts: np.ndarray, start: np.ndarray, lo: np.ndarray,
           slot: np.ndarray, res: int, vs: float, h: float, acc: np.ndarray) -> None:  # pragma: no cover
    """Points sorted by x slab (``start``: slab s holds points start[s]..start[s+1]); a point's
    kernel reaches the slabs next to its own only, so slabs 3 apart are splatted in parallel
    (three phases) without two threads writing the same voxel."""
    ns = len(start) - 1
    for ph in range(3):
        for t in prange((ns - ph + 2) // 3):
            sl = ph + 3 * t
            for k in range(start[sl], start[sl + 1]):
                _splat_point(k, pts, nrm, wts, lo, slot, res, vs, h, acc)


@njit(cache=True, nogil=True, parallel=True)
def _ratio(acc: np.ndarray, res: int) -> tuple[np.ndarray, np.ndarray, np.ndarray]:  # pragma: no cover
    """The signed distance num / den, den and geo as float32, from the splat's z-fastest voxel order
    to the grid's x-fastest one (``x + res*y + res^2*z``)."""
    shape = (acc.shape[0], res ** 3)
    sdf = np.zeros(shape, np.float32)
    d32 = np.empty(shape, np.float32)
    g32 = np.empty(shape, np.float32)
    for b in prange(acc.shape[0]):
        for z in range(res):
            for y in range(res):
                for x in range(res):
                    i = x + res * (y + res * z)
                    j = 3 * (z + res * (y + res * x))
                    d = acc[b, j + 1]
                    d32[b, i] = d
                    g32[b, i] = acc[b, j + 2]
                    if d > 0:
                        sdf[b, i] = acc[b, j] / d
    return sdf, d32, g32


def splat_sdf(points: np.ndarray, normals: np.ndarray, weights: np.ndarray, voxel_mm: float,
              radius_mm: float, res: int = 8, max_blocks: int = 2_000_000
              ) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """Implicit surface of oriented points on a block-sparse voxel grid (module docstring).

    Returns the block keys (K, 3) int32 (block ``b`` holds voxels ``b * res + (0..res-1)``, voxel
    ``i`` at ``i * voxel_mm``), the signed distance (K, res^3) float32 (mm, positive on the side
    the normals point to; voxel index ``x + res*y + res^2*z``), the weighted kernel sum
    ``sum_i w_i phi_i`` (K, res^3) and the geometric support ``sum_i phi_i`` (K, res^3; weights
    left out: 1 = one point's kernel at its centre), both float32."""
    if res < 1 or res & (res - 1):
        raise ValueError(f"res {res}: the block size must be a power of two")
    pts = np.ascontiguousarray(points, np.float64)
    block = voxel_mm * res
    lo = np.floor((col_min(pts) - radius_mm) / block).astype(np.int64)
    hi = np.floor((col_max(pts) + radius_mm) / block).astype(np.int64)
    dims = hi - lo + 1
    if int(np.prod(dims)) > 64_000_000:
        raise ValueError(f"the fused cloud spans {np.ptp(pts, axis=0).round(0)} mm: too large a volume "
                         f"for {voxel_mm} mm voxels")
    occ = np.zeros(tuple(int(d) for d in dims), np.uint8)
    _mark_blocks(pts, lo, dims, block, radius_mm, occ)
    where = np.argwhere(occ)
    if len(where) > max_blocks:
        raise ValueError(f"{len(where)} voxel blocks needed (> {max_blocks})")
    slot = np.full(occ.shape, -1, np.int64)
    slot[tuple(where.T)] = np.arange(len(where))
    acc = np.zeros((len(where), 3 * res ** 3), np.float64)
    # x slabs at least the kernel radius wide, the points sorted by slab (parallel splat)
    width = block * max(1, int(np.ceil(radius_mm / block)))
    sl = np.floor((pts[:, 0] - lo[0] * block) / width).astype(np.int64)
    order = np.argsort(sl, kind="stable")
    start = np.searchsorted(sl[order], np.arange(int(sl.max()) + 2)).astype(np.int64)
    _splat(np.ascontiguousarray(pts[order]), np.ascontiguousarray(np.asarray(normals, np.float64)[order]),
           np.ascontiguousarray(np.asarray(weights, np.float64)[order]), start, lo, slot, res, voxel_mm,
           radius_mm, acc)
    sdf, den32, geo32 = _ratio(acc, res)
    return (where + lo).astype(np.int32), sdf, den32, geo32


@njit(cache=True, nogil=True)
def _tri_components(tri: np.ndarray, nv: int) -> np.ndarray:  # pragma: no cover - numba
    parent = np.arange(nv)
    for t in range(len(tri)):
        a = _find(parent, tri[t, 0])
        for c in range(1, 3):
            b = _find(parent, tri[t, c])
            if a != b:
                parent[max(a, b)] = min(a, b)
                a = min(a, b)
    out = np.empty(len(tri), np.int64)
    for t in range(len(tri)):
        out[t] = _find(parent, tri[t, 0])
    return out


@njit(cache=True, nogil=True)
def _label_areas(root: np.ndarray, tri: np.ndarray, v: np.ndarray, nv: int
                 ) -> tuple[np.ndarray, np.ndarray]:  # pragma: no cover - numba
    """Compact labels 0..C-1 in increasing root order (as ``np.unique``) and component areas."""
    used = np.zeros(nv, np.bool_)
    for t in range(len(root)):
        used[root[t]] = True
    rank = np.full(nv, -1, np.int64)
    c = 0
    for a in range(nv):
        if used[a]:
            rank[a] = c
            c += 1
    lab = np.empty(len(root), np.int64)
    area = np.zeros(c)
    for t in range(len(root)):
        lab[t] = rank[root[t]]
        i0, i1, i2 = tri[t, 0], tri[t, 1], tri[t, 2]
        ax, ay, az = v[i1, 0] - v[i0, 0], v[i1, 1] - v[i0, 1], v[i1, 2] - v[i0, 2]
        bx, by, bz = v[i2, 0] - v[i0, 0], v[i2, 1] - v[i0, 1], v[i2, 2] - v[i0, 2]
        cx, cy, cz = ay * bz - az * by, az * bx - ax * bz, ax * by - ay * bx
        area[lab[t]] += 0.5 * np.sqrt(cx * cx + cy * cy + cz * cz)
    return lab, area


def mesh_components(vertices: np.ndarray, triangles: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """(component label per triangle (T,), area of each component (C,), mm^2) - components
    connected through shared vertices."""
    tri = np.ascontiguousarray(triangles, np.int64)
    root = _tri_components(tri, len(vertices))
    return _label_areas(root, tri, np.ascontiguousarray(vertices, np.float64), len(vertices))


@njit(cache=True, nogil=True, parallel=True)
def _view_weights(pts: np.ndarray, nrm: np.ndarray, conf: np.ndarray) -> np.ndarray:  # pragma: no cover
    w = np.empty(len(pts))
    for k in prange(len(pts)):
        r = np.sqrt(pts[k, 0] ** 2 + pts[k, 1] ** 2 + pts[k, 2] ** 2)
        c = -(nrm[k, 0] * pts[k, 0] + nrm[k, 1] * pts[k, 1] + nrm[k, 2] * pts[k, 2]) / max(r, 1e-300)
        c = min(1.0, max(0.0, c))
        w[k] = conf[k] * c * c
    return w


def view_weights(points: np.ndarray, normals: np.ndarray, confidence: np.ndarray) -> np.ndarray:
    """Fusion weight (N,) of a view's points (its camera frame, the camera at the origin):
    ``confidence x cos^2`` of the angle between the normal and the ray to the camera (0 if > 90 deg)."""
    return _view_weights(np.ascontiguousarray(points, np.float64), np.ascontiguousarray(normals, np.float64),
                         np.ascontiguousarray(confidence, np.float64))


@njit(cache=True, nogil=True)
def _weighted_place(pts: np.ndarray, nrm: np.ndarray, w: np.ndarray, T: np.ndarray, view: int,
                    out_p: np.ndarray, out_n: np.ndarray, out_w: np.ndarray, out_v: np.ndarray,
                    off: int) -> int:  # pragma: no cover - numba
    j = off
    for k in range(len(pts)):
        if w[k] <= 1e-3:
            continue
        for a in range(3):
            out_p[j, a] = T[a, 0] * pts[k, 0] + T[a, 1] * pts[k, 1] + T[a, 2] * pts[k, 2] + T[a, 3]
            out_n[j, a] = T[a, 0] * nrm[k, 0] + T[a, 1] * nrm[k, 1] + T[a, 2] * nrm[k, 2]
        out_w[j] = w[k]
        out_v[j] = view
        j += 1
    return j


def weighted_place(points: np.ndarray, normals: np.ndarray, w: np.ndarray, T: np.ndarray, view: int,
                   out_p: np.ndarray, out_n: np.ndarray, out_w: np.ndarray, out_v: np.ndarray,
                   off: int) -> int:
    """Append the points of weight > 1e-3, moved by the 4x4 ``T`` (and their normals rotated), their
    weight and ``view`` to the output arrays from row ``off``; returns the next free row."""
    return int(_weighted_place(np.ascontiguousarray(points, np.float64),
                               np.ascontiguousarray(normals, np.float64), np.ascontiguousarray(w, np.float64),
                               T, int(view), out_p, out_n, out_w, out_v, int(off)))


@njit(cache=True, nogil=True)
def _voxel_keys_of(pts: np.ndarray, voxel: float) -> np.ndarray:  # pragma: no cover - numba
    lo = np.full(3, np.iinfo(np.int64).max)
    hi = np.full(3, np.iinfo(np.int64).min)
    n = len(pts)
    q = np.empty((n, 3), np.int64)
    for k in range(n):
        for a in range(3):
            c = int(np.floor(pts[k, a] / voxel))
            q[k, a] = c
            lo[a] = min(lo[a], c)
            hi[a] = max(hi[a], c)
    d1 = hi[1] - lo[1] + 1
    d2 = hi[2] - lo[2] + 1
    lin = np.empty(n, np.int64)
    for k in range(n):
        lin[k] = ((q[k, 0] - lo[0]) * d1 + (q[k, 1] - lo[1])) * d2 + (q[k, 2] - lo[2])
    return lin


def voxel_keys_of(points: np.ndarray, voxel_mm: float) -> np.ndarray:
    """Linear key (N,) of each point's ``voxel_mm`` voxel (row-major over the occupied box)."""
    return _voxel_keys_of(np.ascontiguousarray(points, np.float64), float(voxel_mm))


@njit(cache=True, nogil=True)
def _cell_groups(pts: np.ndarray, voxel: float) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray,
                                                          np.ndarray, np.ndarray]:
    # pragma: no cover - numba
    """The occupied ``voxel`` cells of ``pts`` (N, 3) grouped in one pass, without sorting the
    points: each point's group (N,), the groups' linear keys (M,) in first-seen order, the
    order that sorts them, each group's rank in it, the lowest cell and the cell box's dims."""
    n = len(pts)
    lo = np.full(3, np.iinfo(np.int64).max)
    hi = np.full(3, np.iinfo(np.int64).min)
    for k in range(n):
        for a in range(3):
            c = int(np.floor(pts[k, a] / voxel))
            lo[a] = min(lo[a], c)
            hi[a] = max(hi[a], c)
    dims = hi - lo + 1
    # group the points by voxel in one pass (a hash of the voxel keys; consecutive points of an
    # organised cloud mostly share one, so the previous point's voxel is tried first), then sort
    # only the occupied voxels' keys.  The table is sized to the occupied voxels, not to the
    # points (it doubles when half full): a cloud has 20-30x fewer voxels than points, and a
    # table that stays in cache was the pass's cost (2 x 16 MB for 640k points)
    bits = 12
    mask = (1 << bits) - 1
    tk = np.full(mask + 1, -1, np.int64)
    tv = np.full(mask + 1, -1, np.int64)
    grp = np.empty(n, np.int64)
    keys = np.empty(1024, np.int64)
    m = 0
    prev = -1
    for k in range(n):
        cx = int(np.floor(pts[k, 0] / voxel)) - lo[0]
        cy = int(np.floor(pts[k, 1] / voxel)) - lo[1]
        key = (cx * dims[1] + cy) * dims[2] + (int(np.floor(pts[k, 2] / voxel)) - lo[2])
        if k > 0 and key == prev:
            grp[k] = grp[k - 1]
            continue
        prev = key
        h = _hash_slot(key, mask)
        while tk[h] >= 0 and tk[h] != key:
            h = (h + 1) & mask
        if tk[h] < 0:
            if 2 * (m + 1) > mask + 1:  # grow: rehash the keys so far into a table twice the size
                bits += 1
                mask = (1 << bits) - 1
                tk = np.full(mask + 1, -1, np.int64)
                tv = np.full(mask + 1, -1, np.int64)
                for g in range(m):
                    h2 = _hash_slot(keys[g], mask)
                    while tk[h2] >= 0:
                        h2 = (h2 + 1) & mask
                    tk[h2] = keys[g]
                    tv[h2] = g
                h = _hash_slot(key, mask)
                while tk[h] >= 0:
                    h = (h + 1) & mask
            if m == len(keys):
                more = np.empty(2 * len(keys), np.int64)
                more[:m] = keys[:m]
                keys = more
            tk[h] = key
            tv[h] = m
            keys[m] = key
            m += 1
        grp[k] = tv[h]
    keys = keys[:m]
    order = np.argsort(keys)
    rank = np.empty(m, np.int64)
    for r in range(m):
        rank[order[r]] = r
    return grp, keys, order, rank, lo, dims


@njit(cache=True, nogil=True)
def _voxel_runs(pts: np.ndarray, voxel: float) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    # pragma: no cover - numba
    n = len(pts)
    grp, keys, order, rank, _lo, dims = _cell_groups(pts, voxel)
    m = len(keys)
    cent = np.zeros((m, 3))
    cnt = np.zeros(m)
    inv = np.empty(n, np.int64)
    for k in range(n):
        g = rank[grp[k]]
        inv[k] = g
        cnt[g] += 1.0
        for c in range(3):
            cent[g, c] += pts[k, c]
    for g in range(m):
        for c in range(3):
            cent[g, c] /= cnt[g]
    return keys[order], inv, cent, dims


def voxel_runs(points: np.ndarray, voxel_mm: float) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """The occupied ``voxel_mm`` voxels of ``points``: their integer cells (M, 3) relative to the
    lowest occupied cell per axis, in increasing linear-key order, the voxel of each point (N,),
    each voxel's centroid (M, 3) and the cell box's dims (3,) - what ``np.unique`` with its inverse
    and a ``bincount`` per axis give, without sorting the points."""
    keys, inv, cent, dims = _voxel_runs(np.ascontiguousarray(points, np.float64), float(voxel_mm))
    cells = np.stack([keys // (dims[1] * dims[2]), (keys // dims[2]) % dims[1], keys % dims[2]], 1)
    return cells, inv, cent, dims


@njit(cache=True, nogil=True)
def _voxel_average(order: np.ndarray, lin: np.ndarray, pts: np.ndarray, nrm: np.ndarray, w: np.ndarray,
                   vid: np.ndarray, nv: int) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    # pragma: no cover - numba
    n = len(order)
    m = 0
    for r in range(n):
        if r == 0 or lin[order[r]] != lin[order[r - 1]]:
            m += 1
    fp = np.zeros((m, 3))
    fn = np.zeros((m, 3))
    ws = np.zeros(m)
    seen = np.zeros(m, np.int64)
    mark = np.full(nv, -1, np.int64)
    g = -1
    for r in range(n):
        k = order[r]
        if r == 0 or lin[k] != lin[order[r - 1]]:
            g += 1
        wk = w[k]
        ws[g] += wk
        for c in range(3):
            fp[g, c] += wk * pts[k, c]
            fn[g, c] += wk * nrm[k, c]
        if mark[vid[k]] != g:
            mark[vid[k]] = g
            seen[g] += 1
    for g in range(m):
        nn = np.sqrt(fn[g, 0] ** 2 + fn[g, 1] ** 2 + fn[g, 2] ** 2)
        nn = max(nn, 1e-12)
        for c in range(3):
            fp[g, c] /= ws[g]
            fn[g, c] /= nn
    return fp, fn, ws, seen


def voxel_average(order: np.ndarray, lin: np.ndarray, points: np.ndarray, normals: np.ndarray,
                  weights: np.ndarray, view: np.ndarray, n_views: int
                  ) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """Per occupied voxel (``lin`` (N,) voxel key per point, ``order`` a stable argsort of it), in
    key order: the weighted mean position (M, 3), the unit weighted mean normal (M, 3), the summed
    weight (M,) and the number of distinct ``view`` ids (M,) among its points."""
    return _voxel_average(np.ascontiguousarray(order, np.int64), np.ascontiguousarray(lin, np.int64),
                          np.ascontiguousarray(points, np.float64), np.ascontiguousarray(normals, np.float64),
                          np.ascontiguousarray(weights, np.float64), np.ascontiguousarray(view, np.int64),
                          int(n_views))


@njit(cache=True, nogil=True)
def _pixel_bins(u: np.ndarray, v: np.ndarray, pts: np.ndarray, conf: np.ndarray, b: int, bw: int, nb: int,
                join2: float, tol2: float) -> tuple:  # pragma: no cover - numba
    n = len(pts)
    cnt = np.zeros(nb + 1, np.int64)
    blk = np.empty(n, np.int64)
    for k in range(n):
        blk[k] = (v[k] // b) * bw + u[k] // b
        cnt[blk[k] + 1] += 1
    for i in range(nb):
        cnt[i + 1] += cnt[i]
    fill = cnt[:-1].copy()
    members = np.empty(n, np.int64)
    for k in range(n):
        members[fill[blk[k]]] = k
        fill[blk[k]] += 1
    m = 0
    for i in range(nb):
        if cnt[i + 1] > cnt[i]:
            m += 1
    out_p = np.empty((n, 3))
    out_c = np.empty(n)
    out_n = np.empty(n)
    out_u = np.empty(n, np.int64)
    out_v = np.empty(n, np.int64)
    parent = np.full(n, -1, np.int64)
    zs = np.empty(b * b)
    ks = np.empty(b * b, np.int64)
    j = 0  # the block points: rows 0..m-1, in block order
    e = m  # the kept points not joined to their block's point: rows m.., after them
    for i in range(nb):
        c0, c1 = cnt[i], cnt[i + 1]
        if c1 == c0:
            continue
        # the block's reference: the point of median depth (insertion sort of at most b^2 depths)
        q0 = 0
        for r in range(c0, c1):
            k = members[r]
            z = pts[k, 2]
            q = q0
            while q > 0 and zs[q - 1] > z:
                zs[q] = zs[q - 1]
                ks[q] = ks[q - 1]
                q -= 1
            zs[q] = z
            ks[q] = k
            q0 += 1
        ref = ks[q0 // 2]
        sx = sy = sz = sw = sc = 0.0
        cn = 0
        for r in range(c0, c1):
            k = members[r]
            dx = pts[k, 0] - pts[ref, 0]
            dy = pts[k, 1] - pts[ref, 1]
            dz = pts[k, 2] - pts[ref, 2]
            d2 = dx * dx + dy * dy + dz * dz
            if d2 > join2:
                if d2 <= tol2:  # the same surface, but the block is not compact there (grazing)
                    out_p[e, 0] = pts[k, 0]
                    out_p[e, 1] = pts[k, 1]
                    out_p[e, 2] = pts[k, 2]
                    out_c[e] = conf[k]
                    out_n[e] = 1.0
                    out_u[e] = i % bw
                    out_v[e] = i // bw
                    parent[e] = j
                    e += 1
                continue  # beyond tol2: another surface (an occluding edge), left out
            w = max(conf[k], 1e-6)
            sx += w * pts[k, 0]
            sy += w * pts[k, 1]
            sz += w * pts[k, 2]
            sw += w
            sc += conf[k]
            cn += 1
        out_p[j, 0] = sx / sw
        out_p[j, 1] = sy / sw
        out_p[j, 2] = sz / sw
        out_c[j] = sc / cn
        out_n[j] = cn
        out_u[j] = i % bw
        out_v[j] = i // bw
        j += 1
    return out_p[:e], out_c[:e], out_n[:e], out_u[:e], out_v[:e], parent[:e]


def pixel_bins(pixels: np.ndarray, points: np.ndarray, confidence: np.ndarray, factor: int,
               join_mm: float, tol_mm: float
               ) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """An organised cloud (one point per pixel) binned on ``factor`` x ``factor`` pixel blocks.

    Per occupied block one *block point*: the confidence-weighted mean of its points within
    ``join_mm`` of the block's median-depth point, their mean confidence and count, the block's
    integer pixel (column, row) on the binned grid.  A point farther than ``join_mm`` but within
    ``tol_mm`` (the same surface where the block is not compact: a grazing slope) is kept as it
    is, after all block points, with its block's pixel and ``parent`` = its block point's row; one
    beyond ``tol_mm`` (another surface behind or in front: an occluding edge) is left out.
    Returns points (M, 3), confidence (M,), count (M,), pixels (M, 2), parent (M,) (-1 for the
    block points)."""
    u = np.ascontiguousarray(pixels[:, 0], np.int64)
    v = np.ascontiguousarray(pixels[:, 1], np.int64)
    b = int(factor)
    bw = int(u.max()) // b + 1
    nb = (int(v.max()) // b + 1) * bw
    pts = np.ascontiguousarray(points, np.float64)
    conf = np.ascontiguousarray(confidence, np.float64)
    p, c, n, bu, bv, par = _pixel_bins(u, v, pts, conf, b, bw, nb, float(join_mm) ** 2, float(tol_mm) ** 2)
    return p, c, n, np.stack([bu, bv], 1), par


# --- marching cubes on the block-sparse grid ----------------------------------------------------
# A cell's corner c sits at offset (c & 1, (c >> 1) & 1, (c >> 2) & 1); corner c is inside when
# its value is < 0 (bit c of the cell's case).  The case table is built here, not copied: on each
# of the cube's six faces the crossing points are joined so that every inside corner of a face is
# cut off on its own (the face's two diagonal inside corners stay apart), which depends only on
# the face's corner signs, so the two cells sharing a face cut it alike (no cracks); the face
# segments chain into closed loops, each fanned into triangles wound with their normal towards
# the outside (value > 0).

def _mc_tables() -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    off = [(c & 1, (c >> 1) & 1, (c >> 2) & 1) for c in range(8)]
    edges = [(a, a | (1 << ax)) for ax in range(3) for a in range(8) if not a & (1 << ax)]
    eid = {e: k for k, e in enumerate(edges)}
    faces = []
    for ax in range(3):
        u, w = (ax + 1) % 3, (ax + 2) % 3
        for side in (0, 1):
            cyc = []  # counter-clockwise seen from outside the cube
            for pu, pw in ((0, 0), (1, 0), (1, 1), (0, 1)):
                o = [0, 0, 0]
                o[ax], o[u], o[w] = side, pu, pw
                cyc.append(o[0] + 2 * o[1] + 4 * o[2])
            faces.append(cyc if side == 1 else cyc[::-1])
    tris = np.full((256, 16), -1, np.int64)
    ntri = np.zeros(256, np.int64)
    for case in range(1, 255):
        inside = [(case >> c) & 1 for c in range(8)]
        nxt = {}
        for cyc in faces:
            fe = [eid[tuple(sorted((cyc[i], cyc[(i + 1) % 4])))] for i in range(4)]
            # walking the cycle, entry at edge i (out -> in), exit at edge j (in -> out): the
            # segment runs from the exit to the entry
            for i in range(4):
                if not inside[cyc[i]] and inside[cyc[(i + 1) % 4]]:
                    j = (i + 1) % 4
                    while inside[cyc[(j + 1) % 4]]:
                        j = (j + 1) % 4
                    nxt[fe[j]] = fe[i]
        out = []
        while nxt:
            e0 = min(nxt)
            loop = [e0]
            while nxt[loop[-1]] != e0:
                loop.append(nxt.pop(loop[-1]))
            nxt.pop(loop[-1])
            out += [(loop[0], loop[k + 1], loop[k]) for k in range(1, len(loop) - 1)]
        ntri[case] = len(out)
        tris[case, : 3 * len(out)] = np.array(out, np.int64).ravel()
    # winding check on the one-corner cases: the normal points away from the inside corner
    for c in range(8):
        case = 1 << c
        t = tris[case, :3]
        mid = [np.add(off[edges[e][0]], off[edges[e][1]]) / 2.0 for e in t]
        nrm = np.cross(mid[1] - mid[0], mid[2] - mid[0])
        if float(np.dot(nrm, np.mean(mid, axis=0) - np.array(off[c], float))) <= 0:  # pragma: no cover
            raise AssertionError("marching cubes table wound inwards")
    e_a = np.array([a for a, _b in edges], np.int64)
    e_ax = np.array([(b ^ a).bit_length() - 1 for a, b in edges], np.int64)
    return tris, ntri, e_a, e_ax


_MC_TRIS, _MC_NTRI, _MC_EDGE_CORNER, _MC_EDGE_AXIS = _mc_tables()


@njit(cache=True, nogil=True, inline="always")
def _corner_voxel(x: int, y: int, z: int, c: int, res: int) -> tuple[int, int, int, int]:  # pragma: no cover
    """Corner ``c`` (bits x, y, z) of the cell at voxel (x, y, z) of a res^3 block: its voxel
    in the block it falls in and that block's neighbour code ``d`` (bit set: one block further
    on that axis).  Scalars only, so inlining costs no reference counting."""
    xx, yy, zz = x + (c & 1), y + ((c >> 1) & 1), z + ((c >> 2) & 1)
    d = 0
    if xx >= res:
        xx -= res
        d |= 1
    if yy >= res:
        yy -= res
        d |= 2
    if zz >= res:
        zz -= res
        d |= 4
    return xx, yy, zz, d


@njit(cache=True, nogil=True, parallel=True)
def _mc_cases(rows: np.ndarray, keys: np.ndarray, lut: np.ndarray, klo: np.ndarray, res: int, f: np.ndarray,
              used: np.ndarray, ntri: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray,
                                                           np.ndarray]:  # pragma: no cover - numba
    """Per row block: its 8 neighbour blocks (offsets (d & 1, (d >> 1) & 1, (d >> 2) & 1), -1:
    none), per voxel the grid edges along +x, +y, +z that carry a vertex (bits 0-2: both ends used,
    a sign change) and the case of the cell it is the origin of (0: no triangles; all 8 corners
    must be used), and the vertex and triangle counts of the row."""
    nr = len(rows)
    nbr = np.full((nr, 8), -1, np.int64)
    edge = np.zeros((nr, res ** 3), np.uint8)
    case = np.zeros((nr, res ** 3), np.uint8)
    nv = np.zeros(nr, np.int64)
    nt = np.zeros(nr, np.int64)
    for r in prange(nr):
        b = rows[r]
        for d in range(8):
            ix = keys[b, 0] + (d & 1) - klo[0]
            iy = keys[b, 1] + ((d >> 1) & 1) - klo[1]
            iz = keys[b, 2] + ((d >> 2) & 1) - klo[2]
            if ix < lut.shape[0] and iy < lut.shape[1] and iz < lut.shape[2]:
                nbr[r, d] = lut[ix, iy, iz]
        cv = 0
        ct = 0
        for z in range(res):
            for y in range(res):
                for x in range(res):
                    i = x + res * (y + res * z)
                    if not used[b, i]:
                        continue
                    neg0 = f[b, i] < 0
                    cs = 1 if neg0 else 0
                    ok = True
                    for c in range(1, 8):
                        xx, yy, zz, d = _corner_voxel(x, y, z, c, res)
                        nb = nbr[r, d]
                        if nb < 0:
                            ok = False
                            continue
                        j = xx + res * (yy + res * zz)
                        if not used[nb, j]:
                            ok = False
                            continue
                        neg = f[nb, j] < 0
                        if neg:
                            cs |= 1 << c
                        if (c == 1 or c == 2 or c == 4) and neg != neg0:  # the edges from voxel i
                            edge[r, i] |= 1 if c == 1 else (2 if c == 2 else 4)
                            cv += 1
                    if ok and ntri[cs] > 0:
                        case[r, i] = cs
                        ct += ntri[cs]
        nv[r] = cv
        nt[r] = ct
    return nbr, edge, case, nv, nt


@njit(cache=True, nogil=True, parallel=True)
def _mc_write(rows: np.ndarray, keys: np.ndarray, nbr: np.ndarray, rowof: np.ndarray, res: int, f: np.ndarray,
              edge: np.ndarray, case: np.ndarray, vs: float, vstart: np.ndarray, tstart: np.ndarray,
              tris: np.ndarray, ntri: np.ndarray, e_corner: np.ndarray, e_axis: np.ndarray, vidx: np.ndarray,
              verts: np.ndarray, out: np.ndarray) -> None:  # pragma: no cover - numba
    """The vertices (index vidx[row, voxel, axis]), then the triangles, of _mc_cases' edges and
    cases, each row from its start on."""
    for r in prange(len(rows)):
        b = rows[r]
        n = vstart[r]
        for i in range(res ** 3):
            if edge[r, i] == 0:
                continue
            x, y, z = i % res, (i // res) % res, i // (res * res)
            f0 = f[b, i]
            for ax in range(3):
                if not edge[r, i] & (1 << ax):
                    continue
                xx, yy, zz, d = _corner_voxel(x, y, z, 1 << ax, res)
                t = f0 / (f0 - f[nbr[r, d], xx + res * (yy + res * zz)])
                verts[n, 0] = (keys[b, 0] * res + x + (t if ax == 0 else 0.0)) * vs
                verts[n, 1] = (keys[b, 1] * res + y + (t if ax == 1 else 0.0)) * vs
                verts[n, 2] = (keys[b, 2] * res + z + (t if ax == 2 else 0.0)) * vs
                vidx[r, i, ax] = n
                n += 1
    for r in prange(len(rows)):
        n = tstart[r]
        for i in range(res ** 3):
            cs = case[r, i]
            if cs == 0:
                continue
            x, y, z = i % res, (i // res) % res, i // (res * res)
            for k in range(3 * ntri[cs]):
                e = tris[cs, k]
                xx, yy, zz, d = _corner_voxel(x, y, z, e_corner[e], res)
                out[n + k // 3, k % 3] = vidx[rowof[nbr[r, d]], xx + res * (yy + res * zz), e_axis[e]]
            n += ntri[cs]


def marching_cubes(keys: np.ndarray, values: np.ndarray, used: np.ndarray, voxel_mm: float, res: int = 8
                   ) -> tuple[np.ndarray, np.ndarray]:
    """Triangle mesh of the zero level of a block-sparse grid (``keys`` (K, 3): block b holds
    voxels ``keys[b] * res + (0..res-1)``, voxel i at ``i * voxel_mm``; ``values`` and ``used``
    (K, res^3), voxel index ``x + res*y + res^2*z``): a cell makes triangles when its 8 corners
    are used; vertices on the cell edges by linear interpolation, shared between the cells
    (each grid edge one vertex), only those a triangle uses kept; triangles wound with their
    normal towards the positive side.  Returns vertices (V, 3) float64 and triangles (T, 3)
    int32."""
    keys = np.ascontiguousarray(keys, np.int64)
    f = np.ascontiguousarray(values, np.float32)
    used = np.ascontiguousarray(used, np.bool_)
    empty = (np.zeros((0, 3)), np.zeros((0, 3), np.int32))
    rows = np.flatnonzero(used.any(axis=1)).astype(np.int64)
    if len(rows) == 0:
        return empty
    klo = col_min(keys)
    dims = col_max(keys) - klo + 1
    lut = np.full(tuple(int(d) for d in dims), -1, np.int32)  # block index by key (dense, as the splat's)
    lut[tuple((keys - klo).T)] = np.arange(len(keys), dtype=np.int32)
    rowof = np.full(len(keys), -1, np.int64)
    rowof[rows] = np.arange(len(rows))
    nbr, edge, case, nv, nt = _mc_cases(rows, keys, lut, klo, res, f, used, _MC_NTRI)
    vstart = np.concatenate(([0], np.cumsum(nv)[:-1])).astype(np.int64)
    tstart = np.concatenate(([0], np.cumsum(nt)[:-1])).astype(np.int64)
    verts = np.empty((int(nv.sum()), 3))
    tri = np.empty((int(nt.sum()), 3), np.int64)
    vidx = np.full((len(rows), res ** 3, 3), -1, np.int32)
    _mc_write(rows, keys, nbr, rowof, res, f, edge, case, float(voxel_mm), vstart, tstart, _MC_TRIS, _MC_NTRI,
              _MC_EDGE_CORNER, _MC_EDGE_AXIS, vidx, verts, tri)
    if len(tri) == 0:
        return empty
    keep = np.zeros(len(verts), np.bool_)
    keep[tri.ravel()] = True
    remap = np.cumsum(keep) - 1
    return verts[keep], remap[tri].astype(np.int32)


@njit(cache=True, nogil=True)
def _fpfh(pts: np.ndarray, nrm: np.ndarray, radius: float, max_nn: int) -> np.ndarray:  # pragma: no cover
    """FPFH (33, N) as open3d's ``compute_fpfh_feature`` with a hybrid search defines it (see
    :func:`fpfh`)."""
    n = len(pts)
    r2 = radius * radius
    lo = np.empty(3)
    for a in range(3):
        lo[a] = pts[:, a].min()
    dims = np.empty(3, np.int64)
    cell = np.empty((n, 3), np.int64)
    for a in range(3):
        dims[a] = int(np.floor((pts[:, a].max() - lo[a]) / radius)) + 1
    key = np.empty(n, np.int64)
    for k in range(n):
        for a in range(3):
            cell[k, a] = int(np.floor((pts[k, a] - lo[a]) / radius))
        key[k] = (cell[k, 0] * dims[1] + cell[k, 1]) * dims[2] + cell[k, 2]
    order = np.argsort(key)
    ncell = dims[0] * dims[1] * dims[2]
    start = np.zeros(ncell + 1, np.int64)
    for k in range(n):
        start[key[k] + 1] += 1
    for c in range(ncell):
        start[c + 1] += start[c]
    # neighbours: the max_nn nearest within the radius, the point itself included (it is the
    # nearest), then itself left out - what a hybrid k-d tree search returns
    nb = np.empty((n, max_nn), np.int64)
    nd = np.empty((n, max_nn))
    cnt = np.zeros(n, np.int64)
    cand = np.empty(n, np.int64)
    cd = np.empty(n)
    for k in range(n):
        m = 0
        for x in range(max(0, cell[k, 0] - 1), min(dims[0], cell[k, 0] + 2)):
            for y in range(max(0, cell[k, 1] - 1), min(dims[1], cell[k, 1] + 2)):
                for z in range(max(0, cell[k, 2] - 1), min(dims[2], cell[k, 2] + 2)):
                    c = (x * dims[1] + y) * dims[2] + z
                    for s in range(start[c], start[c + 1]):
                        j = order[s]
                        d0 = pts[j, 0] - pts[k, 0]
                        d1 = pts[j, 1] - pts[k, 1]
                        d2 = pts[j, 2] - pts[k, 2]
                        d = d0 * d0 + d1 * d1 + d2 * d2
                        if d <= r2:
                            cand[m] = j
                            cd[m] = d
                            m += 1
        while m > max_nn:  # keep the max_nn nearest: drop the farthest (a few dozen at most)
            f = 0
            for t in range(1, m):
                if cd[t] > cd[f]:
                    f = t
            m -= 1
            cand[f] = cand[m]
            cd[f] = cd[m]
        c2 = 0
        for t in range(m):
            if cand[t] != k:
                nb[k, c2] = cand[t]
                nd[k, c2] = cd[t]
                c2 += 1
        if c2 == m:  # the point itself fell outside the max_nn (duplicates at distance 0): drop one
            c2 -= 1
        cnt[k] = c2
    spfh = np.zeros((n, 33))
    for k in range(n):
        if cnt[k] < 1:
            continue
        inc = 100.0 / cnt[k]
        for t in range(cnt[k]):
            j = nb[k, t]
            dx = pts[j, 0] - pts[k, 0]
            dy = pts[j, 1] - pts[k, 1]
            dz = pts[j, 2] - pts[k, 2]
            dist = np.sqrt(dx * dx + dy * dy + dz * dz)
            if dist == 0.0:
                f0 = f1 = f2 = 0.0
            else:
                ax, ay, az = nrm[k, 0], nrm[k, 1], nrm[k, 2]
                bx, by, bz = nrm[j, 0], nrm[j, 1], nrm[j, 2]
                c1 = (ax * dx + ay * dy + az * dz) / dist
                c2_ = (bx * dx + by * dy + bz * dz) / dist
                if abs(c1) < abs(c2_):  # the frame at the end whose normal is nearer the line
                    ax, ay, az, bx, by, bz = bx, by, bz, ax, ay, az
                    dx, dy, dz = -dx, -dy, -dz
                    f2 = -c2_
                else:
                    f2 = c1
                vx = dy * az - dz * ay  # v = d x n_source
                vy = dz * ax - dx * az
                vz = dx * ay - dy * ax
                vn = np.sqrt(vx * vx + vy * vy + vz * vz)
                if vn == 0.0:
                    f0 = f1 = f2 = 0.0
                else:
                    vx /= vn
                    vy /= vn
                    vz /= vn
                    wx = ay * vz - az * vy  # w = n_source x v
                    wy = az * vx - ax * vz
                    wz = ax * vy - ay * vx
                    f1 = vx * bx + vy * by + vz * bz
                    f0 = np.arctan2(wx * bx + wy * by + wz * bz, ax * bx + ay * by + az * bz)
            h = int(np.floor(11.0 * (f0 + np.pi) / (2.0 * np.pi)))
            spfh[k, min(10, max(0, h))] += inc
            h = int(np.floor(11.0 * (f1 + 1.0) * 0.5))
            spfh[k, 11 + min(10, max(0, h))] += inc
            h = int(np.floor(11.0 * (f2 + 1.0) * 0.5))
            spfh[k, 22 + min(10, max(0, h))] += inc
    out = np.zeros((33, n))
    acc = np.empty(33)
    for k in range(n):
        if cnt[k] < 1:
            continue
        acc[:] = 0.0
        for t in range(cnt[k]):
            d = nd[k, t]
            if d == 0.0:
                continue
            j = nb[k, t]
            wd = 1.0 / d
            for b in range(33):
                acc[b] += spfh[j, b] * wd
        s0 = s1 = s2 = 0.0
        for b in range(11):
            s0 += acc[b]
            s1 += acc[11 + b]
            s2 += acc[22 + b]
        s0 = 100.0 / s0 if s0 != 0.0 else 0.0
        s1 = 100.0 / s1 if s1 != 0.0 else 0.0
        s2 = 100.0 / s2 if s2 != 0.0 else 0.0
        for b in range(11):
            out[b, k] = acc[b] * s0 + spfh[k, b]
            out[11 + b, k] = acc[11 + b] * s1 + spfh[k, 11 + b]
            out[22 + b, k] = acc[22 + b] * s2 + spfh[k, 22 + b]
    return out


def fpfh(points: np.ndarray, normals: np.ndarray, radius: float, max_nn: int = 100) -> np.ndarray:
    """Fast point feature histograms (33, N) of oriented points, the features open3d's
    ``compute_fpfh_feature(cloud, KDTreeSearchParamHybrid(radius, max_nn))`` gives (its pair
    features, 11 bins each, the neighbours' histograms weighted by 1 / squared distance), from a
    cell grid of ``radius`` instead of a k-d tree, on one thread (about 10x less CPU than
    open3d's on a face's 5 mm grid)."""
    pts = np.ascontiguousarray(points, np.float64)
    if len(pts) == 0:
        return np.zeros((33, 0))
    return _fpfh(pts, np.ascontiguousarray(normals, np.float64), float(radius), int(max_nn))


@njit(cache=True, nogil=True)
def _near_mask(query: np.ndarray, ref: np.ndarray, tk: np.ndarray, tv: np.ndarray, start: np.ndarray,
               lo: np.ndarray, dims: np.ndarray, cell: float, tol: float) -> np.ndarray:  # pragma: no cover
    """Which queries have a reference point within ``tol`` (the cells of :func:`_near_range`;
    a query stops at its first such point instead of looking for the nearest)."""
    mask = len(tk) - 1
    inv = 1.0 / cell
    t2 = tol * tol
    hits = np.zeros(len(query), np.bool_)
    for k in range(len(query)):
        fx = query[k, 0] * inv
        fy = query[k, 1] * inv
        fz = query[k, 2] * inv
        cx = int(np.floor(fx))
        cy = int(np.floor(fy))
        cz = int(np.floor(fz))
        rx, ry, rz = fx - cx, fy - cy, fz - cz
        sx = -1 if rx < 0.5 else 1
        sy = -1 if ry < 0.5 else 1
        sz = -1 if rz < 0.5 else 1
        ex = (rx if sx < 0 else 1.0 - rx) * cell
        ey = (ry if sy < 0 else 1.0 - ry) * cell
        ez = (rz if sz < 0 else 1.0 - rz) * cell
        found = False
        for o in range(8):
            ox, oy, oz = o & 1, (o >> 1) & 1, (o >> 2) & 1
            if ox * ex * ex + oy * ey * ey + oz * ez * ez >= t2:
                continue
            x = cx + ox * sx - lo[0]
            y = cy + oy * sy - lo[1]
            z = cz + oz * sz - lo[2]
            if x < 0 or x >= dims[0] or y < 0 or y >= dims[1] or z < 0 or z >= dims[2]:
                continue
            key = (x * dims[1] + y) * dims[2] + z
            h = _hash_slot(key, mask)
            b = -1
            while tk[h] >= 0:
                if tk[h] == key:
                    b = tv[h]
                    break
                h = (h + 1) & mask
            if b < 0:
                continue
            for j in range(start[b], start[b + 1]):
                d0 = ref[j, 0] - query[k, 0]
                d1 = ref[j, 1] - query[k, 1]
                d2 = ref[j, 2] - query[k, 2]
                if d0 * d0 + d1 * d1 + d2 * d2 < t2:
                    found = True
                    break
            if found:
                break
        hits[k] = found
    return hits


def near_mask(target: PointHash, query: np.ndarray) -> np.ndarray:
    """Which ``query`` points (N,) have a point of ``target`` within its ``tol`` - where
    ``target.query`` gives a finite distance, without finding the nearest."""
    query = np.ascontiguousarray(query, np.float64)
    if len(target.ref) == 0 or len(query) == 0:
        return np.zeros(len(query), np.bool_)
    return _near_mask(query, target.sorted, target.table[0], target.table[1], target.start, target.lo,
                      target.dims, target.cell, target.tol)


def count_near(target: PointHash, query: np.ndarray) -> int:
    """How many ``query`` points have a point of ``target`` within its ``tol`` (:func:`near_mask`)."""
    return int(np.count_nonzero(near_mask(target, query)))


@njit(cache=True, nogil=True)
def _joint_blocks(ps: np.ndarray, q: np.ndarray, nt: np.ndarray, w: np.ndarray, r: np.ndarray,
                  k: float) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    # pragma: no cover - numba
    Hss = np.zeros((6, 6))
    Hst = np.zeros((6, 6))
    Htt = np.zeros((6, 6))
    gs = np.zeros(6)
    gt = np.zeros(6)
    Js = np.empty(6)
    Jt = np.empty(6)
    for i in range(len(r)):
        ri = r[i]
        if abs(ri) >= k:
            continue
        u = 1.0 - (ri / k) ** 2
        wt = w[i] * u * u
        nx, ny, nz = nt[i, 0], nt[i, 1], nt[i, 2]
        Js[0] = ps[i, 1] * nz - ps[i, 2] * ny
        Js[1] = ps[i, 2] * nx - ps[i, 0] * nz
        Js[2] = ps[i, 0] * ny - ps[i, 1] * nx
        Js[3] = nx
        Js[4] = ny
        Js[5] = nz
        Jt[0] = -(q[i, 1] * nz - q[i, 2] * ny)
        Jt[1] = -(q[i, 2] * nx - q[i, 0] * nz)
        Jt[2] = -(q[i, 0] * ny - q[i, 1] * nx)
        Jt[3] = -nx
        Jt[4] = -ny
        Jt[5] = -nz
        for a in range(6):
            sa = wt * Js[a]
            ta = wt * Jt[a]
            gs[a] += sa * ri
            gt[a] += ta * ri
            for b in range(6):
                Hss[a, b] += sa * Js[b]
                Hst[a, b] += sa * Jt[b]
                Htt[a, b] += ta * Jt[b]
    return Hss, Hst, Htt, gs, gt


def joint_blocks(ps: np.ndarray, q: np.ndarray, nt: np.ndarray, w: np.ndarray, r: np.ndarray, k: float
                 ) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """The normal-equation blocks of one directed pair's point-to-plane rows (:func:`pair_rows`:
    source points ``ps``, partners ``q``, partner normals ``nt``, residuals ``r``, all less the
    centre) with weights ``w`` times the Tukey weight at ``k``: Jacobians ``Js = (ps x n, n)`` of
    the source pose and ``Jt = -(q x n, n)`` of the target pose; returns ``Js^T W Js``,
    ``Js^T W Jt``, ``Jt^T W Jt`` (6, 6) and ``Js^T W r``, ``Jt^T W r`` (6,) in one pass."""
    return _joint_blocks(np.ascontiguousarray(ps, np.float64), np.ascontiguousarray(q, np.float64),
                         np.ascontiguousarray(nt, np.float64), np.ascontiguousarray(w, np.float64),
                         np.ascontiguousarray(r, np.float64), float(k))


@njit(cache=True, nogil=True)
def _one_per_pixel(u: np.ndarray, v: np.ndarray) -> bool:  # pragma: no cover - numba
    if len(u) == 0:
        return True
    w = u.max() + 1
    h = v.max() + 1
    if u.min() < 0 or v.min() < 0:
        return False
    seen = np.zeros(h * w, np.uint8)
    for k in range(len(u)):
        c = v[k] * w + u[k]
        if seen[c]:
            return False
        seen[c] = 1
    return True


def one_per_pixel(pixels: np.ndarray) -> bool:
    """Whether no two rows of ``pixels`` (N, 2) integer (u, v), none negative, are the same pixel
    (an organised cloud): a pass over a pixel mask instead of sorting the keys."""
    return bool(_one_per_pixel(np.ascontiguousarray(pixels[:, 0], np.int64),
                               np.ascontiguousarray(pixels[:, 1], np.int64)))


@njit(cache=True, nogil=True)
def _cell_sort(ref: np.ndarray, cell: float) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray,
                                                      np.ndarray]:  # pragma: no cover - numba
    """A :class:`PointHash`'s cells: the points' order by cell (stable), the occupied cells' keys
    in increasing order, each cell's first row in that order (and the end), the lowest cell
    and the cell box's dims - what a stable argsort of the keys gives, from a hash of the
    occupied cells (as :func:`_voxel_runs`) and a counting sort over them."""
    n = len(ref)
    grp, keys, korder, rank, lo, dims = _cell_groups(ref, cell)
    m = len(keys)
    start = np.zeros(m + 1, np.int64)
    for k in range(n):
        start[rank[grp[k]] + 1] += 1
    for r in range(m):
        start[r + 1] += start[r]
    fill = start[:m].copy()
    order = np.empty(n, np.int64)
    for k in range(n):  # stable: a cell's points in input order
        r = rank[grp[k]]
        order[fill[r]] = k
        fill[r] += 1
    return order, keys[korder], start, lo, dims
