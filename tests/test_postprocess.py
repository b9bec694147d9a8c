"""Vectoriser: round trip from "perfect" head outputs, determinism, output formats."""
import json

import numpy as np
import pytest

from superfusion.datasets.rasterize import rasterize
from superfusion.evaluation.ap import APAccumulator
from superfusion.evaluation.synthetic import LAYOUTS, noisy_outputs, perfect_outputs
from superfusion.postprocess.cluster import cluster_embeddings, dbscan_samples
from superfusion.postprocess.formats import (
    from_geojson,
    from_submission,
    read_json,
    to_geojson,
    to_submission,
    write_json,
)
from superfusion.postprocess.polyline import length, resample, simplify, smooth
from superfusion.postprocess.ridge import thin
from superfusion.postprocess.vectorize import vectorize
from superfusion.runtime.errors import InputError
from superfusion.runtime.geometry import make_transform, yaw_to_quat
from superfusion.runtime.grid import BEVGrid
from superfusion.runtime.types import MapElement, MapPrediction

GRID = BEVGrid(0.15)


@pytest.fixture(scope="module")
def round_trip():
    out = {}
    for name, make in LAYOUTS.items():
        gt = make()
        out[name] = (gt, vectorize(*perfect_outputs(gt, GRID), GRID, token=name))
    return out


def test_round_trip_ap_both_protocols_and_iou(round_trip):
    aps = {p: APAccumulator(p, GRID) for p in ("superfusion", "maptr")}
    inter = union = 0
    for name, (gt, pred) in round_trip.items():
        assert len(pred.elements) == len(gt), name
        for acc in aps.values():
            acc.add(pred.elements, gt)
        a, b = rasterize(gt, GRID).semantic, rasterize(pred.elements, GRID).semantic
        for c in (1, 2, 3):
            inter += np.sum((a == c) & (b == c))
            union += np.sum((a == c) | (b == c))
        # each layout on its own stays close too (pixel quantisation of curves costs a few %)
        own = sum(np.sum((a == c) & (b == c)) for c in (1, 2, 3)) / sum(np.sum((a == c) | (b == c)) for c in (1, 2, 3))
        assert own >= 0.93, (name, own)
    assert inter / union >= 0.95
    for protocol, acc in aps.items():
        res = acc.result()
        for interval, m in res["mean"].items():
            assert m >= 0.95, (protocol, interval, m)


def test_output_is_ordered_metres_with_confidence(round_trip):
    gt, pred = round_trip["straight"]
    divider = [e for e in pred.elements if e.cls == 1]
    assert len(divider) == 1
    pts = divider[0].points
    # a straight line along x from about 0.2 m to 89.8 m, ordered, at y = 0
    assert np.all(np.diff(pts[:, 0]) > 0) or np.all(np.diff(pts[:, 0]) < 0)
    assert np.allclose(pts[:, 1], 0.0, atol=0.1)
    assert min(pts[0, 0], pts[-1, 0]) < 1.0 and max(pts[0, 0], pts[-1, 0]) > 89.0
    for e in pred.elements:
        assert 0.99 <= e.confidence <= 1.0
    assert set(pred.timings_ms) >= {"ridge", "cluster", "trace", "total"}


def test_curve_is_one_ordered_line_following_the_gt(round_trip):
    gt, pred = round_trip["curve"]
    from shapely.geometry import LineString, Point

    for e in pred.elements:
        ref = min((g for g in gt if g.cls == e.cls), key=lambda g: LineString(g.points).distance(Point(e.points[0])))
        line = LineString(ref.points)
        assert max(line.distance(Point(p)) for p in e.points) < 0.2
        s = [line.project(Point(p)) for p in e.points]  # arc length along the GT: monotone
        assert np.all(np.diff(s) > 0) or np.all(np.diff(s) < 0)
        assert abs(length(e.points) - line.length) < 1.0


def test_noisy_outputs_still_vectorise_well():
    aps = APAccumulator("superfusion", GRID)
    for name in ("straight", "busy"):
        gt = LAYOUTS[name]()
        pred = vectorize(*noisy_outputs(gt, GRID, seed=5), GRID)
        aps.add(pred.elements, gt)
        for e in pred.elements:
            assert 0.0 <= e.confidence <= 1.0
    assert aps.result()["mean"]["all"] >= 0.8


def test_deterministic_same_input_same_output():
    gt = LAYOUTS["busy"]()
    heads = noisy_outputs(gt, GRID, seed=2)
    a = vectorize(*heads, GRID)
    b = vectorize(*[h.copy() for h in heads], GRID)
    assert len(a.elements) == len(b.elements)
    for x, y in zip(a.elements, b.elements):
        assert x.cls == y.cls and x.confidence == y.confidence
        assert np.array_equal(x.points, y.points)


def test_coarse_grid_and_no_direction_head():
    g = BEVGrid(0.3)
    gt = LAYOUTS["intersection"]()
    sem, emb, _ = perfect_outputs(gt, g)
    pred = vectorize(sem, emb, None, g)
    acc = APAccumulator("maptr", g)
    acc.add(pred.elements, gt)
    assert acc.result()["mean"]["all"] >= 0.95


def test_empty_frame_and_bad_shapes():
    sem = np.zeros((4, *GRID.shape), np.float32)
    sem[0] = 5.0
    pred = vectorize(sem, np.zeros((16, *GRID.shape), np.float32), np.zeros((37, *GRID.shape), np.float32), GRID, token="t")
    assert pred.elements == [] and pred.token == "t"
    with pytest.raises(InputError, match="semantic"):
        vectorize(sem[:3], np.zeros((16, *GRID.shape)), None, GRID)
    with pytest.raises(InputError, match="direction"):
        vectorize(sem, np.zeros((16, *GRID.shape)), np.zeros((36, *GRID.shape)), GRID)
    with pytest.raises(InputError, match="params"):
        vectorize(sem, np.zeros((16, *GRID.shape)), None, GRID, epsilon=2)


def test_two_instances_of_one_class_are_split_by_embedding():
    # two dividers crossing each other: one class mask, two embeddings
    gt = [MapElement(1, [[5, -10], [85, 10]]), MapElement(1, [[5, 10], [85, -10]])]
    pred = vectorize(*perfect_outputs(gt, GRID), GRID)
    assert len(pred.elements) >= 2
    acc = APAccumulator("maptr", GRID)
    acc.add(pred.elements, gt)
    assert acc.result()["divider"]["all"]["1"] == 1.0


def test_thinning_gives_one_pixel_ridge():
    img = np.zeros((20, 60), np.uint8)
    img[8:13, 5:55] = 3
    r = thin(img)
    cols = r[:, 10:50] > 0
    assert np.all(cols.sum(axis=0) == 1) and np.all(r[r > 0] == 3)
    assert np.all(np.nonzero(r[:, 10:50])[0] == 10)  # the centre row


def test_dbscan_backends_agree_and_clusters_are_numbered_in_order():
    rng = np.random.default_rng(0)
    centres = rng.normal(size=(3, 16)) * 5
    X = np.repeat(centres, 30, axis=0) + rng.normal(size=(90, 16)) * 0.1
    X = np.vstack([X, [[50.0] * 16]])  # one outlier
    a, _ = dbscan_samples(X, 1.5, 5, "numpy")
    b, _ = dbscan_samples(X, 1.5, 5, "sklearn")
    assert np.array_equal(a, b)
    assert a[0] == 0 and a[30] == 1 and a[60] == 2 and a[-1] == -1
    lab = cluster_embeddings(np.repeat(X, 10, axis=0), max_points=100, min_pixels=50)
    assert set(lab[:300]) == {0} and lab[-1] == -1


def test_polyline_helpers():
    pts = np.c_[np.linspace(0, 10, 11), np.zeros(11)]
    assert length(pts) == pytest.approx(10.0)
    assert np.allclose(smooth(pts, 5), pts)
    assert len(simplify(pts, 0.01)) == 2
    r = resample(pts, 5)
    assert np.allclose(r[:, 0], [0, 2.5, 5, 7.5, 10])


def test_submission_round_trip_and_atomic_write(tmp_path):
    pose = make_transform(yaw_to_quat(0.3), [100.0, 50.0, 0.0])
    preds = [MapPrediction("tok-a", [MapElement(1, [[1, 2], [3, 4]], 0.7), MapElement(3, [[5, 0], [6, 1], [7, 3]], 0.2)], pose),
             MapPrediction("tok-b", [])]
    sub = to_submission(preds)
    assert sub["meta"]["vector"] is True
    v = sub["results"]["tok-a"][0]
    assert v == {"pts": [[1.0, 2.0], [3.0, 4.0]], "pts_num": 2, "type": 0, "confidence_level": 0.7}
    path = write_json(tmp_path / "out" / "pred.json", sub)
    assert [p.name for p in path.parent.iterdir()] == ["pred.json"]  # no temporary file left
    back = from_submission(read_json(path))
    assert [p.token for p in back] == ["tok-a", "tok-b"]
    assert back[0].elements[1].cls == 3 and back[0].elements[1].confidence == pytest.approx(0.2)
    assert np.allclose(back[0].ego_pose, pose) and back[1].ego_pose is None
    with pytest.raises(InputError, match=r"results\['x'\]\[0\]"):
        from_submission({"results": {"x": [{"pts": [[0, 0]], "type": 7}]}})
    with pytest.raises(InputError, match="results"):
        from_submission({"meta": {}})


def test_geojson_ego_and_global():
    pose = make_transform(yaw_to_quat(np.pi / 2), [10.0, 20.0, 0.0])
    pred = MapPrediction("t", [MapElement(2, [[1, 0], [2, 0]], 0.5)], pose)
    ego = to_geojson(pred)
    f = ego["features"][0]
    assert f["geometry"]["type"] == "LineString" and f["properties"]["class"] == "ped_crossing"
    assert f["geometry"]["coordinates"] == [[1.0, 0.0], [2.0, 0.0]]
    glob = to_geojson(pred, frame="global")
    assert np.allclose(glob["features"][0]["geometry"]["coordinates"], [[10, 21], [10, 22]])
    assert from_geojson(json.loads(json.dumps(ego)))[0].cls == 2
    with pytest.raises(InputError, match="ego_pose"):
        to_geojson(MapPrediction("t", []), frame="global")


def test_gaps_are_bridged_along_the_predicted_direction():
    # one wavy divider whose head outputs vanish every 6 m (4 m dashes, 2 m gaps)
    xs = np.linspace(2, 88, 87)
    gt = [MapElement(1, np.c_[xs, 3 + 2 * np.sin(xs / 15)])]
    sem, emb, d = perfect_outputs(gt, GRID)
    x = (np.arange(GRID.W) + 0.5) * GRID.resolution
    gap = (x % 6.0) > 4.0
    sem[:, :, gap] = 0
    sem[0][:, gap] = 10
    emb[:, :, gap] = 0
    d[:, :, gap] = np.log(1e-4)
    d[0][:, gap] = 0
    pred = vectorize(sem, emb, d, GRID)
    assert len(pred.elements) == 1
    pts = pred.elements[0].points
    assert np.all(np.diff(pts[:, 0]) > 0) or np.all(np.diff(pts[:, 0]) < 0)  # ordered across the gaps
    assert length(pts) > 80.0


def test_closed_ring_comes_out_whole_and_closed():
    t = np.linspace(0, 2 * np.pi, 80)
    ring = MapElement(3, np.c_[45 + 8 * np.cos(t), 6 * np.sin(t)])
    pred = vectorize(*perfect_outputs([ring], GRID), GRID)
    assert len(pred.elements) == 1
    pts = pred.elements[0].points
    assert np.allclose(pts[0], pts[-1]) and abs(length(pts) - length(ring.points)) < 0.5
    from shapely.geometry import LineString, Point

    assert max(LineString(ring.points).distance(Point(q)) for q in pts) < 0.1


def test_parallel_lines_are_all_found():
    # four vertical ped-crossing edges interleave in raster order: a plain stride over the
    # class's pixels would sample only one of them (aliasing); every piece must be sampled
    gt = [MapElement(2, [[x, -12.0], [x, 12.0]]) for x in (10.0, 14.0, 70.0, 74.0)]
    gt += [MapElement(2, [[20.0, y], [40.0, y]]) for y in (-8.0, 8.0)]
    pred = vectorize(*perfect_outputs(gt, GRID), GRID)
    acc = APAccumulator("maptr", GRID)
    acc.add(pred.elements, gt)
    assert len(pred.elements) == len(gt)
    assert acc.result()["ped_crossing"]["all"]["0.5"] == 1.0


def test_short_line_cut_by_the_patch_edge_is_kept():
    gt = [MapElement(1, [[87.0, -5.0], [90.0, -5.2]]), MapElement(1, [[5.0, 0.0], [80.0, 0.0]])]
    pred = vectorize(*perfect_outputs(gt, GRID), GRID)
    assert len(pred.elements) == 2


@pytest.mark.parametrize("res", [0.15, 0.3, 0.5])
def test_line_ends_land_within_half_a_cell_on_every_grid(res):
    # the vectoriser's closing kernel and end extension follow the width the model's GT
    # lines were drawn with (0.75 m -> 5 px at 0.15 m, 3 px = 1.5 m at 0.5 m)
    g = BEVGrid(res)
    gt = [MapElement(1, np.array([[10.0, 2.1], [80.0, 2.1]]), 1.0, 1),
          MapElement(3, np.array([[20.0, -7.3], [60.0, -7.3]]), 1.0, 2)]
    pred = vectorize(*perfect_outputs(gt, g), g)
    assert len(pred.elements) == 2
    for e in pred.elements:
        x0, x1 = sorted([e.points[0, 0], e.points[-1, 0]])
        ref = (10.0, 80.0) if e.cls == 1 else (20.0, 60.0)
        assert abs(x0 - ref[0]) <= res / 2 + 0.1 and abs(x1 - ref[1]) <= res / 2 + 0.1, (e.cls, x0, x1)
    with pytest.raises(InputError, match="vectorize params"):
        vectorize(*perfect_outputs(gt, g), g, line_width=1.0)
