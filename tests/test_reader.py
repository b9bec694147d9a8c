"""The nuScenes reader on a hand-written fixture: samples, splits, frames, calibration, errors."""

import numpy as np
import pytest
from test_reader_fixture import CAM_TO_EGO, CAMERA_LAG_S, LIDAR_TO_EGO, MARKER_EGO, write_dataset

from superfusion.datasets.nuscenes import NuScenesReader
from superfusion.runtime.errors import DatasetError
from superfusion.runtime.geometry import invert_transform, transform_points
from superfusion.runtime.preprocess import points_in_ego, project_to_image


@pytest.fixture(scope="module")
def data(tmp_path_factory):
    root = tmp_path_factory.mktemp("nusc")
    world = write_dataset(root)
    return root, world, NuScenesReader(root, "v1.0-mini")


def test_samples_by_scene_and_split(data):
    _, _, r = data
    assert r.scenes() == ["scene-0061", "scene-0103"]
    toks = r.sample_tokens()
    assert toks == ["sample_0_0", "sample_0_1", "sample_0_2", "sample_1_0", "sample_1_1", "sample_1_2"]
    assert r.sample_tokens(scene="scene-0103") == toks[3:]
    assert r.sample_tokens(split="mini_train") == toks[:3]
    assert r.sample_tokens(split="mini_val") == toks[3:]
    assert r.sample_tokens(scenes=["scene-0103", "scene-0061"]) == toks[3:] + toks[:3]
    ts = [r.get("sample", t)["timestamp"] for t in toks[:3]]
    assert ts == sorted(ts)


def test_split_errors_name_the_split(data, tmp_path):
    _, _, r = data
    with pytest.raises(DatasetError, match="mini_tran"):
        r.sample_tokens(split="mini_tran")
    with pytest.raises(DatasetError, match="scene-9999"):
        r.sample_tokens(scene="scene-9999")
    f = tmp_path / "mine.txt"
    f.write_text("# my split\nscene-0103\n")
    assert r.sample_tokens(split=str(f)) == r.sample_tokens(scene="scene-0103")


def test_frame_image_calibration_and_pose(data):
    root, world, r = data
    fr = r.frame("sample_0_1")
    fr.validate()
    assert fr.image.shape == (900, 1600, 3) and fr.image.dtype == np.uint8
    assert fr.points_frame == "ego" and fr.scene == "scene-0061" and fr.token == "sample_0_1"
    t_lidar = 0.5
    assert np.allclose(fr.ego_pose, world.pose(t_lidar), atol=1e-9)
    assert fr.timestamp == r.get("sample", "sample_0_1")["timestamp"]
    assert np.allclose(fr.calibration.lidar_to_ego, LIDAR_TO_EGO, atol=1e-9)
    # the camera fired CAMERA_LAG_S later: its pose is folded into cam_to_ego (key LiDAR ego frame)
    want = invert_transform(world.pose(t_lidar)) @ world.pose(t_lidar + CAMERA_LAG_S) @ CAM_TO_EGO
    assert np.allclose(fr.calibration.cam_to_ego, want, atol=1e-9)
    assert fr.calibration.image_size == (1600, 900)


def test_key_frame_points_are_the_world_in_the_ego_frame(data):
    _, world, r = data
    fr = r.frame("sample_0_2", sweeps=0, min_distance=0)
    pw = world.ground_points()
    want = transform_points(invert_transform(world.pose(1.0)), pw[:, :3])
    assert fr.points.shape == (len(pw), 5) and fr.points.dtype == np.float32
    assert np.allclose(fr.points[:, :3], want, atol=1e-3)
    assert np.allclose(fr.points[:, 3], pw[:, 3]) and np.all(fr.points[:, 4] == 0)
    # ground stays on the ground (z = 0 in the ego frame), poles stand up
    assert np.abs(fr.points[fr.points[:, 3] == 1, 2]).max() < 1e-3


def test_sweeps_move_into_the_key_frame_ego_frame(data):
    _, world, r = data
    n = len(world.ground_points())
    fr = r.frame("sample_0_2", sweeps=3, min_distance=0)
    dts = np.unique(fr.points[:, 4])
    assert np.allclose(dts, [0.0, 0.1, 0.2, 0.3], atol=1e-6)
    assert len(fr.points) == 4 * n
    # a static point seen in every sweep lands on the same ego point
    per_sweep = fr.points[:, :3].reshape(4, n, 3)
    assert np.abs(per_sweep - per_sweep[0]).max() < 1e-3
    # asking for more sweeps than exist stops at the first sweep of the scene
    assert len(r.frame("sample_0_0", sweeps=5, min_distance=0).points) == n


def test_lidar_ground_points_project_onto_the_road_in_the_camera(data):
    _, world, r = data
    fr = r.frame("sample_0_0")
    pts = points_in_ego(fr)
    uv, depth = project_to_image(pts, fr.calibration.intrinsics, fr.calibration.cam_to_ego)
    ground = (fr.points[:, 3] == 1) & (depth > 1)
    u, v = np.round(uv[ground]).astype(int).T
    inside = (u >= 0) & (u < 1600) & (v >= 0) & (v < 900)
    assert inside.sum() > 100
    pix = fr.image[v[inside], u[inside]].astype(int)
    grey = (np.abs(pix - 110) < 30).all(axis=1) | (pix[:, 0] > 150)  # road or the red marker
    assert grey.mean() > 0.97
    # the marker drawn at the camera's time lands where the reader projects it
    cam_ego = world.pose(CAMERA_LAG_S)
    m = transform_points(invert_transform(fr.ego_pose) @ cam_ego, MARKER_EGO[None])
    (mu, mv), = np.round(project_to_image(m, fr.calibration.intrinsics, fr.calibration.cam_to_ego)[0]).astype(int)
    rgb = fr.image[mv, mu]
    assert rgb[0] > 180 and rgb[1] < 80 and rgb[2] < 80


def test_clear_errors_name_the_path_or_token(tmp_path):
    with pytest.raises(DatasetError, match="dataroot not found.*nowhere"):
        NuScenesReader(tmp_path / "nowhere")
    write_dataset(tmp_path, samples_per_scene=2, sweeps_between=1)
    with pytest.raises(DatasetError, match="v1.0-trainval"):
        NuScenesReader(tmp_path, "v1.0-trainval")
    r = NuScenesReader(tmp_path)
    with pytest.raises(DatasetError, match="unknown sample token 'deadbeef'"):
        r.frame("deadbeef")
    sd = r.key_sample_data("sample_0_0", "LIDAR_TOP")
    (tmp_path / sd["filename"]).unlink()
    with pytest.raises(DatasetError, match=sd["filename"].split("/")[-1]):
        r.frame("sample_0_0")
    cam = r.key_sample_data("sample_0_1", "CAM_FRONT")
    (tmp_path / cam["filename"]).unlink()
    with pytest.raises(DatasetError, match="camera image not found"):
        r.frame("sample_0_1")
    (tmp_path / "maps" / "expansion" / "singapore-onenorth.json").unlink()
    with pytest.raises(DatasetError, match="singapore-onenorth.json"):
        r.map_elements("sample_0_1")
    (tmp_path / "v1.0-mini" / "ego_pose.json").unlink()
    with pytest.raises(DatasetError, match="ego_pose.json"):
        NuScenesReader(tmp_path).frame("sample_1_1")


def test_points_of_a_bad_pcd_file_are_refused(tmp_path):
    write_dataset(tmp_path, samples_per_scene=2, sweeps_between=1)
    r = NuScenesReader(tmp_path)
    sd = r.key_sample_data("sample_0_0", "LIDAR_TOP")
    np.zeros(7, np.float32).tofile(tmp_path / sd["filename"])
    with pytest.raises(DatasetError, match="multiple of 20"):
        r.frame("sample_0_0")


def test_returns_from_the_car_itself_are_dropped_like_the_devkit(tmp_path):
    write_dataset(tmp_path, samples_per_scene=2, sweeps_between=1)
    r = NuScenesReader(tmp_path)
    sd = r.key_sample_data("sample_0_0", "LIDAR_TOP")
    raw = np.fromfile(tmp_path / sd["filename"], np.float32).reshape(-1, 5)
    roof = np.array([[0.3, -0.5, -0.2, 1.0, 0.0]], np.float32)  # on the roof, in the sensor frame
    np.concatenate([raw, roof]).tofile(tmp_path / sd["filename"])
    assert len(r.frame("sample_0_0").points) == len(raw)
    assert len(r.frame("sample_0_0", min_distance=0).points) == len(raw) + 1


def test_full_size_splits_without_the_devkit_say_what_to_do(tmp_path, monkeypatch):
    import sys

    write_dataset(tmp_path, scenes=("scene-0061", "scene-4242"), samples_per_scene=2, sweeps_between=1)
    r = NuScenesReader(tmp_path)
    monkeypatch.setitem(sys.modules, "nuscenes", None)  # as if the devkit were not installed
    with pytest.raises(DatasetError, match="split 'train'.*nuscenes-devkit"):
        r.sample_tokens(split="train")


def test_train_val_splits_of_known_scene_names_work_without_the_devkit(data, monkeypatch):
    import sys

    _, _, r = data
    monkeypatch.setitem(sys.modules, "nuscenes", None)
    # the fixture's scenes are mini scenes: scene-0061 is in train, scene-0103 in val
    assert r.sample_tokens(split="train") == r.sample_tokens(scene="scene-0061")
    assert r.sample_tokens(split="val") == r.sample_tokens(scene="scene-0103")


def test_two_worlds_scenes_merged_are_told_apart_by_their_seed(tmp_path):
    """Two simulated worlds' scene-0061 in one dataset: each full name selects its own, the
    official name alone is ambiguous, the mini split takes both."""
    write_dataset(tmp_path, scenes=("scene-0061-s3", "scene-0061-s4"), samples_per_scene=2, sweeps_between=1)
    r = NuScenesReader(tmp_path, "v1.0-mini")
    a, b = r.sample_tokens(scene="scene-0061-s3"), r.sample_tokens(scene="scene-0061-s4")
    assert len(a) == len(b) == 2 and not set(a) & set(b)
    assert r.sample_tokens(split="mini_train") == a + b
    with pytest.raises(DatasetError, match="ambiguous.*scene-0061-s3, scene-0061-s4"):
        r.sample_tokens(scenes=["scene-0061"])
