"""Camera frustum -> BEV cell mapping, precomputed per calibration (numpy only).

The lift-splat step sums ``depth_prob[d, v, u] * context[:, v, u]`` over every frustum
point (depth bin d, feature pixel (v, u)) that falls into a BEV cell. Which point falls
into which cell depends only on the calibration, so it is computed here once per
(intrinsics, cam_to_ego, config) and handed to the network as index tensors:

- ``depth_index`` (M,): flat index of each kept frustum point into the depth
  probabilities (B, D, h_f, w_f) flattened, points SORTED by BEV cell;
- ``feature_index`` (M,): flat index of the same point's pixel into (B, h_f * w_f);
- ``bounds`` (U + 1,): segment k (= k-th non-empty cell) is rows bounds[k]:bounds[k+1];
- ``cell_map`` (B * H * W,): for each BEV cell (row-major (b, row, col)) its segment,
  or U where no frustum point lands (the network appends a zero row there).

The network then needs only gathers, a float64 cumulative sum and differences (see
``export/pooling.py``): no scatter, so onnxruntime is exact and deterministic on any
number of threads. Frames: ego x forward, y left, z up; camera OpenCV axes.
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from .config import ModelConfig
from .errors import CalibrationError


@dataclass
class FrustumIndex:
    """Pooling indices of one calibration (or of a batch, after ``batch_frustum``)."""

    depth_index: np.ndarray
    feature_index: np.ndarray
    bounds: np.ndarray
    cell_map: np.ndarray
    batch: int = 1

    @property
    def n_points(self) -> int:
        return int(len(self.depth_index))

    @property
    def n_segments(self) -> int:
        return int(len(self.bounds) - 1)

    def arrays(self) -> dict[str, np.ndarray]:
        """The network inputs, named as the model's forward arguments."""
        return {
            "frustum_depth_index": self.depth_index,
            "frustum_feature_index": self.feature_index,
            "frustum_bounds": self.bounds,
            "frustum_cell_map": self.cell_map,
        }


def centre_rays(K: np.ndarray, image_size: tuple[int, int], feature_stride: int) -> np.ndarray:
    """Camera-frame rays (h_f, w_f, 3) with z = 1 through the feature cells' centres:
    feature pixel (v, u) at stride s sits at input pixel (u s + (s - 1) / 2, v s + ...)."""
    w, h = image_size
    s = int(feature_stride)
    u = np.arange(w // s) * s + (s - 1) / 2.0
    v = np.arange(h // s) * s + (s - 1) / 2.0
    uu, vv = np.meshgrid(u, v)  # (h_f, w_f)
    return np.stack([uu, vv, np.ones_like(uu)], axis=-1) @ np.linalg.inv(np.asarray(K, np.float64)).T


def frustum_points_ego(K: np.ndarray, cam_to_ego: np.ndarray, config: ModelConfig) -> np.ndarray:
    """Ego-frame xyz (D, h_f, w_f, 3) metres of every frustum point.

    ``K`` is the (3, 3) intrinsics of the network input image (``config.image_size``).
    Feature pixel (v, u) at stride s sits at input pixel (u s + (s - 1) / 2, v s + ...);
    depth bin k at depth_min + (k + 0.5) depth_step metres along the optical axis."""
    K = np.asarray(K, dtype=np.float64)
    T = np.asarray(cam_to_ego, dtype=np.float64)
    if K.shape != (3, 3) or not np.all(np.isfinite(K)) or abs(np.linalg.det(K)) < 1e-12:
        raise CalibrationError("intrinsics", "a finite, invertible 3x3 matrix", f"shape {K.shape}")
    if T.shape != (4, 4) or not np.all(np.isfinite(T)):
        raise CalibrationError("cam_to_ego", "a finite 4x4 matrix", f"shape {T.shape}")
    rays = centre_rays(K, config.image_size, config.feature_stride)  # (h_f, w_f, 3), z = 1
    depths = config.depth_min + (np.arange(config.n_depth_bins) + 0.5) * config.depth_step
    cam = depths[:, None, None, None] * rays[None]  # (D, h_f, w_f, 3)
    return cam @ T[:3, :3].T + T[:3, 3]


def frustum_index(K: np.ndarray, cam_to_ego: np.ndarray, config: ModelConfig) -> FrustumIndex:
    """Pooling indices (see module docstring) for one camera calibration; deterministic."""
    grid = config.grid
    H, W = grid.shape
    pts = frustum_points_ego(K, cam_to_ego, config).reshape(-1, 3)
    row, col = grid.cell_index(pts[:, :2])
    keep = (row >= 0) & (pts[:, 2] >= config.z_range[0]) & (pts[:, 2] < config.z_range[1])
    flat = np.flatnonzero(keep)  # index into (D, h_f, w_f) flattened
    cell = (row[keep] * W + col[keep]).astype(np.int64)
    order = np.argsort(cell.astype(grid.cell_dtype), kind="stable")  # the int64 ids' order, faster
    cell, flat = cell[order], flat[order].astype(np.int64)
    hw = config.feature_size[0] * config.feature_size[1]
    starts = np.flatnonzero(np.r_[True, cell[1:] != cell[:-1]]) if len(cell) else np.zeros(0, np.int64)
    bounds = np.r_[starts, len(cell)].astype(np.int64)
    cell_map = np.full(H * W, len(starts), dtype=np.int64)
    cell_map[cell[starts]] = np.arange(len(starts), dtype=np.int64)
    return FrustumIndex(flat, flat % hw, bounds, cell_map)


def batch_frustum(items: list[FrustumIndex], config: ModelConfig) -> FrustumIndex:
    """Concatenate per-sample indices into one batch (sample b's indices offset into the
    flattened (B, ...) tensors); empty cells of every sample point at the one shared
    zero row U_total."""
    if not items:
        raise CalibrationError("frustum batch", "at least one calibration", "an empty list")
    D = config.n_depth_bins
    hw = config.feature_size[0] * config.feature_size[1]
    dep, feat, bnd, cmap = [], [], [np.zeros(1, np.int64)], []
    m_off = u_off = 0
    total_u = sum(it.n_segments for it in items)
    for b, it in enumerate(items):
        dep.append(it.depth_index + b * D * hw)
        feat.append(it.feature_index + b * hw)
        bnd.append(it.bounds[1:] + m_off)
        u = it.n_segments
        cmap.append(np.where(it.cell_map < u, it.cell_map + u_off, total_u))
        m_off += it.n_points
        u_off += u
    return FrustumIndex(np.concatenate(dep), np.concatenate(feat), np.concatenate(bnd),
                        np.concatenate(cmap), batch=len(items))


class FrustumCache:
    """A small per-calibration cache of ``frustum_index`` (keyed by the matrices' bytes)."""

    def __init__(self, config: ModelConfig, maxsize: int = 16):
        self.config = config
        self.maxsize = maxsize
        self._store: dict[bytes, FrustumIndex] = {}

    def __call__(self, K: np.ndarray, cam_to_ego: np.ndarray) -> FrustumIndex:
        key = np.asarray(K, np.float64).tobytes() + np.asarray(cam_to_ego, np.float64).tobytes()
        hit = self._store.pop(key, None)
        if hit is None:
            hit = frustum_index(K, cam_to_ego, self.config)
        self._store[key] = hit  # most recent last
        while len(self._store) > self.maxsize:
            self._store.pop(next(iter(self._store)))
        return hit
