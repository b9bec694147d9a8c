"""A sample's training targets in one call, and the dataset previews."""
import cv2
import numpy as np
import pytest
from test_reader_fixture import write_dataset

from superfusion.datasets.gt import sample_targets
from superfusion.datasets.nuscenes import NuScenesReader
from superfusion.datasets.preview import preview_image, write_previews
from superfusion.runtime.errors import InputError
from superfusion.runtime.grid import BEVGrid


@pytest.fixture(scope="module")
def data(tmp_path_factory):
    root = tmp_path_factory.mktemp("nusc_gt")
    world = write_dataset(root, samples_per_scene=3, sweeps_between=4)
    return root, world, NuScenesReader(root)


def test_sample_targets_shapes_and_values(data):
    _, world, r = data
    g = BEVGrid(0.3)
    t0 = sample_targets(r, "sample_0_0", grid=g, sweeps=0, depth_sweeps=0)
    t = sample_targets(r, "sample_0_1", grid=g, sweeps=1, depth_sweeps=4)
    assert t["image"].shape == (256, 704, 3) and t["intrinsics"].shape == (3, 3)
    assert t["sparse_depth"].shape == (256, 704) and t["dense_depth"].shape == (256, 704)
    assert t["depth_target"].shape == (64, 176) and t["depth_target"].dtype == np.int64
    assert t["gt"].semantic.shape == g.shape
    assert np.allclose(np.unique(t["frame"].points[:, 4]), [0.0, 0.1])  # key frame + 1 sweep
    # dividers rasterised at their ego offsets (the ego sits on its lane at t = 0)
    for off in world.divider_offsets():
        row = int(g.cell_index(np.array([[45.0, off - world.ego_lateral]]))[0][0])
        assert t0["gt"].semantic[row, int(45 / 0.3)] == 1
    # depth: the completed target holds only depths the LiDAR saw (3 .. 40 m ahead, camera 1.7 m forward)
    d = t["dense_depth"][t["dense_depth"] > 0]
    assert d.min() > 3 - 1.7 - 0.5 and d.max() < 40 - 1.7 + 1.0
    assert (t["dense_depth"] > 0).sum() > 5 * (t["sparse_depth"] > 0).sum()
    valid = t["depth_target"][(t["depth_target"] >= 0) & (t["depth_target"] < 88)]
    assert valid.size > 100 and valid.min() >= 0 and valid.max() <= 38
    assert (t["depth_target"] != 88).all()  # unsupervised cells are ignored (-1), not "invalid"
    t_old = sample_targets(r, "sample_0_1", grid=g, sweeps=1, depth_sweeps=4, depth_method="ipbasic")
    assert (t_old["depth_target"] >= 0).all()  # the paper's construction: every cell, 88 = invalid
    with pytest.raises(InputError, match="depth_method"):
        sample_targets(r, "sample_0_1", grid=g, depth_method="nearest")
    # nothing above the horizon: the top third of the image has no depth at all
    assert not t["dense_depth"][:80].any()


def test_previews_are_written_per_sample(data, tmp_path):
    root, _, r = data
    paths = write_previews(root, "v1.0-mini", tmp_path / "prev", grid=BEVGrid(0.3), max_samples=2, progress=False)
    assert len(paths) == 2 and all(p.suffix == ".png" and p.is_file() for p in paths)
    img = cv2.imread(str(paths[0]))
    assert img.shape[0] > 600 and img.shape[1] > 1000
    # the three panels: camera (16:9 at 600 rows) + two BEV panels (100 cells -> 200 px wide at 600 rows)
    tok = r.sample_tokens()[0]
    pic = preview_image(r.frame(tok), r.map_elements(tok), BEVGrid(0.15))
    assert pic.dtype == np.uint8 and pic.shape[1] == 1067 + 6 + 200 + 6 + 200


def test_map_drawn_on_the_camera_lands_where_the_road_is(data):
    _, world, r = data
    tok = r.sample_tokens()[0]
    fr = r.frame(tok)
    from superfusion.datasets.preview import draw_map_on_camera

    img = fr.image.copy()
    draw_map_on_camera(img, fr, r.map_elements(tok))
    changed = np.any(img != fr.image, axis=2)
    assert changed.sum() > 1000
    # everything drawn is below the horizon (the map is on the ground)
    assert not changed[: 900 // 2 - 10].any()


def test_input_and_depth_sweeps_are_counted_separately(data):
    _, _, r = data
    t = sample_targets(r, "sample_0_2", grid=BEVGrid(0.3), sweeps=1, depth_sweeps=6)
    assert np.allclose(np.unique(t["frame"].points[:, 4]), [0.0, 0.1])
    assert np.allclose(t["frame"].points, r.frame("sample_0_2", sweeps=1).points)
    more = sample_targets(r, "sample_0_2", grid=BEVGrid(0.3), sweeps=1, depth_sweeps=1)
    assert (t["dense_depth"] > 0).sum() >= (more["dense_depth"] > 0).sum()
