"""The tiled drive map (postprocess.drive_map): frame by frame == all at once == stitch(),
whatever the order; a frame touches only the tiles under it; the tiled vectors agree with
one vectorisation of the whole raster; seams and rings are joined."""
import numpy as np
import pytest
from scipy.spatial import cKDTree  # pyright: ignore[reportAttributeAccessIssue]
from test_stitch import GRID, N, _drive, _frame, _global_map, _pose

from superfusion.postprocess.drive_map import DriveMap, clip_polyline
from superfusion.postprocess.polyline import length, resample
from superfusion.postprocess.stitch import stitch
from superfusion.postprocess.vectorize import vectorize
from superfusion.runtime.errors import TooLargeError
from superfusion.runtime.types import LINE_CLASSES, MapElement


def _same(a, b):
    assert len(a) == len(b)
    for x, y in zip(a, b):
        assert x.cls == y.cls and np.array_equal(x.points, y.points) and x.confidence == y.confidence


def _ring_world():
    """The straight road of test_stitch plus a round island (a boundary ring, 4 m radius)
    beside it at 100 m: a ring that crosses tile seams on small tiles."""
    gt = _global_map()
    a = np.linspace(0, 2 * np.pi, 73)[:, None]
    c = _pose(100.0)[:2, 3] + 9.0 * N
    gt.append(MapElement(3, c + 4.0 * np.hstack([np.cos(a), np.sin(a)])))
    return gt


@pytest.mark.parametrize("tile", [None, 64])
def test_frames_added_one_by_one_give_the_map_of_stitch_on_all_of_them(tile):
    rng = np.random.default_rng(0)
    gt = _ring_world()
    preds = [_frame(f"tok{i:02d}", i * 8.0, gt, rng) for i in range(16)]
    m = DriveMap(GRID, tile=tile)
    for p in preds:
        assert m.add(p)
        m.refresh()
    ref = stitch(preds, GRID)  # (the default tile)
    full = DriveMap(GRID, tile=tile)
    for p in preds[::-1]:
        full.add(p)
    full.refresh()
    _same(m.elements(), full.elements())  # exactly: frame by frame == all at once, any order
    if tile is None:
        _same(m.elements(), ref.elements)
    o, g, obs, votes = m.raster()
    assert np.array_equal(o, ref.origin) and g == ref.grid
    assert np.array_equal(obs, ref.observed) and np.array_equal(votes, ref.votes)
    # two road edges and the island's, one divider, two crossing edges
    assert [sum(e.cls == c for e in m.elements()) for c in LINE_CLASSES] == [1, 2, 3]


def test_a_token_is_applied_once_and_a_frame_touches_only_the_tiles_under_it():
    rng = np.random.default_rng(1)
    _, preds = _drive(rng, n=8)
    m = DriveMap(GRID, tile=64)
    for p in preds[:4]:
        m.add(p)
    m.refresh()
    before = m.elements()
    v, tiles = m.version, {k: (o.copy(), vt.copy()) for k, (o, vt) in m.tiles.items()}
    assert not m.add(preds[2]) and m.version == v  # the same token again: nothing changes
    m.take_changes()
    assert m.add(preds[4])
    changed, _ = m.take_changes()
    fr = m.rasterize(preds[4])
    under = set(m._keys_over(fr.r0, fr.c0, fr.r0 + fr.observed.shape[0], fr.c0 + fr.observed.shape[1]))
    assert changed and changed <= under and m.known - changed
    for k, (o, vt) in tiles.items():  # tiles away from the frame keep their counts
        if k not in changed:
            assert np.array_equal(m.tiles[k][0], o) and np.array_equal(m.tiles[k][1], vt)
    traced = m.refresh()  # only tiles whose window meets the frame are looked at again
    mg = m.margin
    near = m._keys_over(fr.r0 - mg, fr.c0 - mg, fr.r0 + fr.observed.shape[0] + mg, fr.c0 + fr.observed.shape[1] + mg)
    assert traced and set(traced) <= set(near)
    assert len(m.elements()) >= len(before)


def _whole_raster_elements(m: DriveMap):
    """One vectorisation of the whole raster, class by class (the stitcher before tiles)."""
    origin, g, obs, votes = m.raster(margin_cells=20)
    _, masks = m.decided(obs, votes)
    out = []
    for c in LINE_CLASSES:
        logits = np.zeros((4, *obs.shape), np.float32)
        logits[0], logits[c] = 0.5, masks[c - 1]
        out += [(c, e.points + origin) for e in vectorize(logits, np.zeros((1, *obs.shape), np.float32), None, g).elements]
    return out


@pytest.mark.parametrize("tile", [None, 64])
def test_the_tiled_map_agrees_with_one_vectorisation_of_the_whole_raster(tile):
    """Same number of elements per class; every point of either within 0.25 m of the other's
    lines (measured: at most 0.14 m on these drives, tiles of 16 m to 64 m)."""
    rng = np.random.default_rng(2)
    gt = _ring_world()
    preds = [_frame(f"tok{i:02d}", i * 8.0, gt, rng) for i in range(20)]
    m = DriveMap(GRID, tile=tile)
    for p in preds:
        m.add(p)
    m.refresh()
    tiled = [(e.cls, e.points) for e in m.elements()]
    whole = _whole_raster_elements(m)

    def samples(els, c):
        return np.concatenate([resample(p, max(2, int(length(p) / 0.2) + 1)) for k, p in els if k == c])

    for c in LINE_CLASSES:
        assert sum(k == c for k, _ in tiled) == sum(k == c for k, _ in whole), c
        a, b = samples(tiled, c), samples(whole, c)
        assert cKDTree(b).query(a)[0].max() < 0.25 and cKDTree(a).query(b)[0].max() < 0.25, c


def test_clip_polyline_cuts_on_the_seams_and_keeps_a_cut_ring_whole():
    box = (0.0, 10.0, 0.0, 10.0)
    seams = (("v", 0), ("v", 1), ("h", 0), ("h", 1))
    parts = clip_polyline(np.array([[-5.0, 5.0], [5.0, 5.0], [5.0, 15.0]]), box, seams)
    assert len(parts) == 1 and parts[0][1] == (("v", 0), ("h", 1))
    assert np.allclose(parts[0][0], [[0, 5], [5, 5], [5, 10]])
    parts = clip_polyline(np.array([[2.0, 2.0], [12.0, 2.0], [12.0, 8.0], [2.0, 8.0]]), box, seams)
    assert [p[1] for p in parts] == [(None, ("v", 1)), (("v", 1), None)]
    ring = np.array([[8.0, 5.0], [12.0, 5.0], [12.0, 7.0], [8.0, 7.0], [8.0, 5.0]])
    parts = clip_polyline(ring, box, seams)  # its start inside: the two parts around it are one
    assert len(parts) == 1 and parts[0][1] == (("v", 1), ("v", 1))
    assert clip_polyline(np.array([[20.0, 20.0], [30.0, 30.0]]), box, seams) == []


def test_limits_on_tiles():
    rng = np.random.default_rng(3)
    _, preds = _drive(rng, n=6)
    m = DriveMap(GRID, tile=64, max_tiles=12)
    with pytest.raises(TooLargeError, match="tiles"):
        for p in preds:
            m.add(p)
    assert len(m.known) <= 12
