"""Compiled loops for the per-frame index work (optional: numba, the ``fast`` extra).

Pillarisation, the frustum index and the sparse depth image are each a pass over tens of
thousands of points followed by a sort by BEV cell. numpy does them as ~20-40 whole-array
passes with their temporaries; here each is one loop and a counting sort (stable, so the
same order as numpy's stable argsort). Every kernel repeats the numpy path's float64
operations in the same order, without fused multiply-adds or fast-math reordering, so the
outputs are the same bit for bit (tests/test_pillars.py and tests/test_preprocess.py run
their plain-formulation checks on both paths and compare every network input of simulated
frames). Matrix products stay in numpy (their BLAS kernels choose their own summation
order), only elementwise arithmetic, comparisons and sorting move here.

``available()`` says whether the kernels are used: numba importable and the environment
variable ``SUPERFUSION_KERNELS`` not set to ``numpy`` (which forces the numpy path, e.g.
to time both). numba is imported and the kernels compiled on first use; the compiled code
is cached beside this file (numba's ``cache=True``, or numba's user cache folder where
this one is read-only), so only the first process after an install pays the compilation
(6-13 s here, bench/bench_kernels.py) and later ones 1.2-2.5 s to import numba and load it.
``runtime.engine.warm_kernels`` compiles them all at once on a synthetic frame (it is
there, not here: this module imports none of the preprocessing that uses it).
"""
from __future__ import annotations

import importlib.util
import os
import threading
from types import SimpleNamespace

import numpy as np

#: environment variable: ``numpy`` forces the numpy path even where numba is installed
ENV = "SUPERFUSION_KERNELS"

_HAVE_NUMBA = importlib.util.find_spec("numba") is not None
_COMPILED: SimpleNamespace | None = None
_LOCK = threading.Lock()


def available() -> bool:
    """True when the compiled kernels are used (numba installed, not switched off)."""
    return _HAVE_NUMBA and os.environ.get(ENV, "").strip().lower() != "numpy"


def compiled() -> SimpleNamespace:
    """The kernels below, compiled by numba (imported on first use: importing numba costs
    about a second, which commands that never preprocess a frame should not pay)."""
    global _COMPILED
    with _LOCK:
        if _COMPILED is None:
            import numba

            jit = numba.njit(cache=True, nogil=True, fastmath=False)
            _COMPILED = SimpleNamespace(**{f.__name__: jit(f) for f in (
                segments, pillar_cells, pillar_features, frustum_cells, image_candidates, nearest_depth)})
        return _COMPILED


def segments(cell, n_cells):
    """Counting sort of ``cell`` (int64, -1 = dropped): (order (M,) int64 of the kept
    entries sorted by cell, ties in index order; bounds (U + 1,); cell_map (n_cells,),
    each cell's segment or U where empty), as numpy's stable argsort and run starts give."""
    counts = np.zeros(n_cells + 1, np.int64)
    m = 0
    for i in range(cell.shape[0]):
        c = cell[i]
        if c >= 0:
            counts[c + 1] += 1
            m += 1
    n_seg = 0
    for c in range(n_cells):
        if counts[c + 1] > 0:
            n_seg += 1
        counts[c + 1] += counts[c]
    order = np.empty(m, np.int64)
    pos = counts[:-1].copy()
    for i in range(cell.shape[0]):
        c = cell[i]
        if c >= 0:
            order[pos[c]] = i
            pos[c] += 1
    bounds = np.empty(n_seg + 1, np.int64)
    cell_map = np.full(n_cells, n_seg, np.int64)
    s = 0
    for c in range(n_cells):
        if counts[c + 1] > counts[c]:
            bounds[s] = counts[c]
            cell_map[c] = s
            s += 1
    bounds[n_seg] = m
    return order, bounds, cell_map


def pillar_cells(pts, xmin, ymin, res, W, H, z0, z1, min_distance):
    """Each point's BEV cell (int64), -1 where ``runtime.pillars.pillarize`` drops it:
    outside the grid or ``[z0, z1)``, within ``min_distance`` (xy) of the origin, or with a
    NaN / inf value; the same float64 arithmetic and tests."""
    n = pts.shape[0]
    cell = np.empty(n, np.int64)
    for i in range(n):
        x = np.float64(pts[i, 0])
        y = np.float64(pts[i, 1])
        z = np.float64(pts[i, 2])
        col = np.floor((x - xmin) / res)
        row = np.floor((y - ymin) / res)
        if (col >= 0 and col < W and row >= 0 and row < H and z >= z0 and z < z1
                and np.hypot(x, y) >= min_distance and np.isfinite(pts[i, 3]) and np.isfinite(pts[i, 4])):
            cell[i] = np.int64(row) * W + np.int64(col)
        else:
            cell[i] = -1
    return cell


def pillar_features(pts, cell, order, bounds, W, xmin, ymin, res, z_centre):
    """(M, 15) float32 point features of the sorted points (``runtime.config.POINT_FEATURES``):
    sums of each pillar in point order, every value in float64 and cast once, as
    ``pillarize`` computes them."""
    m = order.shape[0]
    ft = np.empty((m, 15), np.float32)
    for s in range(bounds.shape[0] - 1):
        a = bounds[s]
        b = bounds[s + 1]
        sx = np.float64(pts[order[a], 0])
        sy = np.float64(pts[order[a], 1])
        sz = np.float64(pts[order[a], 2])
        for j in range(a + 1, b):
            i = order[j]
            sx += np.float64(pts[i, 0])
            sy += np.float64(pts[i, 1])
            sz += np.float64(pts[i, 2])
        k = b - a
        mx = sx / k
        my = sy / k
        mz = sz / k
        c = cell[order[a]]
        cx = xmin + (c % W + 0.5) * res
        cy = ymin + (c // W + 0.5) * res
        for j in range(a, b):
            i = order[j]
            px = np.float64(pts[i, 0])
            py = np.float64(pts[i, 1])
            pz = np.float64(pts[i, 2])
            for q in range(5):
                ft[j, q] = pts[i, q]
            ft[j, 5] = k
            ft[j, 6] = px - mx
            ft[j, 7] = py - my
            ft[j, 8] = pz - mz
            ft[j, 9] = mx
            ft[j, 10] = my
            ft[j, 11] = mz
            ft[j, 12] = px - cx
            ft[j, 13] = py - cy
            ft[j, 14] = pz - z_centre
    return ft


def frustum_cells(depths, dirs, t, xmin, ymin, res, W, H, z0, z1, near_eps):
    """Each frustum point's BEV cell (int64, flat over (D, h_f, w_f); -1 outside the grid or
    ``[z0, z1)``), placed as ``runtime.frustum.frustum_index`` places it first (d * dir + t),
    and per (depth bin, image row) whether any of its points lands within ``near_eps`` of a
    cell border or a z limit (those rows are redone the exact way by the caller)."""
    D = depths.shape[0]
    hf = dirs.shape[0]
    wf = dirs.shape[1]
    cell = np.empty(D * hf * wf, np.int64)
    near = np.zeros((D, hf), np.bool_)
    i = 0
    for k in range(D):
        d = depths[k]
        for v in range(hf):
            close = False
            for u in range(wf):
                cx = (d * dirs[v, u, 0] + t[0] - xmin) / res
                cy = (d * dirs[v, u, 1] + t[1] - ymin) / res
                z = d * dirs[v, u, 2] + t[2]
                col = np.floor(cx)
                row = np.floor(cy)
                fx = cx - col
                fy = cy - row
                close |= ((fx < near_eps) | (fx > 1 - near_eps) | (fy < near_eps) | (fy > 1 - near_eps)
                          | (abs(z - z0) < near_eps) | (abs(z - z1) < near_eps))
                if col >= 0 and col < W and row >= 0 and row < H and z >= z0 and z < z1:
                    cell[i] = np.int64(row) * W + np.int64(col)
                else:
                    cell[i] = -1
                i += 1
            near[k, v] = close
    return cell, near


def image_candidates(pts, P, min_depth, max_depth, w, h):
    """Indices (int64, ascending) of the points that may land on a (w, h) image through the
    projection ``P`` (3, 4) = K [R | t]: in front within [min_depth, max_depth] +- 0.05 m and
    within 2 pixels of the image. A cheap first cut (its arithmetic is not the exact path's;
    ``runtime.preprocess.sparse_depth_image`` decides exactly on what it keeps, and its
    margins are far wider than any rounding); NaN / inf points fail it."""
    n = pts.shape[0]
    keep = np.empty(n, np.int64)
    m = 0
    for i in range(n):
        x = np.float64(pts[i, 0])
        y = np.float64(pts[i, 1])
        z = np.float64(pts[i, 2])
        qz = P[2, 0] * x + P[2, 1] * y + P[2, 2] * z + P[2, 3]
        if not (qz > min_depth - 0.05 and qz < max_depth + 0.05):
            continue
        qx = P[0, 0] * x + P[0, 1] * y + P[0, 2] * z + P[0, 3]
        qy = P[1, 0] * x + P[1, 1] * y + P[1, 2] * z + P[1, 3]
        if qx > -2.0 * qz and qx < (w + 2.0) * qz and qy > -2.0 * qz and qy < (h + 2.0) * qz:
            keep[m] = i
            m += 1
    return keep[:m].copy()


def nearest_depth(u, v, d, w, h):
    """Sparse depth (h, w) float32: at each pixel (u, v) inside the image the smallest depth
    ``d`` (float64) landing there, 0 where none; among equal depths the later point, as
    ``runtime.preprocess.sparse_depth_image``'s far-to-near writes give."""
    best = np.full((h, w), np.inf)
    for i in range(d.shape[0]):
        if u[i] >= 0 and u[i] < w and v[i] >= 0 and v[i] < h and d[i] <= best[v[i], u[i]]:
            best[v[i], u[i]] = d[i]
    out = np.zeros((h, w), np.float32)
    for r in range(h):
        for c in range(w):
            if best[r, c] < np.inf:
                out[r, c] = best[r, c]
    return out
