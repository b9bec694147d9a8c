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
    n = n_depth_bins(dmin, dmax, step)
    m = block_min(np.asarray(dense, dtype=np.float32), out_size)
    with np.errstate(invalid="ignore"):
        k = np.floor((m - dmin) / step)
    ok = (m > 0) & (m >= dmin) & (k < n)
    out = np.full(m.shape, n, dtype=np.int64)
    out[ok] = k[ok].astype(np.int64)
    return out


def bin_centres(dmin: float = 2.0, dmax: float = 90.0, step: float = 1.0) -> np.ndarray:
    """Depth (metres) at the centre of each bin, (n_bins,) float32."""
    n = n_depth_bins(dmin, dmax, step)
    return (dmin + (np.arange(n) + 0.5) * step).astype(np.float32)
