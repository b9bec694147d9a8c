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

With ``config.preprocessing == "public"`` the frustum points and their cells are the
authors' (``runtime.public.frustum_cells``: pixels on a linspace over the image, each
depth bin's start, float32, truncation to cells), in the same contract and sort.
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from . import kernels, public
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


def _checked(K: np.ndarray, cam_to_ego: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    K = np.asarray(K, dtype=np.float64)
    T = np.asarray(cam_to_ego, dtype=np.float64)
    if K.shape != (3, 3) or not np.all(np.isfinite(K)) or abs(np.linalg.det(K)) < 1e-12:
        raise CalibrationError("intrinsics", "a finite, invertible 3x3 matrix", f"shape {K.shape}")
    if T.shape != (4, 4) or not np.all(np.isfinite(T)):
        raise CalibrationError("cam_to_ego", "a finite 4x4 matrix", f"shape {T.shape}")
    return K, T


def _depth_centres(config: ModelConfig) -> np.ndarray:
    return config.depth_min + (np.arange(config.n_depth_bins) + 0.5) * config.depth_step


def frustum_points_ego(K: np.ndarray, cam_to_ego: np.ndarray, config: ModelConfig) -> np.ndarray:
    """Ego-frame xyz (D, h_f, w_f, 3) metres of every frustum point.

    ``K`` is the (3, 3) intrinsics of the network input image (``config.image_size``).
    Feature pixel (v, u) at stride s sits at input pixel (u s + (s - 1) / 2, v s + ...);
    depth bin k at depth_min + (k + 0.5) depth_step metres along the optical axis. This is
    the definition ``frustum_index`` reproduces bit for bit."""
    K, T = _checked(K, cam_to_ego)
    rays = centre_rays(K, config.image_size, config.feature_stride)  # (h_f, w_f, 3), z = 1
    cam = _depth_centres(config)[:, None, None, None] * rays[None]  # (D, h_f, w_f, 3)
    return cam @ T[:3, :3].T + T[:3, 3]


#: how close (in cells, and in metres for the z limits) to a cell border or a z limit a
#: frustum point's cheap coordinate must be for ``frustum_index`` to compute it the exact
#: way; the two ways differ by ~1e-13 m
_NEAR = 1e-7


def frustum_index(K: np.ndarray, cam_to_ego: np.ndarray, config: ModelConfig,
                  source_size: tuple[int, int] | None = None) -> FrustumIndex:
    """Pooling indices (see module docstring) for one camera calibration; deterministic.

    The cells are those of ``frustum_points_ego``'s points bit for bit, without computing
    every point that way: each point is first placed by the cheaper d * (R ray) + t (one
    product per coordinate instead of a 3 x 3 matrix product, ~1e-13 m off); only where that
    lands within ``_NEAR`` of a cell border or a z limit -- where the difference could
    matter -- are the points of its image row computed exactly as ``frustum_points_ego``
    does (the same per-row matrix products). With numba (the ``fast`` extra) the placement
    and the sort are compiled loops (``runtime.kernels``), the same arrays. The public
    preprocessing takes ``_frustum_index_public`` (numpy, never the compiled kernels);
    ``source_size`` (W0, H0), the camera image's size before the resize, makes it the
    authors' arithmetic bit for bit (``runtime.public.frustum_points``); the project's
    preprocessing ignores it."""
    K, T = _checked(K, cam_to_ego)
    if config.preprocessing == "public":
        return _frustum_index_public(K, T, config, source_size)
    grid = config.grid
    H, W = grid.shape
    res = grid.resolution
    z0, z1 = config.z_range
    rays = centre_rays(K, config.image_size, config.feature_stride)  # (h_f, w_f, 3)
    depths = _depth_centres(config)
    R, t = T[:3, :3], T[:3, 3]
    dirs = rays @ R.T  # (h_f, w_f, 3): the rays in the ego frame
    if kernels.available():
        return _frustum_index_compiled(config, rays, depths, R, t, dirs)
    d = depths[:, None, None]
    cx = (d * dirs[..., 0] + t[0] - grid.xmin) / res  # (D, h_f, w_f): cell coordinates
    cy = (d * dirs[..., 1] + t[1] - grid.ymin) / res
    z = d * dirs[..., 2] + t[2]
    col, row = np.floor(cx), np.floor(cy)
    near = (cx - col < _NEAR) | (cx - col > 1 - _NEAR) | (cy - row < _NEAR) | (cy - row > 1 - _NEAR)
    near |= (np.abs(z - z0) < _NEAR) | (np.abs(z - z1) < _NEAR)
    kv = np.flatnonzero(near.any(axis=2))  # the (depth bin, image row) slices to redo exactly
    if len(kv):
        k, v = np.divmod(kv, rays.shape[0])
        col[k, v], row[k, v], z[k, v] = _exact_rows(k, v, rays, depths, R, t, config)
    keep = (col >= 0) & (col < W) & (row >= 0) & (row < H) & (z >= z0) & (z < z1)
    flat = np.flatnonzero(keep)  # index into (D, h_f, w_f) flattened
    cell = row.ravel()[flat].astype(np.int64) * W + col.ravel()[flat].astype(np.int64)
    order = np.argsort(cell.astype(grid.cell_dtype), kind="stable")  # the int64 ids' order, faster
    cell, flat = cell[order], flat[order].astype(np.int64)
    hw = config.feature_size[0] * config.feature_size[1]
    starts = np.flatnonzero(np.r_[True, cell[1:] != cell[:-1]]) if len(cell) else np.zeros(0, np.int64)
    bounds = np.r_[starts, len(cell)].astype(np.int64)
    cell_map = np.full(H * W, len(starts), dtype=np.int64)
    cell_map[cell[starts]] = np.arange(len(starts), dtype=np.int64)
    return FrustumIndex(flat, flat % hw, bounds, cell_map)


def _exact_rows(k: np.ndarray, v: np.ndarray, rays: np.ndarray, depths: np.ndarray, R: np.ndarray, t: np.ndarray,
                config: ModelConfig) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """(col, row, z), each (rows, w_f), of the frustum points of depth bins ``k`` on image
    rows ``v``, computed exactly as ``frustum_points_ego`` does (the same per-row matrix
    products): where the cheap placement lands near a border."""
    grid = config.grid
    exact = (depths[k, None, None] * rays[v]) @ R.T + t
    return (np.floor((exact[..., 0] - grid.xmin) / grid.resolution),
            np.floor((exact[..., 1] - grid.ymin) / grid.resolution), exact[..., 2])


def _frustum_index_compiled(config: ModelConfig, rays: np.ndarray, depths: np.ndarray, R: np.ndarray,
                            t: np.ndarray, dirs: np.ndarray) -> FrustumIndex:
    """``frustum_index`` with the compiled kernels (``runtime.kernels``), from its rays and
    their ego-frame directions: the same arrays. The cheap placement and the counting sort
    run compiled; the rows near a border are redone with the same numpy matrix products as
    the numpy path."""
    grid = config.grid
    H, W = grid.shape
    res = grid.resolution
    z0, z1 = config.z_range
    k = kernels.compiled()
    cell, near = k.frustum_cells(depths, np.ascontiguousarray(dirs), np.ascontiguousarray(t), grid.xmin, grid.ymin,
                                 res, W, H, float(z0), float(z1), _NEAR)
    kv = np.flatnonzero(near)
    if len(kv):
        col, row, z = _exact_rows(*np.divmod(kv, rays.shape[0]), rays, depths, R, t, config)
        keep = (col >= 0) & (col < W) & (row >= 0) & (row < H) & (z >= z0) & (z < z1)
        ids = np.where(keep, row * W + col, -1).astype(np.int64)  # exact: integers below 2^53
        w_f = rays.shape[1]
        cell.reshape(-1, w_f)[kv] = ids
    order, bounds, cell_map = k.segments(cell, H * W)
    hw = config.feature_size[0] * config.feature_size[1]
    return FrustumIndex(order, order % hw, bounds, cell_map)


def _frustum_index_public(K: np.ndarray, cam_to_ego: np.ndarray, config: ModelConfig,
                          source_size: tuple[int, int] | None) -> FrustumIndex:
    """``frustum_index`` of the authors' frustum (``runtime.public.frustum_cells``): the
    kept points sorted by cell (stable), in the same contract."""
    H, W = config.grid.shape
    cells = public.frustum_cells(K, cam_to_ego, config, source_size)
    order, bounds, cell_map = public.sorted_segments(cells, H * W)
    hw = config.feature_size[0] * config.feature_size[1]
    return FrustumIndex(order, order % hw, bounds, cell_map)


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
    """A small per-calibration cache of ``frustum_index`` (keyed by the matrices' bytes and
    the source image size, which only the public preprocessing uses)."""

    def __init__(self, config: ModelConfig, maxsize: int = 16):
        self.config = config
        self.maxsize = maxsize
        self._store: dict[bytes, FrustumIndex] = {}

    def __call__(self, K: np.ndarray, cam_to_ego: np.ndarray,
                 source_size: tuple[int, int] | None = None) -> FrustumIndex:
        if self.config.preprocessing != "public":
            source_size = None
        key = np.asarray(K, np.float64).tobytes() + np.asarray(cam_to_ego, np.float64).tobytes()
        if source_size is not None:
            key += np.asarray(source_size, np.int64).tobytes()
        hit = self._store.pop(key, None)
        if hit is None:
            hit = frustum_index(K, cam_to_ego, self.config, source_size)
        self._store[key] = hit  # most recent last
        while len(self._store) > self.maxsize:
            self._store.pop(next(iter(self._store)))
        return hit
