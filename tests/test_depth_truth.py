"""The simulator's true depth images, and the depth targets measured against them
(scripts/depth_check.py, the research helper of scripts/depth_targets.py)."""
import importlib.util
from pathlib import Path

import numpy as np
import pytest

from superfusion.datasets.nuscenes import NuScenesReader
from superfusion.datasets.sim.depth import depth_path, depth_size, read_depth, write_depth
from superfusion.runtime.config import preset
from superfusion.runtime.errors import DatasetError

_SPEC = importlib.util.spec_from_file_location("depth_check", Path(__file__).parents[1] / "scripts" / "depth_check.py")
assert _SPEC is not None and _SPEC.loader is not None
depth_check = importlib.util.module_from_spec(_SPEC)
_SPEC.loader.exec_module(depth_check)
markdown, measure, truth_at_centres = depth_check.markdown, depth_check.measure, depth_check.truth_at_centres


@pytest.fixture(scope="module")
def sim_depth(tmp_path_factory):
    """1 scene x 3 key frames at full camera size, 10 sweeps each, with true depth, and the
    calibration written exactly (a 0.3 deg camera-LiDAR error alone moves 45 m ground by
    metres: that is the data's error, not the target construction's)."""
    from superfusion.datasets.sim.simulate import simulate

    root = tmp_path_factory.mktemp("sim_depth")
    summary = simulate(root, n_scenes=1, n_samples=3, seed=11, progress=False, calib_error_deg=0.0,
                       calib_error_m=0.0)
    return root, summary


def test_true_depth_is_written_beside_the_dataset_and_matches_the_lidar(sim_depth):
    root, summary = sim_depth
    r = NuScenesReader(root)
    assert summary["seconds"]["true_depth"] > 0
    tok = r.sample_tokens()[0]
    sd = r.key_sample_data(tok, "CAM_FRONT")
    path = depth_path(root, "v1.0-mini", sd["filename"])
    assert path.is_file() and "sim" in path.parts and not r.check_integrity()  # not in the tables
    d = read_depth(path)
    assert d.shape[::-1] == depth_size((1600, 900)) and d.dtype == np.float32
    assert (d == 0)[:100].mean() > 0.5 and (d > 0)[-100:].all()  # sky on top, ground at the bottom
    assert 3.0 < d[-1].min() < 10.0  # the bottom row sees the ground a few metres ahead
    # the LiDAR's own returns, projected into the depth image, land on the true depth
    from superfusion.datasets.sim.depth import depth_intrinsics
    from superfusion.runtime.preprocess import project_to_image

    calib = r.calibration(tok)
    uv, z = project_to_image(r.points(tok), depth_intrinsics(calib.intrinsics, (1600, 900)), calib.cam_to_ego)
    H, W = d.shape
    ok = (z > 2) & (z < 40) & (uv[:, 0] >= 0) & (uv[:, 0] < W - 1) & (uv[:, 1] >= 0) & (uv[:, 1] < H - 1)
    u, v = np.round(uv[ok]).astype(int).T
    rel = np.abs(d[v, u] - z[ok]) / z[ok]
    assert np.median(rel) < 0.05


def test_depth_image_round_trip(tmp_path):
    d = np.array([[0.0, 1.5, 89.99, 200.0]], np.float32)
    p = tmp_path / "x" / "d.png"
    write_depth(p, d)
    assert np.allclose(read_depth(p), d, atol=1 / 256)
    p.write_bytes(b"not a png")
    with pytest.raises(DatasetError, match="16-bit"):
        read_depth(p)


def test_targets_are_right_at_range_against_truth(sim_depth):
    root, _ = sim_depth
    r = NuScenesReader(root)
    cfg = preset("long")
    res = measure(r, r.sample_tokens(), cfg.image_size, cfg.feature_stride, image_crop=cfg.image_crop)
    new, old = res["lidar"], res["ipbasic"]
    for band in ("0-30", "30-60"):
        assert new[band]["within_1_bin"] >= 0.6, markdown(res)
        assert abs(new[band]["median_error_m"]) <= 2.0, markdown(res)
        assert new[band]["invalid"] < 0.02  # unsupervised cells are ignored, not labelled invalid
    assert new["30-60"]["supervised"] > 0.2
    # the paper's construction (IP-Basic + block minimum) was far worse at range
    assert old["30-60"]["within_1_bin"] < new["30-60"]["within_1_bin"] - 0.2
    assert "| lidar | 30-60 m |" in markdown(res)


def test_no_true_depth_is_a_clear_error(tmp_path):
    from superfusion.datasets.sim.simulate import simulate

    simulate(tmp_path, n_scenes=1, n_samples=1, sweeps_per_sample=1, progress=False, image_size=(480, 270),
             true_depth=False)
    assert not (tmp_path / "sim" / "v1.0-mini" / "depth").exists()
    r = NuScenesReader(tmp_path)
    cfg = preset("tiny")
    K = np.array([[100.0, 0, 64], [0, 100.0, 32], [0, 0, 1]])
    with pytest.raises(DatasetError, match="true depth"):
        truth_at_centres(r, r.sample_tokens()[0], K, cfg.image_size, cfg.feature_stride)
