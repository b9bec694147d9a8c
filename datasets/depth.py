"""Depth targets: IP-Basic style completion of sparse LiDAR depth, and depth-bin classes.

``complete_depth`` follows the spirit of IP-Basic's ``fill_in_multiscale`` (Ku et al.,
2018) with OpenCV morphology on INVERTED depth (so that a dilation keeps the nearest
surface): multiscale cross kernels by distance (7x7 near, 5x5 medium, 3x3 far), a 5x5
close, a median, a 9x9 hole fill, masked 5x5 dilations for larger holes, a median and a
bilateral blur. Unlike IP-Basic it never extrapolates: nothing is filled above the
highest LiDAR return (per column, with a little sideways slack) nor farther than
``max_gap_px`` from any return, so the target holds no depth the LiDAR did not see.
"""
from __future__ import annotations

import math

import cv2
import numpy as np

from superfusion.runtime.errors import InputError
from superfusion.runtime.grid import INTERVAL_PAIRS_M
from superfusion.runtime.preprocess import project_to_image

#: depth-target constructions: "lidar" (per cell in 3D, the default) and "ipbasic" (the paper's)
DEPTH_METHODS = ("lidar", "ipbasic")

_FULL5 = np.ones((5, 5), np.uint8)
_FULL9 = np.ones((9, 9), np.uint8)


def _cross(n: int) -> np.ndarray:
    k = np.zeros((n, n), np.uint8)
    k[n // 2, :] = 1
    k[:, n // 2] = 1
    return k


def _diamond(n: int) -> np.ndarray:
    r = n // 2
    y, x = np.ogrid[-r:r + 1, -r:r + 1]
    return (np.abs(x) + np.abs(y) <= r).astype(np.uint8)


def default_max_gap_px(height: int) -> float:
    """Default largest hole (pixels) filled: 4 % of the image height (10 px at 256 rows,
    36 px at 900), about one HDL-32E beam spacing (1.33 deg) at nuScenes' focal length."""
    return 0.04 * height


def allowed_region(valid: np.ndarray, max_gap_px: float) -> np.ndarray:
    """Pixels a completion may fill: within ``max_gap_px`` of a return and not above the
    highest return of the nearby columns (bool (H, W))."""
    H, W = valid.shape
    dist = cv2.distanceTransform((~valid).astype(np.uint8), cv2.DIST_L2, 5)
    rows = np.where(valid, np.arange(H, dtype=np.float32)[:, None], np.float32(H))
    top = rows.min(axis=0)  # (W,) highest (smallest row) return per column, H if none
    slack = max(1, int(math.ceil(max_gap_px)))
    top = cv2.erode(top[None, :], np.ones((1, 2 * slack + 1), np.uint8), borderType=cv2.BORDER_REPLICATE)[0]
    return (dist <= max_gap_px) & (np.arange(H)[:, None] >= top[None, :])


def complete_depth(sparse: np.ndarray, max_gap_px: float | None = None,
                   near_m: float = 15.0, far_m: float = 30.0, blur: bool = True) -> np.ndarray:
    """Dense depth (H, W) float32 metres from sparse depth (H, W) metres (0 = no return).

    Filled only where allowed (see the module docstring); 0 elsewhere. ``near_m`` /
    ``far_m`` pick the dilation kernel per return (7x7 cross below near_m, 5x5 up to
    far_m, 3x3 beyond)."""
    d = np.asarray(sparse, dtype=np.float32)
    if d.ndim != 2 or d.size == 0:
        raise InputError("sparse", "a (H, W) depth image in metres", f"shape {d.shape}")
    if not np.all(np.isfinite(d)) or (d < 0).any():
        raise InputError("sparse", "finite depths >= 0 (0 = no return)")
    H, W = d.shape
    valid = d > 0.1
    if not valid.any():
        return np.zeros_like(d)
    gap = default_max_gap_px(H) if max_gap_px is None else float(max_gap_px)
    base = float(d.max()) + 1.0  # inverted depth: nearer = larger, 0 = empty
    inv = np.where(valid, base - d, 0).astype(np.float32)

    # 1. multiscale dilation: nearer returns spread wider, nearest wins
    s = inv.copy()
    for lo, hi, kernel in ((far_m, np.inf, _cross(3)), (near_m, far_m, _cross(5)), (0.0, near_m, _cross(7))):
        layer = np.where(valid & (d > lo) & (d <= hi), inv, 0).astype(np.float32)
        dil = cv2.dilate(layer, kernel)
        m = dil > 0.1
        s[m] = dil[m]
    # 2. close small holes, 3. median against outliers (on filled pixels only)
    s = cv2.morphologyEx(s, cv2.MORPH_CLOSE, _FULL5)
    filled = s > 0.1
    med = cv2.medianBlur(s, 5)
    s[filled] = med[filled]
    # 4. hole fill with a 9x9 dilation, then masked 5x5 dilations for larger holes
    allowed = allowed_region(valid, gap)
    empty = (s < 0.1) & allowed
    dil = cv2.dilate(s, _FULL9)
    s[empty] = dil[empty]
    for _ in range(max(6, int(math.ceil(gap / 2)))):
        empty = (s < 0.1) & allowed
        if not empty.any():
            break
        dil = cv2.dilate(s, _FULL5)
        s[empty] = dil[empty]
    s[~allowed] = 0
    # 5. median and bilateral blur, kept on filled pixels (empty pixels must not bleed in)
    if blur:
        filled = s > 0.1
        med = cv2.medianBlur(s, 5)
        ok = filled & (med > 0.1)
        s[ok] = med[ok]
        bil = cv2.bilateralFilter(s, 5, 1.5, 2.0)
        ok = filled & (bil > 0.1)
        nbr = cv2.erode(filled.astype(np.uint8), _FULL5).astype(bool)  # whole 5x5 window filled
        ok &= nbr
        s[ok] = bil[ok]
    out = np.where(s > 0.1, base - s, 0).astype(np.float32)
    out[out <= 0] = 0
    return out


def n_depth_bins(dmin: float = 2.0, dmax: float = 90.0, step: float = 1.0) -> int:
    """Number of depth bins (88 for 2..90 m at 1 m); class ``n`` is "invalid"."""
    if not (dmax > dmin and step > 0):
        raise InputError("depth bins", "dmax > dmin and step > 0", f"dmin={dmin}, dmax={dmax}, step={step}")
    return int(round((dmax - dmin) / step))


def block_min(depth: np.ndarray, out_size: tuple[int, int]) -> np.ndarray:
    """Min over the valid (> 0) pixels of each block: (H, W) -> (h, w) with out_size = (w, h);
    0 where a block has no valid pixel. Blocks are as even as the sizes allow."""
    w, h = int(out_size[0]), int(out_size[1])
    H, W = depth.shape
    if not (0 < w <= W and 0 < h <= H):
        raise InputError("out_size", f"(w, h) with 0 < w <= {W} and 0 < h <= {H}", str(out_size))
    x = np.where(depth > 0, depth, np.inf).astype(np.float32)
    r0 = (np.arange(h) * H) // h
    c0 = (np.arange(w) * W) // w
    m = np.minimum.reduceat(np.minimum.reduceat(x, r0, axis=0), c0, axis=1)
    m[~np.isfinite(m)] = 0
    return m


def depth_bin_target(dense: np.ndarray, out_size: tuple[int, int], dmin: float = 2.0,
                     dmax: float = 90.0, step: float = 1.0) -> np.ndarray:
    """Depth class per feature cell: (h, w) int64 in [0, n_bins], out_size = (w, h).

    Each cell takes the nearest valid depth of its block of ``dense`` (metres, 0 = none);
    bin k covers [dmin + k step, dmin + (k+1) step); n_bins = (dmax - dmin) / step is the
    "invalid / out of range / no depth" class."""
    m = block_min(np.asarray(dense, dtype=np.float32), out_size)
    return depth_to_bins(np.where(m > 0, m, np.nan), dmin, dmax, step)


def bin_centres(dmin: float = 2.0, dmax: float = 90.0, step: float = 1.0) -> np.ndarray:
    """Depth (metres) at the centre of each bin, (n_bins,) float32."""
    n = n_depth_bins(dmin, dmax, step)
    return (dmin + (np.arange(n) + 0.5) * step).astype(np.float32)


# ---- depth targets from the LiDAR points directly (the default) ------------------------
#
# The image-space construction above (complete, then the block minimum) is right near the
# car but wrong at range: near the horizon one feature cell spans tens of metres of
# road, the block minimum takes its nearest return, and the dilation spreads the 26-40 m
# ground rings upwards, so far ground was taught to sit at 30-45 m. ``lidar_depth_target``
# builds each feature cell's target at the cell's centre ray (the ray the lift uses),
# from the returns projected near it, in continuous image coordinates:
#
# 1. ground cells: in a thin strip around the cell's centre column, the nearest
#    ground-like return above and the nearest below the centre (``flat_points_mask``: not
#    on vertical structure); when the two lie on one plane that a road could be (their 3D
#    segment rises by at most ``max_grade`` plus 5 cm), inverse depth is interpolated
#    between them along the image row (exact for any plane, so for sloped ground too);
# 2. object cells: otherwise, when the cell's returns agree (nearest / farthest within
#    ``agree``), the return nearest the cell centre;
# 3. everything else (sky, no return, mixed depths at an edge, ground beyond the LiDAR's
#    reach) is IGNORED (target -1), not taught to be "invalid"; the invalid class n_bins
#    is kept for measured depths outside [dmin, dmax).


def flat_points_mask(points_ego: np.ndarray, cell_m: float = 0.5, tol_m: float = 0.3) -> np.ndarray:
    """Which points (N, >=3, ego metres) lie on a horizontal-ish surface rather than on
    vertical structure: their ``cell_m`` BEV cell spans at most ``tol_m`` in height (a
    wall, a pole or a car side puts several rings into one cell at different heights),
    and they are not far above the ego's ground plane (|z| <= 0.5 m + 5 % of the range,
    so grades and kerbs pass)."""
    p = np.asarray(points_ego, dtype=np.float64)
    if len(p) == 0:
        return np.zeros(0, bool)
    ix = np.floor(p[:, 0] / cell_m).astype(np.int64)
    iy = np.floor(p[:, 1] / cell_m).astype(np.int64)
    key = (ix - ix.min()) * (iy.max() - iy.min() + 1) + (iy - iy.min())
    _, inv = np.unique(key, return_inverse=True)
    lo = np.full(inv.max() + 1, np.inf)
    hi = np.full(inv.max() + 1, -np.inf)
    np.minimum.at(lo, inv, p[:, 2])
    np.maximum.at(hi, inv, p[:, 2])
    rng = np.hypot(p[:, 0], p[:, 1])
    return ((hi - lo)[inv] <= tol_m) & (np.abs(p[:, 2]) <= 0.5 + 0.05 * rng)


def depth_to_bins(depth: np.ndarray, dmin: float = 2.0, dmax: float = 90.0, step: float = 1.0,
                  ignore: np.ndarray | None = None) -> np.ndarray:
    """Depth (metres, any shape) -> class ids int64: bin k covers [dmin + k step,
    dmin + (k+1) step); n_bins for depths outside [dmin, dmax); -1 where ``ignore``."""
    n = n_depth_bins(dmin, dmax, step)
    d = np.asarray(depth, dtype=np.float64)
    with np.errstate(invalid="ignore"):
        k = np.floor((d - dmin) / step)
    ok = np.isfinite(k) & (k >= 0) & (k < n)
    out = np.full(d.shape, n, dtype=np.int64)
    out[ok] = k[ok].astype(np.int64)
    if ignore is not None:
        out[ignore] = -1
    return out


def lidar_depth_target(points_ego: np.ndarray, K: np.ndarray, cam_to_ego: np.ndarray,
                       image_size: tuple[int, int], feature_stride: int, dmin: float = 2.0,
                       dmax: float = 90.0, step: float = 1.0, return_depth: bool = False,
                       max_grade: float = 0.04, agree: float = 1.1, strip_px: float = 1.0):
    """Depth class per feature cell, (h_f, w_f) int64: bins as ``depth_to_bins``, -1 =
    no supervision (see the section comment above).

    ``points_ego`` (N, >=3) LiDAR points in the ego frame (metres; the key frame plus
    earlier sweeps), ``K`` the intrinsics of the network input of ``image_size`` (w, h),
    ``cam_to_ego`` (4, 4). Depth is along the optical axis. With ``return_depth`` also
    returns the target depth (h_f, w_f) float32 metres (NaN where ignored)."""
    w, h = image_size
    s = int(feature_stride)
    hf, wf = h // s, w // s
    pts = np.asarray(points_ego, dtype=np.float64)
    if pts.ndim != 2 or pts.shape[1] < 3:
        raise InputError("points_ego", "an (N, >=3) array of ego-frame points", f"shape {pts.shape}")
    T = np.asarray(cam_to_ego, dtype=np.float64)
    pts = pts[np.isfinite(pts[:, :3]).all(1), :3]
    uv, z = project_to_image(pts, K, T) if len(pts) else (np.zeros((0, 2)), np.zeros(0))
    inside = (z > 0.5) & np.isfinite(uv).all(1) & (uv[:, 0] >= -0.5) & (uv[:, 0] < w - 0.5) \
        & (uv[:, 1] >= -0.5) & (uv[:, 1] < h - 0.5)
    flat = flat_points_mask(pts)
    uv, z, xyz, flat = uv[inside], z[inside], pts[inside], flat[inside]
    cu = np.minimum(np.floor((uv[:, 0] + 0.5) / s).astype(np.int64), wf - 1)
    cv = np.minimum(np.floor((uv[:, 1] + 0.5) / s).astype(np.int64), hf - 1)
    keep = (cu >= 0) & (cv >= 0) & (cv < hf)
    uv, z, xyz, cu, cv, flat = uv[keep], z[keep], xyz[keep], cu[keep], cv[keep], flat[keep]
    depth = np.full(hf * wf, np.nan)
    if len(z) == 0:
        d = depth.reshape(hf, wf)
        t = depth_to_bins(d, dmin, dmax, step, ignore=np.ones((hf, wf), bool))
        return (t, d.astype(np.float32)) if return_depth else t
    vc_of_row = np.arange(hf) * s + (s - 1) / 2.0

    # 1. surface cells: bracketing returns in a thin strip around the centre column, on
    #    one road-like plane (a wider strip pairs returns of other surfaces beside it)
    strip = np.flatnonzero(flat & (np.abs(uv[:, 0] - (cu * s + (s - 1) / 2.0)) <= strip_px))
    order = strip[np.lexsort((uv[strip, 1], cu[strip]))]  # by column, then top to bottom
    col_s, v_s, z_s, p_s = cu[order], uv[order, 1], z[order], xyz[order]
    key = col_s * (h + 1.0) + v_s
    if len(key) >= 2:
        qcol = np.repeat(np.arange(wf)[None, :], hf, 0).reshape(-1)
        qv = np.repeat(vc_of_row[:, None], wf, 1).reshape(-1)
        i = np.searchsorted(key, qcol * (h + 1.0) + qv)  # first return at or below the centre
        a_, b_ = np.clip(i - 1, 0, len(key) - 1), np.clip(i, 0, len(key) - 1)
        ok = (i >= 1) & (i < len(key)) & (col_s[a_] == qcol) & (col_s[b_] == qcol)
        ok &= (v_s[b_] - v_s[a_]) <= 3.0 * s  # no interpolation over more than three cells
        dz = np.abs(p_s[a_, 2] - p_s[b_, 2])
        dxy = np.hypot(p_s[a_, 0] - p_s[b_, 0], p_s[a_, 1] - p_s[b_, 1])
        ok &= dz <= max_grade * dxy + 0.05
        with np.errstate(divide="ignore", invalid="ignore"):
            f = (qv - v_s[a_]) / np.maximum(v_s[b_] - v_s[a_], 1e-9)
            inv = (1.0 - f) / z_s[a_] + f / z_s[b_]
        depth[ok] = 1.0 / inv[ok]

    # 2. object cells: the return nearest the centre, where the cell's returns agree. A
    #    ground return counts only if its row is so close to the centre's that the ground's
    #    depth changes by under half a bin in between (depth grows ~ d^2 / (1.5 m fy) a row)
    fy = float(np.asarray(K, np.float64)[1, 1])
    vc = cv * s + (s - 1) / 2.0
    rows_ok = np.abs(uv[:, 1] - vc) * z * z / (1.5 * fy) <= 0.5 * step
    use = ~flat | rows_ok
    cell = (cv * wf + cu)[use]
    zu, uvu = z[use], uv[use]
    centre = np.stack([cu[use] * s + (s - 1) / 2.0, vc[use]], 1)
    dist = np.hypot(*(uvu - centre).T)
    near = np.full(hf * wf, np.inf)
    far = np.zeros(hf * wf)
    np.minimum.at(near, cell, zu)
    np.maximum.at(far, cell, zu)
    o = np.lexsort((dist, cell))
    first = np.r_[True, cell[o][1:] != cell[o][:-1]] if len(o) else np.zeros(0, bool)
    obj = np.full(hf * wf, np.nan)
    obj[cell[o][first]] = zu[o][first]
    best = np.full(hf * wf, np.inf)
    best[cell[o][first]] = dist[o][first]
    consistent = (far <= near * agree) & (best <= 0.5 * s)
    fill = ~np.isfinite(depth) & np.isfinite(obj) & consistent
    depth[fill] = obj[fill]
    d = depth.reshape(hf, wf)
    target = depth_to_bins(d, dmin, dmax, step, ignore=~np.isfinite(d))
    return (target, d.astype(np.float32)) if return_depth else target


def target_accuracy(target: np.ndarray, truth_depth: np.ndarray, dmin: float = 2.0, dmax: float = 90.0,
                    step: float = 1.0, bands=INTERVAL_PAIRS_M) -> dict:
    """How well depth classes (h_f, w_f) (-1 ignored, n_bins invalid) match the true depth
    (h_f, w_f) metres (0 or NaN = unknown, e.g. sky) per band of true depth.

    Per band: ``cells`` with a known true depth, ``supervised`` share of them with a
    target (not -1), ``within_1_bin`` share of the supervised whose class is within one
    bin of the truth's, ``invalid`` share of the supervised labelled invalid, and
    ``median_error_m`` (target bin centre - truth) over the supervised non-invalid ones."""
    n = n_depth_bins(dmin, dmax, step)
    t = np.asarray(target).reshape(-1)
    d = np.asarray(truth_depth, dtype=np.float64).reshape(-1)
    known = np.isfinite(d) & (d > 0)
    truth_bin = depth_to_bins(np.where(known, d, np.nan), dmin, dmax, step)
    centre = dmin + (t + 0.5) * step
    out = {}
    for lo, hi in bands:
        sel = known & (d >= lo) & (d < hi)
        sup = sel & (t >= 0)
        val = sup & (t < n)
        key = f"{lo:g}-{hi:g}"
        out[key] = {
            "cells": int(sel.sum()),
            "supervised": float(sup.sum() / max(sel.sum(), 1)),
            "within_1_bin": float((np.abs(t[sup] - truth_bin[sup]) <= 1).sum() / max(sup.sum(), 1)),
            "invalid": float(((t == n) & sup).sum() / max(sup.sum(), 1)),
            "median_error_m": float(np.median(centre[val] - d[val])) if val.any() else float("nan"),
            "n_supervised": int(sup.sum()),
        }
    return out
