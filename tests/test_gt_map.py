"""Ground-truth vector extraction (HDMapNet conventions) on known layouts."""
import json

import numpy as np
import pytest
from test_reader_fixture import World, _map_json, write_dataset

from superfusion.datasets.map_expansion import MapExpansion, resample_line
from superfusion.datasets.nuscenes import NuScenesReader
from superfusion.datasets.rasterize import rasterize
from superfusion.runtime.errors import DatasetError
from superfusion.runtime.geometry import make_transform
from superfusion.runtime.grid import BEVGrid

DIV, PED, BND = 1, 2, 3


@pytest.mark.parametrize("n_lanes", [2, 3, 4])
def test_straight_road_with_n_lanes(tmp_path, n_lanes):
    world = write_dataset(tmp_path, n_lanes=n_lanes, samples_per_scene=2, sweeps_between=1)
    els = NuScenesReader(tmp_path).map_elements("sample_0_0")  # t = 0: ego exactly on its lane, no yaw
    for e in els:
        assert len(e.points) >= 2 and np.all(np.abs(np.diff(e.points, axis=0)).sum(1) <= 1.0 + 1e-6)
    # dividers: full-length lines at the lane offsets relative to the ego, x from 0 to 90
    div = [e for e in els if e.cls == DIV]
    want = sorted(off - world.ego_lateral for off in world.divider_offsets())
    got = sorted(float(np.mean(e.points[:, 1])) for e in div)
    assert np.allclose(got, want, atol=1e-6)
    for e in div:
        assert np.ptp(e.points[:, 1]) < 1e-6
        assert np.isclose(e.points[:, 0].min(), 0.0, atol=1e-6) and np.isclose(e.points[:, 0].max(), 90.0, atol=1e-6)
        assert len(e.points) == 91  # resampled every 1 m, both ends kept
    # boundaries: the two road edges, clipped to the patch shrunk by 0.2 m
    bnd = [e for e in els if e.cls == BND]
    edges = sorted(float(np.mean(e.points[:, 1])) for e in bnd)
    assert np.allclose(edges, [-world.half - world.ego_lateral, world.half - world.ego_lateral], atol=1e-6)
    for e in bnd:
        assert np.isclose(e.points[:, 0].min(), 0.2) and np.isclose(e.points[:, 0].max(), 89.8)
    # exterior rings are clockwise in the ego frame: the left edge runs forward, the right edge backward
    left = max(bnd, key=lambda e: e.points[0, 1])
    right = min(bnd, key=lambda e: e.points[0, 1])
    assert left.points[-1, 0] > left.points[0, 0] and right.points[-1, 0] < right.points[0, 0]
    # ped crossing: the two long edges across the road (x = 40 and 44), as two elements
    ped = [e for e in els if e.cls == PED]
    assert len(ped) == 2
    assert sorted(round(float(e.points[:, 0].mean()), 6) for e in ped) == [40.0, 44.0]
    for e in ped:
        assert np.isclose(np.ptp(e.points[:, 1]), 2 * world.half)


def test_clipping_splits_a_ring_into_separate_pieces(tmp_path):
    # a hole (an island) inside the road, cut by the patch's far edge: one piece, counter-clockwise
    world = World(n_lanes=4)
    m = _map_json(world)
    island = [world.to_global(80, -1.0), world.to_global(120, -1.0), world.to_global(120, 1.0), world.to_global(80, 1.0)]
    toks = []
    for i, xy in enumerate(island):
        m["node"].append({"token": f"isl_{i}", "x": float(xy[0]), "y": float(xy[1])})
        toks.append(f"isl_{i}")
    poly = next(p for p in m["polygon"] if p["token"] == m["road_segment"][0]["polygon_token"])
    poly["holes"] = [{"node_tokens": toks}]
    m["lane"] = []
    path = tmp_path / "map.json"
    path.write_text(json.dumps(m))
    els = MapExpansion(path).elements_in_patch(world.pose(0.0))
    bnd = [e for e in els if e.cls == BND]
    assert len(bnd) == 3  # two road edges + the part of the island ring inside the patch
    isl = [e for e in bnd if abs(e.points[:, 1].mean() + world.ego_lateral) < 1.5][0]
    assert isl.points[:, 0].min() >= 80 - 1e-6 and isl.points[:, 0].max() <= 89.8 + 1e-6
    # a U inside the patch: starts and ends on the cut edge x = 89.8
    assert np.isclose(isl.points[0, 0], 89.8) and np.isclose(isl.points[-1, 0], 89.8)


def test_patch_follows_the_ego_heading(tmp_path):
    # the ego stands 5 m right of the road and looks across it: dividers become lines of constant x
    world = World(n_lanes=4, heading=2.0)
    path = tmp_path / "map.json"
    path.write_text(json.dumps(_map_json(world)))
    xy = world.to_global(0.0, -world.half - 5.0)
    yaw = world.heading + np.pi / 2
    pose = make_transform(np.array([np.cos(yaw / 2), 0, 0, np.sin(yaw / 2)]), [xy[0], xy[1], 0.0])
    els = MapExpansion(path).elements_in_patch(pose)
    div = [e for e in els if e.cls == DIV]
    want = sorted(off + world.half + 5.0 for off in world.divider_offsets())
    assert np.allclose(sorted(float(e.points[:, 0].mean()) for e in div), want, atol=1e-6)
    for e in div:
        assert np.ptp(e.points[:, 0]) < 1e-6 and np.isclose(np.ptp(e.points[:, 1]), 30.0)


def test_direction_labels_of_a_known_line_through_rasterize():
    g = BEVGrid(0.15)
    # a line at 33 degrees: forward label round(3.3) + 1 = 4, backward 213 degrees -> 22
    a = np.radians(33.0)
    pts = resample_line(np.array([[10.0, -10.0], [10.0 + 30 * np.cos(a), -10.0 + 30 * np.sin(a)]]))
    from superfusion.runtime.types import MapElement

    gt = rasterize([MapElement(DIV, pts)], g)
    on = gt.semantic == DIV
    assert on.sum() > 100
    labels = set(np.unique(gt.direction[:, on]))
    assert labels == {4, 22}
    # a line driving backwards (-x) along y = 2
    gt2 = rasterize([MapElement(BND, resample_line(np.array([[80.0, 2.0], [20.0, 2.0]])))], g)
    assert set(np.unique(gt2.direction[:, gt2.semantic == BND])) == {19, 1}


def test_missing_map_expansion_and_bad_json(tmp_path):
    with pytest.raises(DatasetError, match="boston-seaport.json"):
        MapExpansion(tmp_path / "boston-seaport.json")
    p = tmp_path / "broken.json"
    p.write_text("{not json")
    with pytest.raises(DatasetError, match="broken.json"):
        MapExpansion(p)
    p.write_text(json.dumps({"node": [], "line": []}))
    with pytest.raises(DatasetError, match="polygon"):
        MapExpansion(p)


def test_self_intersecting_polygons_are_repaired_not_fatal(tmp_path):
    # a bow-tie lane polygon (as found in real map files) next to a valid road
    world = World(n_lanes=2)
    m = _map_json(world)
    bow = [world.to_global(10, 8), world.to_global(30, 12), world.to_global(30, 8), world.to_global(10, 12)]
    toks = []
    for i, xy in enumerate(bow):
        m["node"].append({"token": f"bow_{i}", "x": float(xy[0]), "y": float(xy[1])})
        toks.append(f"bow_{i}")
    m["polygon"].append({"token": "poly_bow", "exterior_node_tokens": toks, "holes": []})
    m["lane"].append({"token": "lane_bow", "polygon_token": "poly_bow"})
    path = tmp_path / "map.json"
    path.write_text(json.dumps(m))
    els = MapExpansion(path).elements_in_patch(world.pose(0.0))
    bnd = [e for e in els if e.cls == BND]
    assert len(bnd) >= 3  # the road's two edges plus the repaired bow-tie's outline
    assert all(np.all(np.isfinite(e.points)) for e in els)


def test_unknown_node_in_a_line_names_the_line(tmp_path):
    world = World(n_lanes=2)
    m = _map_json(world)
    m["line"][0]["node_tokens"][0] = "ghost"
    path = tmp_path / "map.json"
    path.write_text(json.dumps(m))
    with pytest.raises(DatasetError, match="line_0.*ghost"):
        MapExpansion(path).elements_in_patch(world.pose(0.0))


def test_a_crossing_side_drawn_as_two_segments_is_one_edge(tmp_path):
    world = World(n_lanes=2)
    m = _map_json(world)
    poly = next(p for p in m["polygon"] if p["token"] == m["ped_crossing"][0]["polygon_token"])
    # add a midpoint on each long side (across the road): 6 vertices, 4 long half-sides
    c, h = world.crossing_at, world.half
    for i, (s, l) in enumerate([(c, 0.0), (c + 4.0, 0.0)]):
        xy = world.to_global(s, l)
        m["node"].append({"token": f"mid_{i}", "x": float(xy[0]), "y": float(xy[1])})
    ext = poly["exterior_node_tokens"]  # corners: (c,-h), (c+4,-h), (c+4,h), (c,h)
    poly["exterior_node_tokens"] = [ext[0], ext[1], "mid_1", ext[2], ext[3], "mid_0"]
    path = tmp_path / "map.json"
    path.write_text(json.dumps(m))
    ped = [e for e in MapExpansion(path).elements_in_patch(world.pose(0.0)) if e.cls == PED]
    assert len(ped) == 2
    assert sorted(round(float(e.points[:, 0].mean()), 6) for e in ped) == [c, c + 4.0]
    assert all(np.isclose(np.ptp(e.points[:, 1]), 2 * h) for e in ped)
