"""Depth completion (IP-Basic style, no invented depth) and depth-bin targets."""
import numpy as np
import pytest

from superfusion.datasets.depth import (
    bin_centres, block_min, complete_depth, depth_bin_target, n_depth_bins,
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
