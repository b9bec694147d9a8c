"""Operations on many ordered pixel polylines at once (concatenated, with start offsets).

Lines are given as one (N, 2) array of [u, v] pixel coordinates (u = column, v = row)
and ``starts`` (L + 1,) so that line l is ``uv[starts[l]:starts[l + 1]]``. Every
operation is a handful of whole-array numpy calls, whatever the number of lines.
"""
from __future__ import annotations

import numpy as np


def line_ids(starts: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """(line id, line start, line end (exclusive)) of every point."""
    starts = np.asarray(starts, np.int64)
    lens = np.diff(starts)
    lid = np.repeat(np.arange(len(lens)), lens)
    return lid, starts[:-1][lid], starts[1:][lid]


def smooth_lines(uv: np.ndarray, starts: np.ndarray, window: int) -> np.ndarray:
    """Moving average over ``window`` points within each line; the window shrinks
    symmetrically near a line's ends, so end points stay put."""
    uv = np.asarray(uv, np.float64)
    if window <= 1 or len(uv) == 0:
        return uv.copy()
    _, a, b = line_ids(starts)
    i = np.arange(len(uv))
    h = np.minimum(np.minimum(i - a, b - 1 - i), window // 2)
    c = np.vstack([np.zeros((1, 2)), np.cumsum(uv, axis=0)])
    return (c[i + h + 1] - c[i - h]) / (2 * h + 1)[:, None]


def normals(uv: np.ndarray, starts: np.ndarray, span: int = 2) -> np.ndarray:
    """Unit normals (N, 2) (tangent turned +90 deg) from central differences over
    ``span`` points each side, within each line."""
    _, a, b = line_ids(starts)
    i = np.arange(len(uv))
    t = uv[np.minimum(i + span, b - 1)] - uv[np.maximum(i - span, a)]
    t /= np.maximum(np.hypot(t[:, 0], t[:, 1]), 1e-9)[:, None]
    return np.stack([-t[:, 1], t[:, 0]], axis=1)


def recentre(uv: np.ndarray, starts: np.ndarray, label_image: np.ndarray, cls: np.ndarray,
             radius_px: int, span: int = 2) -> np.ndarray:
    """Move each ridge point (integer pixel coordinates) to the centre of its class's
    run of pixels along the image axis closest to the line's normal (column for a
    line running along u, row for one along v; 2 radius + 1 cells, integer gathers
    only). For a straight line the run's centre lies on the centre line; thinning
    leaves the ridge up to half a pixel off it. Cells beyond the raster's border are
    left out symmetrically, so a line cut by the border is not pulled inwards."""
    if len(uv) == 0:
        return uv
    H, W = label_image.shape
    n = normals(uv, starts, span)
    across_v = np.abs(n[:, 1]) >= np.abs(n[:, 0])  # normal mostly along v: sample the column
    u = np.rint(uv[:, 0]).astype(np.int32)
    v = np.rint(uv[:, 1]).astype(np.int32)
    R = int(radius_px)
    s = np.arange(-R, R + 1, dtype=np.int32)
    base = np.where(across_v, v, u)
    lim = np.where(across_v, H, W).astype(np.int32)
    pos = base[:, None] + s[None, :]  # (N, S) coordinate along the sampled axis
    inside = (pos >= 0) & (pos < lim[:, None])
    inside &= inside[:, ::-1]
    np.clip(pos, 0, lim[:, None] - 1, out=pos)
    # flat index into the label image: along a column (step W) or along a row (step 1)
    flat = np.where(across_v[:, None], pos * W + u[:, None], v[:, None] * W + pos)
    w = (label_image.reshape(-1)[flat] == np.asarray(cls, np.uint8)[:, None]) & inside
    cnt = w.sum(axis=1)
    off = np.where(cnt > 0, (w * s[None, :]).sum(axis=1) / np.maximum(cnt, 1), 0.0)
    out = uv.astype(np.float64).copy()
    out[across_v, 1] += off[across_v]
    out[~across_v, 0] += off[~across_v]
    return out


def end_axes(cos2: np.ndarray, sin2: np.ndarray, valid: np.ndarray, chains: list[np.ndarray], k: int):
    """Per chain, the mean line axis of the direction head over its first and its last
    ``k`` pixels (doubled-angle mean of per-pixel cos 2a, sin 2a where ``valid``), as
    [(axis_first, axis_last)] of unit (2,) arrays or None where no pixel is valid."""
    if not chains:
        return []
    heads = [c[:k] for c in chains] + [c[-k:] for c in chains]
    idx = np.concatenate(heads)
    starts = np.concatenate([[0], np.cumsum([len(h) for h in heads])[:-1]])
    v = valid[idx].astype(np.float64)
    C = np.add.reduceat(cos2[idx] * v, starts)
    S = np.add.reduceat(sin2[idx] * v, starts)
    N = np.add.reduceat(v, starts)
    ang = 0.5 * np.arctan2(S, C)
    ok = (N > 0) & (np.hypot(C, S) > 1e-6 * np.maximum(N, 1))
    axes = [np.array([np.cos(a), np.sin(a)]) if good else None for a, good in zip(ang, ok)]
    m = len(chains)
    return list(zip(axes[:m], axes[m:]))
