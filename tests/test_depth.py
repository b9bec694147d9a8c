"""Depth completion (IP-Basic style, no invented depth) and depth-bin targets."""
import numpy as np
import pytest

from superfusion.datasets.depth import (
    bin_centres,
    block_min,
    complete_depth,
    depth_bin_target,
    n_depth_bins,
)
from superfusion.runtime.errors import InputError


def _wall(H=256, W=704, depth=20.0, rows=slice(100, 200), cols=slice(200, 500), every=4):
    sp = np.zeros((H, W), np.float32)
    r = np.arange(H)[rows][::every]
    c = np.arange(W)[cols][::every]
    sp[np.ix_(r, c)] = depth
    return sp


def test_fills_holes_between_nearby_returns():
    sp = _wall()
    out = complete_depth(sp)
    block = out[100:197, 200:497]
    assert (block > 0).all()
    assert np.allclose(block, 20.0, atol=1e-3)


def test_keeps_the_nearest_surface_at_a_depth_edge():
    sp = _wall(depth=40.0)
    sp[100:200:4, 340:360:4] = 10.0  # a pole in front of the wall
    out = complete_depth(sp)
    assert np.allclose(out[120:180, 342:356], 10.0, atol=0.5)
    assert np.allclose(out[120:180, 220:320], 40.0, atol=0.5)
    assert out[out > 0].min() >= 10.0 - 1e-3 and out.max() <= 40.0 + 1e-3  # only observed depths


def test_does_not_fill_above_the_highest_return_nor_far_from_returns():
    sp = _wall(rows=slice(120, 200), cols=slice(100, 300))
    sp[150:200:4, 500:600:4] = 30.0  # a second patch 200 px to the right
    out = complete_depth(sp, max_gap_px=10)
    assert not out[:120].any()  # nothing above the highest return row
    assert not out[:, 320:480].any()  # the wide gap between the patches stays empty
    assert not out[:140, 500:600].any()  # nor above the second patch's own top (beyond the slack)
    assert not out[215:].any()  # nor far below the lowest returns
    # but the second patch itself is filled
    assert (out[152:196, 502:596] > 0).all()


def test_empty_input_gives_empty_output_and_bad_input_is_refused():
    assert not complete_depth(np.zeros((32, 48), np.float32)).any()
    with pytest.raises(InputError, match="sparse"):
        complete_depth(np.zeros((4, 4, 3)))
    with pytest.raises(InputError, match="sparse"):
        complete_depth(np.full((8, 8), -1.0))


def test_binning_2_to_90_m_into_88_bins_plus_invalid():
    assert n_depth_bins() == 88
    assert np.allclose(bin_centres()[[0, -1]], [2.5, 89.5])
    d = np.array([[0.0, 1.5, 2.0, 2.99, 10.5, 89.99, 90.0, 150.0]], np.float32)
    t = depth_bin_target(d, out_size=(8, 1))
    assert t.dtype == np.int64
    assert t.tolist() == [[88, 88, 0, 0, 8, 87, 88, 88]]
    assert n_depth_bins(2, 90, 0.5) == 176


def test_downsampling_takes_the_nearest_valid_depth_of_each_block():
    d = np.zeros((256, 704), np.float32)
    d[0:4, 0:4] = [[0, 30, 0, 0], [0, 0, 0, 0], [0, 0, 25.2, 0], [0, 0, 0, 0]]
    d[4:8, 0:4] = 0  # a block without depth
    d[8:12, 8:12] = 50.0
    t = depth_bin_target(d, out_size=(176, 64))
    assert t.shape == (64, 176)
    assert t[0, 0] == 23 and t[1, 0] == 88 and t[2, 2] == 48
    assert (t == 88).sum() == 64 * 176 - 2
    # uneven block sizes work too
    m = block_min(np.arange(1, 71, dtype=np.float32).reshape(7, 10), (3, 2))
    assert m.shape == (2, 3) and m[0, 0] == 1 and m[1, 2] == 37  # rows 3-6, cols 6-9
    with pytest.raises(InputError, match="out_size"):
        block_min(d, (800, 64))


# ---- depth targets built per feature cell from the LiDAR points ----------------------
from superfusion.datasets.depth import (  # noqa: E402
    depth_to_bins,
    flat_points_mask,
    lidar_depth_target,
    target_accuracy,
)
from superfusion.runtime.frustum import centre_rays  # noqa: E402
from superfusion.runtime.geometry import CAM_AXES as _CAM_AXES  # noqa: E402


def _rig(w=352, h=224, height=1.5):
    # the `long` preset's view of CAM_FRONT: fx 280, fy 680 px, the horizon at row 60
    K = np.array([[280.0, 0, (w - 1) / 2], [0, 680.0, 60.0], [0, 0, 1.0]])
    T = np.eye(4)
    T[:3, :3] = _CAM_AXES
    T[:3, 3] = [0.0, 0.0, height]
    return K, T


def _lidar_rings(elev_deg, wall_x=None, grade=0.0, az=np.radians(np.arange(-40, 40, 0.2))):
    """Points (N, 3) of a LiDAR 1.84 m up on ground z = grade * x (and a wall at x = wall_x)."""
    pts = []
    for e in np.radians(elev_deg):
        d = np.stack([np.cos(e) * np.cos(az), np.cos(e) * np.sin(az), np.full_like(az, np.sin(e))], 1)
        # ground: 1.84 + t dz = grade * t dx
        with np.errstate(divide="ignore"):
            t = 1.84 / (grade * d[:, 0] - d[:, 2])
        t = np.where(t > 0, t, np.inf)
        if wall_x is not None:
            tw = wall_x / d[:, 0]
            t = np.minimum(t, np.where(tw > 0, tw, np.inf))
        ok = np.isfinite(t) & (t < 100)
        pts.append(np.array([0, 0, 1.84]) + t[ok, None] * d[ok])
    return np.concatenate(pts)


def _truth(K, T, size, stride, grade=0.0, wall_x=None):
    """True optical-axis depth at the cell centres of the scene of ``_lidar_rings``."""
    r = centre_rays(K, size, stride) @ T[:3, :3].T  # ego direction per unit depth
    with np.errstate(divide="ignore", invalid="ignore"):
        lam = T[2, 3] / (grade * r[..., 0] - r[..., 2])
    lam = np.where(lam > 0, lam, np.inf)
    if wall_x is not None:
        lw = wall_x / r[..., 0]
        lam = np.minimum(lam, np.where(lw > 0, lw, np.inf))
    return np.where(np.isfinite(lam), lam, 0.0)


@pytest.mark.parametrize("grade", [0.0, 0.015])  # flat, and uphill (1.5 %: the LiDAR still reaches ~60 m)
def test_ground_between_rings_is_interpolated_exactly_at_range(grade):
    K, T = _rig()
    elev = [-8, -6, -5.33, -4, -3.3, -2.67, -2.0, -1.33, -1.0]  # rings (and sweeps) down to ~80 m
    pts = _lidar_rings(elev, grade=grade)
    tgt, depth = lidar_depth_target(pts, K, T, (352, 224), 8, return_depth=True)
    truth = _truth(K, T, (352, 224), 8, grade)
    acc = target_accuracy(tgt, truth)
    assert acc["30-60"]["supervised"] > 0.5 and acc["30-60"]["within_1_bin"] > 0.95
    assert abs(acc["30-60"]["median_error_m"]) < 0.5 and abs(acc["0-30"]["median_error_m"]) < 0.5
    ok = np.isfinite(depth) & (truth > 0)
    assert np.abs(depth[ok] - truth[ok]).max() <= 0.6  # within half a bin (+ rounding) everywhere


def test_unsupervised_cells_are_ignored_not_invalid():
    K, T = _rig()
    pts = _lidar_rings([-10.67, -8, -6])  # ground returns only up to ~17 m
    tgt = lidar_depth_target(pts, K, T, (352, 224), 8)
    truth = _truth(K, T, (352, 224), 8)
    far = truth > 30  # seen by the camera, never reached by this LiDAR
    assert far.any() and (tgt[far] == -1).all()
    assert (tgt[truth == 0] == -1).all()  # above the horizon: no supervision either
    assert (tgt >= -1).all() and (tgt <= 88).all()
    assert (tgt == 88).sum() == 0
    empty = lidar_depth_target(np.zeros((0, 5)), K, T, (352, 224), 8)
    assert empty.shape == (28, 44) and (empty == -1).all()
    with pytest.raises(InputError, match="points_ego"):
        lidar_depth_target(np.zeros((5, 2)), K, T, (352, 224), 8)


def test_a_wall_is_supervised_at_its_own_depth_and_not_interpolated_through():
    K, T = _rig()
    pts = _lidar_rings([-10.67, -8, -6, -4, -2.67, -1.33, 0, 1.33, 2.67], wall_x=45.0)
    assert not flat_points_mask(pts[np.abs(pts[:, 0] - 45.0) < 0.01]).any()  # wall points are not ground
    tgt, depth = lidar_depth_target(pts, K, T, (352, 224), 8, return_depth=True)
    truth = _truth(K, T, (352, 224), 8, wall_x=45.0)
    acc = target_accuracy(tgt, truth)
    assert acc["30-60"]["within_1_bin"] > 0.9 and acc["30-60"]["supervised"] > 0.3
    assert np.nanmax(depth) < 47.0  # nothing behind the wall


def test_depth_to_bins_and_accuracy_bookkeeping():
    t = depth_to_bins(np.array([1.0, 2.0, 45.3, 89.99, 95.0, np.nan]), ignore=np.array([0, 0, 0, 0, 0, 1], bool))
    assert t.tolist() == [88, 0, 43, 87, 88, -1]
    acc = target_accuracy(np.array([43, 44, -1, 88]), np.array([45.2, 45.2, 45.2, 45.2]))
    r = acc["30-60"]
    assert r["cells"] == 4 and r["supervised"] == 0.75 and r["n_supervised"] == 3
    assert abs(r["within_1_bin"] - 2 / 3) < 1e-9 and abs(r["invalid"] - 1 / 3) < 1e-9
