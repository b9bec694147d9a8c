"""Arc-length geometry of polylines (K, 2), in whatever units the points are in: the one
implementation of length and resampling that the GT reader, the vectoriser, the metrics
and the pictures share (numpy only, so every component may use it)."""
from __future__ import annotations

import numpy as np


def arc_length(pts: np.ndarray) -> np.ndarray:
    """Cumulative length (K,) along a polyline (K, 2), starting at 0."""
    pts = np.asarray(pts, np.float64)
    if len(pts) == 0:
        return np.zeros(0)
    return np.r_[0.0, np.cumsum(np.hypot(*np.diff(pts, axis=0).T))]


def length(pts: np.ndarray) -> float:
    """Total length of a polyline (K, 2)."""
    pts = np.asarray(pts, np.float64)
    if len(pts) < 2:
        return 0.0
    return float(np.hypot(*np.diff(pts, axis=0).T).sum())


def _at(pts: np.ndarray, s: np.ndarray, t: np.ndarray) -> np.ndarray:
    return np.stack([np.interp(t, s, pts[:, 0]), np.interp(t, s, pts[:, 1])], axis=1)


def resample(pts: np.ndarray, num: int) -> np.ndarray:
    """``num`` points evenly spaced by arc length along the polyline (end points kept)."""
    pts = np.asarray(pts, np.float64)
    if len(pts) == 0:
        return np.zeros((0, 2))
    if len(pts) == 1:
        return np.repeat(pts, num, axis=0)
    s = arc_length(pts)
    if s[-1] <= 0:
        return np.repeat(pts[:1], num, axis=0)
    return _at(pts, s, np.linspace(0.0, s[-1], num))


def resample_every(pts: np.ndarray, step: float) -> np.ndarray:
    """Points every ``step`` along the polyline from its start, the last point always kept
    (a zero-length line gives its first point)."""
    pts = np.asarray(pts, np.float64)
    s = arc_length(pts)
    if len(pts) == 0 or s[-1] <= 0:
        return pts[:1]
    t = np.arange(0.0, s[-1], step)
    if s[-1] - t[-1] > 1e-6:
        t = np.append(t, s[-1])
    return _at(pts, s, t)


def densify(pts: np.ndarray, step: float) -> np.ndarray:
    """The polyline resampled evenly with spacing at most ``step`` (at least 2 points)."""
    pts = np.asarray(pts, np.float64)
    s = arc_length(pts)
    if len(pts) < 2 or s[-1] <= 0:
        return pts
    return _at(pts, s, np.linspace(0, s[-1], max(2, int(s[-1] / step) + 1)))
