"""LiDAR points -> pillars (dynamic voxelisation, no cap per pillar) and the 15 point
features, per frame, in numpy.

Points are (N, 5) [x, y, z, intensity, dt] in the EGO frame (metres, seconds). Kept
points (inside the BEV grid and ``z_range``, at least ``lidar_min_distance`` from the
ego origin in xy) are SORTED by pillar (BEV cell, row-major), so the network's mean per
pillar is a segment reduction (``export/pooling.py``) with no scatter:

- ``features`` (N', 15) float32, columns ``runtime.config.POINT_FEATURES``: the point,
  the number of points in its pillar, offsets to the pillar's centroid, the centroid,
  offsets to the pillar's centre (x, y cell centre; z centre of ``z_range``);
- ``bounds`` (P + 1,): pillar k holds rows bounds[k]:bounds[k+1];
- ``cell_map`` (B * H * W,): each BEV cell's pillar, or P where the cell is empty.

N = 0 is fine: zero rows, ``bounds == [0]``, every cell maps to the zero row.
``config.max_points`` > 0 keeps only the first that many points (arrival order).

With ``config.preprocessing == "public"`` the rows are the authors' (``runtime.public``):
the first ``max_points`` points and zero padding rows up to that count, cells by
truncation, and ``features`` has a 16th column, the mask: padding rows and points outside
the grid are all kept, in the pillar of cell (0, 0) (row 0, col 0) with mask 0, where the
network's mean over the pillar's rows counts them, as the authors' scatter mean does.
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from . import kernels, public
from .config import POINT_FEATURES, ModelConfig
from .errors import InputError


@dataclass
class PillarIndex:
    features: np.ndarray
    bounds: np.ndarray
    cell_map: np.ndarray
    batch: int = 1

    @property
    def n_points(self) -> int:
        return int(len(self.features))

    @property
    def n_pillars(self) -> int:
        return int(len(self.bounds) - 1)

    def arrays(self) -> dict[str, np.ndarray]:
        """The network inputs, named as the model's forward arguments."""
        return {"point_features": self.features, "pillar_bounds": self.bounds, "pillar_cell_map": self.cell_map}


def pillarize(points_ego: np.ndarray, config: ModelConfig) -> PillarIndex:
    """Assign ego-frame points (N, 5) to pillars and build their features (see module doc).

    The arithmetic is float64 per point, cast to float32 once (the features equal those of
    the plain "convert everything, filter, sort, concatenate" formulation bit for bit,
    tests/test_pillars.py). With numba installed (the ``fast`` extra) the work is two
    compiled loops and a counting sort (``runtime.kernels``), ~4x faster, the same arrays;
    the numpy path gets its speed from a cheap first cut of the points far outside the
    grid, testing only the columns that decide, sorting 16-bit cell ids (numpy's radix
    sort) and writing the features column by column. The public preprocessing takes
    ``_pillarize_public`` (numpy, never the compiled kernels)."""
    pts = np.asarray(points_ego)
    if pts.ndim != 2 or pts.shape[1] != 5:
        raise InputError("points", "an (N, 5) array [x, y, z, intensity, dt] in the ego frame", f"shape {pts.shape}")
    if config.preprocessing == "public":
        return _pillarize_public(pts, config)
    if config.max_points:
        pts = pts[:config.max_points]
    if kernels.available() and pts.dtype in (np.float32, np.float64):
        return _pillarize_compiled(np.ascontiguousarray(pts), config)
    return _pillarize_numpy(pts, config)


def _pillarize_public(pts: np.ndarray, config: ModelConfig) -> PillarIndex:
    """``pillarize`` of the authors' pillar input (``runtime.public.voxel_features``): every
    capped and padding row, sorted by cell (stable), 16 columns."""
    H, W = config.grid.shape
    feats, cell = public.voxel_features(pts, config)
    order, bounds, cell_map = public.sorted_segments(cell, H * W)
    return PillarIndex(np.ascontiguousarray(feats[order]), bounds, cell_map)


def _pillarize_compiled(pts: np.ndarray, config: ModelConfig) -> PillarIndex:
    """``pillarize`` with the compiled kernels (``runtime.kernels``): the same arrays."""
    grid = config.grid
    H, W = grid.shape
    z0, z1 = config.z_range
    k = kernels.compiled()
    cell = k.pillar_cells(pts, grid.xmin, grid.ymin, grid.resolution, W, H, z0, z1, config.lidar_min_distance)
    order, bounds, cell_map = k.segments(cell, H * W)  # no points: bounds [0], every cell -> row 0
    feats = k.pillar_features(pts, cell, order, bounds, W, grid.xmin, grid.ymin, grid.resolution, 0.5 * (z0 + z1))
    return PillarIndex(feats, bounds, cell_map)


def _pillarize_numpy(pts: np.ndarray, config: ModelConfig) -> PillarIndex:
    """``pillarize`` in numpy (the path without numba, and the reference of the kernels)."""
    grid = config.grid
    H, W = grid.shape
    res = grid.resolution
    # a cheap first cut in the input's own precision, a cell wider than the grid on every
    # side (NaN and inf fail it); the exact float64 tests below decide
    with np.errstate(invalid="ignore"):
        xs, ys = pts[:, 0], pts[:, 1]
        cand = np.flatnonzero((xs > grid.xmin - res) & (xs < grid.xmax + res)
                              & (ys > grid.ymin - res) & (ys < grid.ymax + res))
    x = pts[cand, 0].astype(np.float64)
    y = pts[cand, 1].astype(np.float64)
    z = pts[cand, 2].astype(np.float64)
    col = np.floor((x - grid.xmin) / res)
    row = np.floor((y - grid.ymin) / res)
    ok = (col >= 0) & (col < W) & (row >= 0) & (row < H)
    ok &= (z >= config.z_range[0]) & (z < config.z_range[1])
    ok &= np.hypot(x, y) >= config.lidar_min_distance
    loc = np.flatnonzero(ok)  # NaN / inf x, y, z fail the tests above
    loc = loc[np.isfinite(pts[cand[loc], 3]) & np.isfinite(pts[cand[loc], 4])]
    cell = (row[loc].astype(np.int64) * W + col[loc].astype(np.int64)).astype(grid.cell_dtype)
    order = np.argsort(cell, kind="stable")
    loc = loc[order]
    sel = cand[loc]
    cell = cell[order].astype(np.int64)
    n = len(sel)
    cell_map = np.zeros(H * W, dtype=np.int64)
    if n == 0:
        return PillarIndex(np.empty((0, len(POINT_FEATURES)), np.float32), np.zeros(1, np.int64), cell_map)
    px, py, pz = x[loc], y[loc], z[loc]
    starts = np.flatnonzero(np.r_[True, cell[1:] != cell[:-1]])
    bounds = np.r_[starts, n].astype(np.int64)
    counts = np.diff(bounds)
    pillar = np.repeat(np.arange(len(starts)), counts)
    mean = np.add.reduceat(np.stack([px, py, pz], axis=1), starts, axis=0) / counts[:, None]
    # features column by column into a (15, n) block (contiguous writes), one transpose
    ft = np.empty((len(POINT_FEATURES), n), dtype=np.float32)
    for k in range(5):
        ft[k] = pts[sel, k]
    ft[5] = counts[pillar]
    for k, pk in enumerate((px, py, pz)):
        mk = mean[pillar, k]
        ft[6 + k] = pk - mk
        ft[9 + k] = mk
    ft[12] = px - (grid.xmin + (cell % W + 0.5) * res)
    ft[13] = py - (grid.ymin + (cell // W + 0.5) * res)
    ft[14] = pz - 0.5 * (config.z_range[0] + config.z_range[1])
    feats = np.ascontiguousarray(ft.T)
    cell_map[:] = len(starts)
    cell_map[cell[starts]] = np.arange(len(starts))
    return PillarIndex(feats, bounds, cell_map)


def batch_pillars(items: list[PillarIndex]) -> PillarIndex:
    """Concatenate per-sample pillars into one batch; empty cells share the zero row P_total."""
    if not items:
        raise InputError("pillar batch", "at least one frame", "an empty list")
    if len(items) == 1:  # the same arrays (bounds start at 0, empty cells already map to P)
        return items[0]
    total_p = sum(it.n_pillars for it in items)
    bnd, cmap = [np.zeros(1, np.int64)], []
    n_off = p_off = 0
    for it in items:
        bnd.append(it.bounds[1:] + n_off)
        p = it.n_pillars
        cmap.append(np.where(it.cell_map < p, it.cell_map + p_off, total_p))
        n_off += it.n_points
        p_off += p
    return PillarIndex(np.concatenate([it.features for it in items]), np.concatenate(bnd),
                       np.concatenate(cmap), batch=len(items))
