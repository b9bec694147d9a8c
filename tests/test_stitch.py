"""Scene stitching: noisy, overlapping frames of one drive -> one map in global metres."""
import numpy as np
import pytest

from superfusion.evaluation.stitched import agreement_table, map_agreement
from superfusion.postprocess.stitch import footprint, stitch
from superfusion.runtime.errors import InputError
from superfusion.runtime.grid import BEVGrid
from superfusion.runtime.types import MapElement, MapPrediction

GRID = BEVGrid(0.5)  # the small preset's grid: 90 m x 30 m
HEADING = np.radians(30.0)
U = np.array([np.cos(HEADING), np.sin(HEADING)])  # along the road
N = np.array([-U[1], U[0]])  # to the left
START = np.array([1000.0, -2000.0])


def _pose(s: float) -> np.ndarray:
    T = np.eye(4)
    T[:2, :2] = [[U[0], N[0]], [U[1], N[1]]]
    T[:2, 3] = START + s * U
    return T


def _global_map() -> list[MapElement]:
    """A 300 m straight two-lane road: boundaries at +-5 m, a divider in the middle, and
    a ped crossing (two 10 m edges across the road) at 150 m."""
    s = np.linspace(-20, 300, 641)[:, None]
    line = lambda off: START + s * U + off * N
    els = [MapElement(3, line(5.0)), MapElement(3, line(-5.0)), MapElement(1, line(0.0))]
    t = np.linspace(-5, 5, 21)[:, None]
    for a in (150.0, 153.0):
        els.append(MapElement(2, START + a * U + t * N))
    return els


def _frame(token: str, s: float, gt: list[MapElement], rng, jitter=0.15, fake=True) -> MapPrediction:
    """What a decent model would return: the GT inside the patch, each line moved
    sideways a little, ends cut short, plus one hallucinated divider piece."""
    T = _pose(s)
    els = []
    for e in gt:
        xy = (e.points - T[:2, 3]) @ T[:2, :2]  # global -> ego
        inside = (xy[:, 0] >= 0) & (xy[:, 0] < 90) & (xy[:, 1] >= -15) & (xy[:, 1] < 15)
        xy = xy[inside]
        if len(xy) < 4:
            continue
        xy = xy[1:-1] + np.array([0.0, rng.normal(0, jitter)])
        els.append(MapElement(e.cls, xy, 0.9))
    if fake:
        x0, y0 = rng.uniform(10, 80), rng.uniform(-12, 12)
        els.append(MapElement(1, [[x0, y0], [x0 + 4, y0 + rng.uniform(-1, 1)]], 0.5))
    return MapPrediction(token, els, T)


def _drive(rng, n=24, step=8.0, **kw):
    gt = _global_map()
    return gt, [_frame(f"tok{i:02d}", i * step, gt, rng, **kw) for i in range(n)]


def test_noisy_overlapping_frames_merge_into_one_line_per_element():
    rng = np.random.default_rng(0)
    gt, preds = _drive(rng)
    m = stitch(preds, GRID)
    res = map_agreement(m, gt)
    print(agreement_table(res))
    by_cls = {c: [e for e in m.elements if e.cls == c] for c in (1, 2, 3)}
    # one polyline per physical line, the hallucinated pieces voted out
    assert len(by_cls[3]) == 2 and len(by_cls[1]) == 1 and len(by_cls[2]) == 2
    for c in ("divider", "boundary", "ped_crossing"):
        assert res[c]["precision"] >= 0.97 and res[c]["recall"] >= 0.9, (c, res[c])
        assert res[c]["mean_error_m"] < 0.3
    # the merged divider spans the drive (0 to 23 x 8 + 90 = 274 m; the first and last
    # 8 m are seen by one frame only, below min_votes)
    div = by_cls[1][0].points
    along = (div - START) @ U
    assert along.min() < 12 and along.max() > 260
    assert all(0.0 < e.confidence <= 1.0 for e in m.elements)


def test_the_order_of_the_frames_does_not_matter():
    rng = np.random.default_rng(1)
    _, preds = _drive(rng, n=10)
    a = stitch(preds, GRID)
    b = stitch(preds[::-1], GRID)
    assert len(a.elements) == len(b.elements)
    for x, y in zip(a.elements, b.elements):
        assert x.cls == y.cls and np.array_equal(x.points, y.points)
    assert np.array_equal(a.votes, b.votes) and np.array_equal(a.observed, b.observed)


def test_a_line_seen_by_one_frame_only_is_not_in_the_map_unless_allowed():
    rng = np.random.default_rng(2)
    gt, preds = _drive(rng, n=6, fake=False)
    T = preds[3].ego_pose
    preds[3].elements.append(MapElement(1, [[20.0, 12.0], [60.0, 12.0]], 0.9))  # one frame's error
    far = lambda m: [e for e in m.elements if e.cls == 1 and np.abs((e.points - T[:2, 3]) @ N).min() > 10]
    assert not far(stitch(preds, GRID))
    assert far(stitch(preds, GRID, min_votes=1, min_share=0.1))


def test_geojson_holds_the_map_and_the_ego_path_in_frame_order():
    rng = np.random.default_rng(3)
    _, preds = _drive(rng, n=5)
    gj = stitch(preds, GRID).to_geojson("scene-x")
    lines = [f for f in gj["features"] if "class" in f["properties"]]
    path = [f for f in gj["features"] if f["properties"].get("kind") == "ego_path"]
    poses = [f for f in gj["features"] if f["properties"].get("kind") == "ego_pose"]
    assert lines and len(path) == 1 and len(poses) == 5
    assert path[0]["properties"]["sample_tokens"] == [p.token for p in preds]
    xy = np.array(path[0]["geometry"]["coordinates"])
    assert np.allclose(xy[0], START) and np.allclose(xy[-1], START + 32 * U)
    assert poses[0]["properties"]["yaw_deg"] == pytest.approx(30.0)
    # map coordinates are global metres: near the drive, not near the origin
    pts = np.concatenate([np.array(f["geometry"]["coordinates"]) for f in lines])
    assert np.abs((pts - START) @ N).max() < 16


def test_footprint_is_the_patch_moved_by_the_pose():
    fp = footprint(_pose(0.0), GRID)
    assert np.allclose(fp[0], START - 15 * N) and np.allclose(fp[2], START + 90 * U + 15 * N)


def test_bad_inputs_name_the_field():
    rng = np.random.default_rng(4)
    _, preds = _drive(rng, n=3)
    with pytest.raises(InputError, match="preds"):
        stitch([], GRID)
    with pytest.raises(InputError, match="ego_pose"):
        stitch([MapPrediction("t", [], None)], GRID)
    with pytest.raises(InputError, match="resolution"):
        stitch(preds, GRID, resolution=0.01, max_cells=100_000)
    with pytest.raises(InputError, match="min_share"):
        stitch(preds, GRID, min_share=0.0)
    with pytest.raises(InputError, match="vectorize params"):
        stitch(preds, GRID, bogus=1)


def test_stitching_the_gt_of_a_simulated_drive_gives_back_its_global_map(sim_small):
    """Real poses and map records through the nuScenes reader: the per-frame GT maps of a
    drive, stitched, agree with the map expansion's global map of the area."""
    from superfusion.datasets.nuscenes import LIDAR, NuScenesReader

    reader = NuScenesReader(sim_small)
    toks = reader.sample_tokens()
    preds = [MapPrediction(t, reader.map_elements(t), reader.ego_pose(reader.key_sample_data(t, LIDAR)))
             for t in toks]
    m = stitch(preds, GRID)
    o, g = m.origin, m.grid
    gt = reader.map_expansion(reader.location(toks[0])).elements_in_patch(
        np.eye(4), (o[0], o[0] + g.xmax, o[1], o[1] + g.ymax))
    res = map_agreement(m, gt)
    print(agreement_table(res))
    assert res["mean"]["precision"] >= 0.95 and res["mean"]["recall"] >= 0.85, res["mean"]
    for c in ("divider", "boundary"):
        assert res[c]["f1"] >= 0.9 and res[c]["mean_error_m"] < 0.3, (c, res[c])
