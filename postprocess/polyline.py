"""Polyline helpers: smoothing, simplification, end extension, resampling, length.

Units are whatever the points are in (pixels during vectorisation, metres in the
metrics); every function takes and returns (K, 2) float arrays ordered along the line.
"""
from __future__ import annotations

import cv2
import numpy as np

from superfusion.runtime.polyline import densify, length, resample, resample_every  # noqa: F401 - re-exported


def smooth(pts: np.ndarray, window: int = 5) -> np.ndarray:
    """Moving average over ``window`` consecutive points; the window shrinks towards the
    two ends so that the end points stay where they are."""
    pts = np.asarray(pts, np.float64)
    n = len(pts)
    if window <= 1 or n < 3:
        return pts.copy()
    half = window // 2
    idx = np.arange(n)
    h = np.minimum(np.minimum(idx, n - 1 - idx), half)  # symmetric half-width per point
    c = np.vstack([np.zeros((1, 2)), np.cumsum(pts, axis=0)])
    return (c[idx + h + 1] - c[idx - h]) / (2 * h + 1)[:, None]


def simplify(pts: np.ndarray, tolerance: float) -> np.ndarray:
    """Douglas-Peucker simplification (OpenCV) keeping both end points; ``tolerance`` is
    the largest allowed deviation in the points' units."""
    pts = np.asarray(pts, np.float64)
    if len(pts) < 3 or tolerance <= 0:
        return pts.copy()
    out = cv2.approxPolyDP(pts.astype(np.float32).reshape(-1, 1, 2), float(tolerance), False)
    return out.reshape(-1, 2).astype(np.float64)  # float32 vertices: ~1e-4 px off at most


def extend_ends(pts: np.ndarray, amount: float, tangent_span: int = 3, ends=(True, True)) -> np.ndarray:
    """Move the end points outwards by ``amount`` along the end tangents (measured over
    ``tangent_span`` points); ``ends`` says which of (first, last) to move."""
    pts = np.asarray(pts, np.float64).copy()
    if len(pts) < 2 or amount <= 0:
        return pts
    k = min(tangent_span, len(pts) - 1)
    for end, inner, on in ((0, k, ends[0]), (len(pts) - 1, len(pts) - 1 - k, ends[1])):
        if not on:
            continue
        v = pts[end] - pts[inner]
        n = float(np.hypot(v[0], v[1]))
        if n > 1e-9:
            pts[end] = pts[end] + v / n * amount
    return pts


