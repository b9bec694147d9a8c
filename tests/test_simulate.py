"""``superfusion simulate``: the nuScenes-format dataset it writes is complete, consistent,
deterministic, and its sensors agree with each other and with the map."""
from __future__ import annotations

import json
from pathlib import Path

import cv2
import numpy as np
import pytest

from superfusion.runtime.errors import InputError
from superfusion.runtime.geometry import invert_transform, make_transform, transform_points

VERSION = "v1.0-mini"
TABLES = ("category", "attribute", "visibility", "instance", "sensor", "calibrated_sensor", "ego_pose", "log",
          "scene", "sample", "sample_data", "sample_annotation", "map")


@pytest.fixture(scope="module")
def sim(tmp_path_factory):
    from superfusion.datasets.sim.simulate import simulate

    root = tmp_path_factory.mktemp("sim")
    # physics 10: physics 11's geometry and draws exactly (tests/test_simulate_physics.py), with
    # paint still told from the road by the LiDAR intensity alone, as the frames-right test
    # below needs (11's road texture makes some pavement patches as bright as worn paint)
    summary = simulate(root, VERSION, n_scenes=2, n_samples=3, seed=3, sweeps_per_sample=3, progress=False,
                       physics=10)
    tables = {t: json.loads((root / VERSION / f"{t}.json").read_text()) for t in TABLES}
    truth = json.loads((root / "sim" / VERSION / "truth.json").read_text())
    return root, summary, tables, truth


def _index(records):
    return {r["token"]: r for r in records}


def test_all_tables_and_references_resolve(sim):
    root, summary, t, _ = sim
    idx = {name: _index(t[name]) for name in TABLES}
    refs = {"sensor_token": "sensor", "calibrated_sensor_token": "calibrated_sensor", "ego_pose_token": "ego_pose",
            "sample_token": "sample", "scene_token": "scene", "log_token": "log",
            "first_sample_token": "sample", "last_sample_token": "sample", "instance_token": "instance",
            "category_token": "category", "visibility_token": "visibility"}
    for name in TABLES:
        for rec in t[name]:
            for key, target in refs.items():
                if key in rec:
                    assert rec[key] in idx[target], f"{name}.{key} {rec[key]} does not resolve"
    assert t["map"], "the map table may not be empty"
    mapped = {lt for m in t["map"] for lt in m["log_tokens"]}
    assert {lg["token"] for lg in t["log"]} <= mapped
    for m in t["map"]:
        assert (root / m["filename"]).is_file()
    assert summary["samples"] == len(t["sample"]) == 6


def test_chains_timestamps_and_files(sim):
    root, _, t, _ = sim
    sd = _index(t["sample_data"])
    samples = _index(t["sample"])
    sensors = {s["token"]: s["channel"] for s in t["sensor"]}
    cs = _index(t["calibrated_sensor"])
    for scene in t["scene"]:
        tok, n, prev, ts = scene["first_sample_token"], 0, "", -1
        while tok:
            s = samples[tok]
            assert s["prev"] == prev and s["scene_token"] == scene["token"] and s["timestamp"] > ts
            prev, ts, tok, n = tok, s["timestamp"], s["next"], n + 1
        assert n == scene["nbr_samples"] == 3 and prev == scene["last_sample_token"]
    key_lidar = {}
    for r in t["sample_data"]:
        assert (root / r["filename"]).is_file(), r["filename"]
        ch = sensors[cs[r["calibrated_sensor_token"]]["sensor_token"]]
        assert r["filename"].startswith(("samples/" if r["is_key_frame"] else "sweeps/") + ch + "/")
        assert r["ego_pose_token"] == r["token"]
        if r["next"]:
            assert sd[r["next"]]["prev"] == r["token"] and sd[r["next"]]["timestamp"] > r["timestamp"]
        if ch == "LIDAR_TOP" and r["is_key_frame"]:
            key_lidar[r["sample_token"]] = r
    for s in t["sample"]:
        assert key_lidar[s["token"]]["timestamp"] == s["timestamp"]
    # 3 sweeps per sample: 20 Hz is 50 ms apart at 10 sweeps; here 3 sweeps span 0.5 s
    lid = [r for r in t["sample_data"] if r["fileformat"] == "pcd"]
    assert len(lid) == 2 * 3 * 3


def test_points_and_images(sim):
    root, summary, t, _ = sim
    for r in t["sample_data"]:
        if r["fileformat"] == "pcd":
            pts = np.fromfile(root / r["filename"], dtype=np.float32)
            assert pts.size % 5 == 0
            pts = pts.reshape(-1, 5)
            assert 15000 < len(pts) < 40000
            assert np.isfinite(pts).all()
            assert pts[:, 4].min() >= 0 and pts[:, 4].max() <= 31 and np.all(pts[:, 4] == np.round(pts[:, 4]))
            assert np.linalg.norm(pts[:, :3], axis=1).max() <= 100.5
        else:
            img = cv2.imread(str(root / r["filename"]))
            assert img.shape == (900, 1600, 3) == (r["height"], r["width"], 3)
            assert img.std() > 10  # not a blank picture
    assert 0.0 < summary["ground_share_beyond_30m"] < 0.2


def test_calibration_error_is_applied_within_bounds(sim):
    from superfusion.datasets.sim.physics import PHYSICS_MODELS

    _, _, _, truth = sim
    for sc in truth["scenes"].values():
        for ch in sc["true_sensor_to_ego"]:
            T = np.array(sc["true_sensor_to_ego"][ch])
            C = np.array(sc["written_sensor_to_ego"][ch])
            R = T[:3, :3].T @ C[:3, :3]
            ang = np.rad2deg(np.arccos(np.clip((np.trace(R) - 1) / 2, -1, 1)))
            dt = np.linalg.norm(T[:3, 3] - C[:3, 3])
            # physics 7 writes the LiDAR's extrinsic with a fifth of the cameras' error
            k = PHYSICS_MODELS[truth["physics"]].lidar_calib_scale if ch == "LIDAR_TOP" else 1.0
            assert 0.25 * k - 1e-6 <= ang <= 0.5 * k + 1e-6, (ch, ang)
            assert 0.025 * k - 1e-9 <= dt <= 0.05 * k + 1e-9, (ch, dt)


def test_written_calibration_matches_tables(sim):
    from superfusion.runtime.geometry import quat_to_rot

    _, _, t, truth = sim
    sensors = {s["token"]: s["channel"] for s in t["sensor"]}
    written = [np.array(sc["written_sensor_to_ego"][ch]) for sc in truth["scenes"].values()
               for ch in sc["written_sensor_to_ego"]]
    for rec in t["calibrated_sensor"]:
        T = make_transform(quat_to_rot(rec["rotation"]), rec["translation"])
        assert any(np.allclose(T, W, atol=1e-6) for W in written)
        if sensors[rec["sensor_token"]].startswith("CAM"):
            K = np.array(rec["camera_intrinsic"])
            assert abs(K[0, 0] - 1266.4) < 1 and abs(K[0, 2] - 816.3) < 1 and abs(K[1, 2] - 491.5) < 1


def _pose(rec):
    from superfusion.runtime.geometry import quat_to_rot

    return make_transform(quat_to_rot(rec["rotation"]), rec["translation"])


def test_lidar_ground_projects_onto_the_road_in_the_camera(sim):
    """Frames right: LiDAR ground points through the TRUE rig land in the lower half of the
    image, and bright (painted) ground returns land on brighter pixels than asphalt ones and
    than the pixels 0.5 m beside them."""
    root, _, t, truth = sim
    ep = _index(t["ego_pose"])
    scenes = {s["token"]: s["name"] for s in t["scene"]}
    samples = _index(t["sample"])
    by_sample = {}
    for r in t["sample_data"]:
        if r["is_key_frame"]:
            by_sample.setdefault(r["sample_token"], {})[r["fileformat"]] = r
    bright, beside, dark = [], [], []
    for s_tok, d in by_sample.items():
        sc = truth["scenes"][scenes[samples[s_tok]["scene_token"]]]
        L = np.array(sc["true_sensor_to_ego"]["LIDAR_TOP"])
        C = np.array(sc["true_sensor_to_ego"]["CAM_FRONT"])
        K = np.array(sc["intrinsics"]["CAM_FRONT"])
        pts = np.fromfile(root / d["pcd"]["filename"], dtype=np.float32).reshape(-1, 5).astype(np.float64)
        ego = transform_points(L, pts[:, :3])
        g = (np.abs(ego[:, 2]) < 0.4) & (ego[:, 0] > 9) & (ego[:, 0] < 40) & (np.abs(ego[:, 1]) < 4)  # terrain: not a plane
        assert g.sum() > 500
        T_lidar_pose = _pose(ep[d["pcd"]["ego_pose_token"]])
        glob = transform_points(T_lidar_pose, ego[g])
        T_cam = invert_transform(_pose(ep[d["jpg"]["ego_pose_token"]]) @ C)
        pc = transform_points(T_cam, glob)
        uv = pc @ K.T
        uv = uv[:, :2] / uv[:, 2:3]
        inside = (uv[:, 0] >= 0) & (uv[:, 0] < 1600) & (uv[:, 1] >= 0) & (uv[:, 1] < 900)
        assert (pc[:, 2] > 0).all() and inside.mean() > 0.95
        assert (uv[inside, 1] > 450).mean() > 0.99  # the road is in the lower half
        img = cv2.cvtColor(cv2.imread(str(root / d["jpg"]["filename"])), cv2.COLOR_BGR2GRAY).astype(float)
        u, v = uv[inside].astype(int).T
        inten = pts[g][inside, 3]
        paint = (inten > 40) & (inten < 115)  # above 115: retro-reflectors (plates, lamps), not paint
        b, d_ = img[v[paint], u[paint]], img[v[inten < 10], u[inten < 10]]
        if len(b) >= 5:  # paint is brighter than asphalt in both sensors, relative to each frame's light
            bright += list(b / np.median(d_))
            # control: the same paint returns 0.5 m to the side, off the lines (thin, 0.1-0.2 m)
            side = transform_points(T_cam, transform_points(T_lidar_pose, ego[g][inside][paint] + [0.0, 0.5, 0.0])) @ K.T
            su, sv = np.clip(side[:, :2] / side[:, 2:3], 0, [1599, 899]).astype(int).T
            beside += list(img[sv, su] / np.median(d_))
        dark += list(d_)
    # over the drive (worn paint and sidewalk returns blur single frames under physics 2)
    # (physics 8: 1.08 on the lines, 0.97 beside them; 8 % brighter than the asphalt median is
    # worn paint under a blurring lens, so the control beside the lines is what tells frames right)
    assert len(bright) > 20 and len(dark) > 200 and np.median(bright) > 1.05
    assert np.median(bright) > np.median(beside) + 0.05


def test_map_expansion_is_complete_and_consistent(sim):
    from shapely.geometry import Polygon

    root, _, t, _ = sim
    locations = {lg["location"] for lg in t["log"]}
    for loc in locations:
        js = json.loads((root / "maps" / "expansion" / f"{loc}.json").read_text())
        assert js["version"] >= "1.3" and min(js["canvas_edge"]) > 0
        for key in ("polygon", "line", "node", "drivable_area", "road_segment", "road_block", "lane",
                    "ped_crossing", "walkway", "stop_line", "carpark_area", "road_divider", "lane_divider",
                    "traffic_light", "lane_connector"):
            assert isinstance(js[key], list), key
        nodes = {n["token"] for n in js["node"]}
        lines = {ln["token"]: ln for ln in js["line"]}
        polys = {p["token"]: p for p in js["polygon"]}
        for ln in js["line"]:
            assert len(ln["node_tokens"]) >= 2 and set(ln["node_tokens"]) <= nodes
        xy_of = {n["token"]: (n["x"], n["y"]) for n in js["node"]}
        for p in js["polygon"]:
            assert len(p["exterior_node_tokens"]) >= 3 and set(p["exterior_node_tokens"]) <= nodes
            shape = Polygon([xy_of[k] for k in p["exterior_node_tokens"]],
                            [[xy_of[k] for k in h["node_tokens"]] for h in p["holes"]])
            assert shape.is_valid and shape.area > 0.1  # consumers union these polygons
        for key in ("road_segment", "road_block", "lane", "ped_crossing", "walkway", "stop_line"):
            assert all(r["polygon_token"] in polys for r in js[key]), key
        for key in ("road_divider", "lane_divider"):
            assert all(r["line_token"] in lines for r in js[key]), key
        assert all(set(r["polygon_tokens"]) <= set(polys) for r in js["drivable_area"])
        assert js["lane"] and js["ped_crossing"] and (js["lane_divider"] or js["road_divider"])
        for lane in js["lane"]:
            assert lane["token"] in js["arcline_path_3"] and js["arcline_path_3"][lane["token"]]
            assert lane["token"] in js["connectivity"]
            segs = lane["left_lane_divider_segments"] + lane["right_lane_divider_segments"]
            assert segs and all(s["node_token"] in nodes for s in segs)
        # every node lies inside the canvas
        xy = np.array([[n["x"], n["y"]] for n in js["node"]])
        assert xy.min() > 0 and (xy.max(0) < np.array(js["canvas_edge"])).all()


def test_ego_drives_on_a_lane_at_plausible_speed(sim):
    from shapely.geometry import Point, Polygon

    root, _, t, _ = sim
    ep = _index(t["ego_pose"])
    logs = _index(t["log"])
    scenes = _index(t["scene"])
    samples = _index(t["sample"])
    loc_of = {s["token"]: logs[s["log_token"]]["location"] for s in t["scene"]}
    maps = {}
    lidar = [r for r in t["sample_data"] if r["fileformat"] == "pcd"]
    for scene in scenes.values():
        recs = sorted([r for r in lidar if samples[r["sample_token"]]["scene_token"] == scene["token"]],
                      key=lambda r: r["timestamp"])
        xy = np.array([ep[r["ego_pose_token"]]["translation"][:2] for r in recs])
        ts = np.array([r["timestamp"] for r in recs]) * 1e-6
        v = np.linalg.norm(np.diff(xy, axis=0), axis=1) / np.diff(ts)
        assert 4.9 < v.min() and v.max() < 15.1
        loc = loc_of[scene["token"]]
        if loc not in maps:
            maps[loc] = json.loads((root / "maps" / "expansion" / f"{loc}.json").read_text())
        js = maps[loc]
        nodes = {n["token"]: (n["x"], n["y"]) for n in js["node"]}
        polys = {p["token"]: Polygon([nodes[k] for k in p["exterior_node_tokens"]]) for p in js["polygon"]}
        lanes = [polys[ln["polygon_token"]].buffer(0.3) for ln in js["lane"]]
        inter = [polys[r["polygon_token"]].buffer(0.3) for r in js["road_segment"] if r["is_intersection"]]
        for p in xy:
            pt = Point(*p)
            assert any(g.contains(pt) for g in lanes + inter), f"ego at {p} is on no lane"


def test_deterministic_for_a_seed(tmp_path):
    from superfusion.datasets.sim.simulate import simulate

    kw = dict(n_scenes=1, n_samples=2, seed=11, sweeps_per_sample=2, progress=False, image_size=(400, 225))
    simulate(tmp_path / "a", VERSION, **kw)
    simulate(tmp_path / "b", VERSION, **kw)
    simulate(tmp_path / "c", VERSION, **{**kw, "seed": 12})
    files = sorted(p.relative_to(tmp_path / "a") for p in (tmp_path / "a").rglob("*") if p.is_file())
    assert len(files) > 10
    for f in files:
        assert (tmp_path / "a" / f).read_bytes() == (tmp_path / "b" / f).read_bytes(), f
    a = next((tmp_path / "a" / "samples" / "LIDAR_TOP").iterdir()).read_bytes()
    c = next((tmp_path / "c" / "samples" / "LIDAR_TOP").iterdir()).read_bytes()
    assert a != c
    # two seeds' worlds can be merged: no scene name, token, timestamp or sensor file name in common
    ta, tc = _world_ids(tmp_path / "a"), _world_ids(tmp_path / "c")
    assert ta["scene names"] == {"scene-0061-s11"} and tc["scene names"] == {"scene-0061-s12"}
    for kind in ta:
        assert ta[kind] and not ta[kind] & tc[kind], kind
    assert _world_ids(tmp_path / "b") == ta  # and the same seed gives the same ones


#: tables whose records are the same in every nuScenes release (categories, sensors, ...)
_SHARED_TABLES = ("category", "attribute", "visibility", "sensor", "map")


def _world_ids(root: Path) -> dict[str, set]:
    """Scene names, tokens, timestamps and sensor file names of a simulated world's tables."""
    tables = {t: json.loads((root / VERSION / f"{t}.json").read_text()) for t in TABLES}
    return {
        "scene names": {r["name"] for r in tables["scene"]},
        "tokens": {r["token"] for t in TABLES if t not in _SHARED_TABLES for r in tables[t]},
        "timestamps": {r["timestamp"] for t in ("sample", "sample_data", "ego_pose") for r in tables[t]},
        "files": {r["filename"] for r in tables["sample_data"]},
        "logfiles": {r["logfile"] for r in tables["log"]},
    }


def test_scene_names_carry_the_seed_and_the_official_split():
    """A simulated scene is named after an official scene plus its world's seed; the
    official splits and lists of official names (benchmark definitions) still find it."""
    from superfusion.datasets.sim.scenes import scene_plan
    from superfusion.datasets.splits import official_scene_name, split_scenes

    plan = scene_plan(12, seed=2024)
    assert [n for n, _, _ in plan][:3] == ["scene-0061-s2024", "scene-0103-s2024", "scene-0553-s2024"]
    assert [(official_scene_name(n), loc, sp) for n, loc, sp in plan] == scene_plan(12)
    names = [n for n, _, _ in plan]
    assert split_scenes("mini_val", names) == ["scene-0103-s2024", "scene-0916-s2024"]
    assert split_scenes("val", names) == [n for n, _, sp in plan if sp == "val"]
    assert set(split_scenes("train", names)) | set(split_scenes("val", names)) == set(names)
    assert official_scene_name("scene-0061") == "scene-0061" and official_scene_name("my-scene") == "my-scene"


def test_official_names_select_a_simulated_scene_unless_two_carry_it(sim):
    from superfusion.datasets.nuscenes import NuScenesReader
    from superfusion.runtime.errors import DatasetError

    root = sim[0]
    r = NuScenesReader(root, VERSION)
    assert r.scenes() == ["scene-0061-s3", "scene-0103-s3"]
    assert r.sample_tokens(scenes=["scene-0103"]) == r.sample_tokens(scene="scene-0103-s3")
    assert r.sample_tokens(split="mini_val") == r.sample_tokens(scene="scene-0103-s3")
    assert r.resolve_scene("scene-0916") is None
    with pytest.raises(DatasetError, match="unknown scene 'scene-0916'"):
        r.sample_tokens(scenes=["scene-0916"])


def test_parallel_workers_write_the_same_dataset(tmp_path):
    from superfusion.datasets.sim.simulate import simulate

    kw = dict(n_scenes=2, n_samples=1, seed=5, sweeps_per_sample=1, progress=False, image_size=(320, 180))
    simulate(tmp_path / "one", VERSION, **kw)
    simulate(tmp_path / "two", VERSION, workers=2, **kw)
    files = sorted(p.relative_to(tmp_path / "one") for p in (tmp_path / "one").rglob("*") if p.is_file())
    for f in files:
        assert (tmp_path / "one" / f).read_bytes() == (tmp_path / "two" / f).read_bytes(), f


def test_bad_arguments_name_the_input(tmp_path):
    from superfusion.datasets.sim.simulate import simulate

    with pytest.raises(InputError, match="n_scenes"):
        simulate(tmp_path, n_scenes=0, progress=False)
    with pytest.raises(InputError, match="weather"):
        simulate(tmp_path, weather="snow", progress=False)
    with pytest.raises(InputError, match="workers"):
        simulate(tmp_path, workers=0, progress=False)


def test_cli_writes_a_dataset(tmp_path, capsys):
    from superfusion.cli.main import main

    rc = main(["simulate", "--dataroot", str(tmp_path), "--scenes", "1", "--samples", "1", "--sweeps", "1",
               "--weather", "dusk", "--quiet"])
    assert rc == 0
    out = capsys.readouterr().out
    assert '"samples": 1' in out
    assert (Path(tmp_path) / VERSION / "sample.json").is_file()


def test_cli_preview_writes_pictures(tmp_path, capsys):
    from superfusion.cli.main import main

    rc = main(["simulate", "--dataroot", str(tmp_path), "--scenes", "1", "--samples", "1", "--sweeps", "1",
               "--quiet", "--preview"])
    assert rc == 0
    out = capsys.readouterr().out
    assert "previews" in out
    if "not available" not in out:
        assert list((tmp_path / "preview").glob("*.png"))


def test_lidar_paint_lies_on_the_written_map(sim):
    """Bright LiDAR ground returns (paint), moved to global with the TRUE rig and the written
    ego pose, fall on the map's dividers, crossings or stop lines: map, poses and sensors
    share one global frame."""
    from shapely.geometry import LineString, MultiPoint, Polygon
    from shapely.ops import unary_union

    root, _, t, truth = sim
    ep = _index(t["ego_pose"])
    samples = _index(t["sample"])
    scenes = _index(t["scene"])
    logs = _index(t["log"])
    near = far = 0
    for r in t["sample_data"]:
        if r["fileformat"] != "pcd" or not r["is_key_frame"]:
            continue
        scene = scenes[samples[r["sample_token"]]["scene_token"]]
        loc = logs[scene["log_token"]]["location"]
        js = json.loads((root / "maps" / "expansion" / f"{loc}.json").read_text())
        xy = {n["token"]: (n["x"], n["y"]) for n in js["node"]}
        lines = {ln["token"]: ln["node_tokens"] for ln in js["line"]}
        polys = {p["token"]: p["exterior_node_tokens"] for p in js["polygon"]}
        geoms = [LineString([xy[k] for k in lines[d["line_token"]]]) for d in js["lane_divider"] + js["road_divider"]]
        geoms += [Polygon([xy[k] for k in polys[p["polygon_token"]]]) for p in js["ped_crossing"] + js["stop_line"]]
        paint = unary_union(geoms).buffer(0.35)
        L = np.array(truth["scenes"][scene["name"]]["true_sensor_to_ego"]["LIDAR_TOP"])
        pts = np.fromfile(root / r["filename"], dtype=np.float32).reshape(-1, 5).astype(np.float64)
        ego = transform_points(L, pts[:, :3])
        sel = (np.abs(ego[:, 2]) < 0.05) & (pts[:, 3] > 40) & (np.hypot(ego[:, 0], ego[:, 1]) < 25)
        glob = transform_points(_pose(ep[r["ego_pose_token"]]), ego[sel])
        inside = np.array([paint.contains(p) for p in MultiPoint(glob[:, :2]).geoms]) if len(glob) else np.zeros(0)
        near += int(inside.sum())
        far += int((~inside.astype(bool)).sum())
    assert near > 50
    assert near / (near + far) > 0.8  # the rest: parking edge lines, which no map layer holds


def test_vehicle_annotations_are_consistent(sim):
    """Vehicles are annotated as nuScenes boxes: chains per instance, LiDAR points inside."""
    from superfusion.runtime.geometry import quat_to_rot

    root, _, t, truth = sim
    anns = _index(t["sample_annotation"])
    attrs = _index(t["attribute"])
    assert t["instance"] and anns
    for inst in t["instance"]:
        tok, n, prev = inst["first_annotation_token"], 0, ""
        while tok:
            a = anns[tok]
            assert a["instance_token"] == inst["token"] and a["prev"] == prev
            assert all(k in attrs for k in a["attribute_tokens"])
            prev, tok, n = tok, a["next"], n + 1
        assert n == inst["nbr_annotations"] and prev == inst["last_annotation_token"]
    # the key frame's LiDAR points (true rig, global) fall inside the boxes as counted
    sd = {r["sample_token"]: r for r in t["sample_data"] if r["is_key_frame"] and r["fileformat"] == "pcd"}
    ep = _index(t["ego_pose"])
    scenes = _index(t["scene"])
    samples = _index(t["sample"])
    for a in list(anns.values())[:10]:
        r = sd[a["sample_token"]]
        name = scenes[samples[a["sample_token"]]["scene_token"]]["name"]
        L = np.array(truth["scenes"][name]["true_sensor_to_ego"]["LIDAR_TOP"])
        pts = np.fromfile(root / r["filename"], dtype=np.float32).reshape(-1, 5)[:, :3].astype(np.float64)
        glob = transform_points(_pose(ep[r["ego_pose_token"]]) @ L, pts)
        local = (glob - a["translation"]) @ quat_to_rot(a["rotation"])
        w, l, h = a["size"]
        inside = (np.abs(local[:, 0]) <= l / 2 + 0.1) & (np.abs(local[:, 1]) <= w / 2 + 0.1) & \
                 (np.abs(local[:, 2]) <= h / 2 + 0.1)
        assert inside.sum() == a["num_lidar_pts"] > 0
