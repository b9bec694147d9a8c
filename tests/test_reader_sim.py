"""simulate -> read: the reader gives back what the simulator wrote, and the frames agree
with the pictures (LiDAR ground points on the road land on asphalt in the camera)."""
import json

import cv2
import numpy as np
import pytest
import shapely
from shapely.ops import unary_union

from superfusion.datasets.nuscenes import NuScenesReader, load_pcd_bin
from superfusion.runtime.geometry import invert_transform, transform_points
from superfusion.runtime.preprocess import project_to_image

sim = pytest.importorskip("superfusion.datasets.sim.simulate")

VERSION = "v1.0-mini"


@pytest.fixture(scope="module")
def data(tmp_path_factory):
    root = tmp_path_factory.mktemp("sim")
    sim.simulate(root, VERSION, n_scenes=1, n_samples=3, seed=1, weather="clear",
                 image_size=(800, 450), progress=False)
    truth = json.loads((root / "sim" / VERSION / "truth.json").read_text())
    return root, truth, NuScenesReader(root, VERSION)


def test_tables_are_consistent_and_samples_in_order(data):
    _, truth, r = data
    assert r.check_integrity() == []
    assert r.scenes() == list(truth["scenes"])
    toks = r.sample_tokens()
    assert len(toks) == 3
    ts = [r.get("sample", t)["timestamp"] for t in toks]
    assert np.allclose(np.diff(ts), 500_000, atol=2)  # 2 Hz key frames
    assert r.sample_tokens(split="mini_train") == toks  # the simulator uses official mini scene names


def test_calibration_is_what_was_written(data):
    _, truth, r = data
    tok = r.sample_tokens()[1]
    sc = truth["scenes"][r.scene_of(tok)["name"]]
    fr = r.frame(tok)
    assert fr.calibration.image_size == (800, 450)
    assert np.allclose(fr.calibration.intrinsics, sc["intrinsics"]["CAM_FRONT"], atol=1e-6)
    assert np.allclose(fr.calibration.lidar_to_ego, sc["written_sensor_to_ego"]["LIDAR_TOP"], atol=1e-6)
    lidar = r.key_sample_data(tok, "LIDAR_TOP")
    cam = r.key_sample_data(tok, "CAM_FRONT")
    want = invert_transform(r.ego_pose(lidar)) @ r.ego_pose(cam) @ np.array(sc["written_sensor_to_ego"]["CAM_FRONT"])
    assert np.allclose(fr.calibration.cam_to_ego, want, atol=1e-6)
    # the written calibration is not the true rig (that is the misalignment to learn)
    assert not np.allclose(sc["written_sensor_to_ego"]["CAM_FRONT"], sc["true_sensor_to_ego"]["CAM_FRONT"], atol=1e-4)


def test_points_are_what_was_written(data):
    root, _, r = data
    tok = r.sample_tokens()[2]
    fr = r.frame(tok, sweeps=0, min_distance=0)
    raw = load_pcd_bin(root / r.key_sample_data(tok, "LIDAR_TOP")["filename"])
    back = transform_points(invert_transform(fr.calibration.lidar_to_ego), fr.points[:, :3].astype(np.float64))
    assert len(raw) > 10_000
    assert np.allclose(back, raw[:, :3], atol=1e-3) and np.array_equal(fr.points[:, 3], raw[:, 3])
    multi = r.frame(tok, sweeps=9, min_distance=0)
    assert np.allclose(np.unique(np.round(multi.points[:, 4], 3)), np.arange(10) * 0.05)


def test_poses_drive_along_the_road(data):
    _, _, r = data
    toks = r.sample_tokens()
    poses = [r.frame(t).ego_pose for t in toks]
    step = [np.hypot(*(b[:2, 3] - a[:2, 3])) for a, b in zip(poses, poses[1:])]
    assert all(2.5 - 0.1 <= s <= 7.5 + 0.1 for s in step)  # 5-15 m/s at 2 Hz
    me = r.map_expansion(r.location(toks[0]))
    road = unary_union(me.layer("road_segment")[0] + me.layer("lane")[0])
    for T in poses:
        # the car rides on the terrain (physics 2): its height is the ground's, a few metres at most
        assert abs(T[2, 3]) < 5.0 and road.buffer(0.5).contains(shapely.Point(T[0, 3], T[1, 3]))


def test_sweeps_land_in_the_key_frame_ego_frame(data):
    # static structure (buildings, poles, trees) seen 0.45 s earlier overlaps the key sweep's
    _, _, r = data
    p = r.frame(r.sample_tokens()[2], sweeps=9, min_distance=0).points

    def occupancy(pts):
        # well above the (sloping) ground within 40 m: static structure, not the moving ground rings
        m = (pts[:, 2] > 2.0) & (np.abs(pts[:, 0]) < 40) & (np.abs(pts[:, 1]) < 40)
        g = np.zeros((240, 240), np.uint8)
        g[((pts[m, 0] + 60) / 0.5).astype(int), ((pts[m, 1] + 60) / 0.5).astype(int)] = 1
        return g

    key = cv2.dilate(occupancy(p[p[:, 4] == 0]), np.ones((3, 3), np.uint8))
    old = occupancy(p[np.isclose(p[:, 4], 0.45)])
    assert old.sum() > 100 and (old & key).sum() / old.sum() > 0.85  # ~0.4 without motion compensation


def test_lidar_ground_points_on_the_road_land_on_asphalt_in_the_camera(data):
    _, _, r = data
    me = r.map_expansion(r.location(r.sample_tokens()[0]))
    road = unary_union(me.layer("road_segment")[0] + me.layer("lane")[0])
    for tok in r.sample_tokens():
        fr = r.frame(tok)
        g = transform_points(fr.ego_pose, fr.points[:, :3].astype(np.float64))
        pts = shapely.points(g[:, 0], g[:, 1])
        x, z = fr.points[:, 0], fr.points[:, 2]
        near = (x > 5) & (x < 35) & (np.abs(z) < 0.15)
        on = near & shapely.contains(road.buffer(-1.0), pts)
        off = near & ~shapely.contains(road.buffer(1.5), pts)
        uv, depth = project_to_image(fr.points, fr.calibration.intrinsics, fr.calibration.cam_to_ego)

        def colours(sel):
            u, v = np.round(uv[sel]).astype(int).T
            ok = (u >= 0) & (u < fr.image.shape[1]) & (v >= 0) & (v < fr.image.shape[0])
            return fr.image[v[ok], u[ok]].astype(int)

        c = colours(on)
        assert len(c) > 300
        grey = (c.max(1) - c.min(1)) < 30  # asphalt (a little paint) is grey; grass and sky are not
        assert grey.mean() > 0.95
        o = colours(off)
        if len(o) >= 20:  # grass beside the road is greener than the road (physics 5, which
            # keeps 0.42 of the colour: 4.6 grey levels here; physics 3-4 with 0.5: 7.4)
            greenness = lambda a: (a[:, 1] - (a[:, 0] + a[:, 2]) / 2).mean()
            assert greenness(o) > greenness(c) + 3


def test_map_elements_of_simulated_samples_are_well_formed(data):
    _, _, r = data
    for tok in r.sample_tokens():
        els = r.map_elements(tok)
        assert any(e.cls == 3 for e in els) and any(e.cls == 1 for e in els)
        for e in els:
            p = e.points
            assert len(p) >= 2 and e.cls in (1, 2, 3)
            assert p[:, 0].min() >= -1e-6 and p[:, 0].max() <= 90 + 1e-6 and np.abs(p[:, 1]).max() <= 15 + 1e-6
            assert np.hypot(*np.diff(p, axis=0).T).max() <= 1.0 + 1e-6  # resampled every 1 m
            if e.cls == 3:  # boundaries are clipped to the patch shrunk by 0.2 m
                assert p[:, 0].min() >= 0.2 - 1e-6 and p[:, 0].max() <= 89.8 + 1e-6 and np.abs(p[:, 1]).max() <= 14.8 + 1e-6
