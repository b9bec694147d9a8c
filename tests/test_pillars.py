"""Pillarisation: the fast path equals the plain formulation bit for bit."""
import numpy as np
import pytest

from superfusion.runtime.config import POINT_FEATURES, preset
from superfusion.runtime.pillars import pillarize


def reference_pillarize(points, config):
    """The definition, written plainly: every point to float64, filter, stable sort by
    cell, features as one float64 concatenation cast to float32."""
    pts = np.asarray(points).astype(np.float64)
    grid = config.grid
    H, W = grid.shape
    ok = np.isfinite(pts).all(axis=1)
    ok &= (pts[:, 2] >= config.z_range[0]) & (pts[:, 2] < config.z_range[1])
    ok &= np.hypot(pts[:, 0], pts[:, 1]) >= config.lidar_min_distance
    with np.errstate(invalid="ignore"):
        col = np.floor((pts[:, 0] - grid.xmin) / grid.resolution)
        row = np.floor((pts[:, 1] - grid.ymin) / grid.resolution)
    ok &= (col >= 0) & (col < W) & (row >= 0) & (row < H)
    pts, row, col = pts[ok], row[ok].astype(np.int64), col[ok].astype(np.int64)
    cell = row * W + col
    order = np.argsort(cell, kind="stable")
    pts, cell, row, col = pts[order], cell[order], row[order], col[order]
    n = len(pts)
    if n == 0:
        return np.zeros((0, len(POINT_FEATURES)), np.float32), np.zeros(1, np.int64), np.zeros(H * W, np.int64)
    starts = np.flatnonzero(np.r_[True, cell[1:] != cell[:-1]])
    bounds = np.r_[starts, n].astype(np.int64)
    counts = np.diff(bounds)
    pillar = np.repeat(np.arange(len(starts)), counts)
    mean = np.add.reduceat(pts[:, :3], starts, axis=0) / counts[:, None]
    centre = np.stack([grid.xmin + (col + 0.5) * grid.resolution, grid.ymin + (row + 0.5) * grid.resolution,
                       np.full(n, 0.5 * (config.z_range[0] + config.z_range[1]))], axis=1)
    feats = np.concatenate([pts[:, :5], counts[pillar, None].astype(np.float64), pts[:, :3] - mean[pillar],
                            mean[pillar], pts[:, :3] - centre], axis=1).astype(np.float32)
    cell_map = np.full(H * W, len(starts), np.int64)
    cell_map[cell[starts]] = np.arange(len(starts))
    return feats, bounds, cell_map


def _clouds():
    rng = np.random.default_rng(3)
    dense = np.c_[rng.uniform(-20, 120, (40_000, 2)), rng.uniform(-12, 12, (40_000, 1)),
                  rng.uniform(0, 255, (40_000, 1)).round(), rng.choice([0.0, -0.05, -0.1], (40_000, 1))]
    dense = dense.astype(np.float32)
    bad = dense[:2000].copy()
    bad[::7, 0] = np.nan
    bad[1::7, 1] = np.inf
    bad[2::7, 2] = -np.inf
    bad[3::7, 3] = np.nan
    bad[4::7, 4] = np.inf
    bad[5::7, 0] = 1e30  # far outside the grid, beyond int64 cells
    edges = np.array([[0.0, -15.0, 0, 1, 0], [89.999, 14.999, 0, 1, 0], [90.0, 0, 0, 1, 0], [5, 15.0, 0, 1, 0],
                      [5, 0, -10.0, 1, 0], [5, 0, 10.0, 1, 0], [2.2, 0, 0, 1, 0], [2.19, 0, 0, 1, 0]], np.float32)
    same_cell = np.tile(np.array([[10.2, 0.1, 0.5, 3, 0]], np.float32), (50, 1))
    return {"dense": dense, "bad values": bad, "edges": edges, "one cell": same_cell,
            "float64": dense[:5000].astype(np.float64) + 1e-9, "empty": np.zeros((0, 5), np.float32)}


@pytest.mark.parametrize("name", list(_clouds()))
@pytest.mark.parametrize("preset_name", ["long", "paper"])
def test_pillarize_equals_the_plain_formulation_bit_for_bit(name, preset_name, index_path):
    config = preset(preset_name)
    pts = _clouds()[name]
    got = pillarize(pts, config)
    feats, bounds, cell_map = reference_pillarize(pts, config)
    assert got.features.dtype == np.float32 and got.features.tobytes() == feats.tobytes()
    assert np.array_equal(got.bounds, bounds) and got.bounds.dtype == np.int64
    assert np.array_equal(got.cell_map, cell_map) and got.cell_map.dtype == np.int64
