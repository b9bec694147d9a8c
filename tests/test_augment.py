"""Augmentation moves every input and target together: image, calibration, points,
depth target, GT rasters and direction labels (and the frustum of the mirrored rig)."""
import numpy as np
import pytest

from superfusion.datasets.depth import depth_bin_target
from superfusion.datasets.rasterize import rasterize
from superfusion.export.augment import AugmentConfig, augment, mirror, photometric, rotate_yaw
from superfusion.export.toy import toy_sample
from superfusion.runtime.config import preset
from superfusion.runtime.frustum import frustum_points_ego
from superfusion.runtime.preprocess import project_to_image, sparse_depth_image
from superfusion.runtime.types import MapElement


@pytest.fixture(scope="module")
def cfg():
    return preset("tiny")


@pytest.fixture(scope="module")
def sample(cfg):
    t = toy_sample(cfg, seed=3, n_points=6000)
    w, h = cfg.image_size
    sparse = sparse_depth_image(t.points, t.K, t.cam_to_ego, (w, h))
    dt = depth_bin_target(sparse, cfg.feature_size[::-1], cfg.depth_min, cfg.depth_max, cfg.depth_step)
    return {"token": "toy", "image": t.image, "K": t.K, "cam_to_ego": t.cam_to_ego, "points": t.points,
            "depth_target": dt, "elements": t.elements}


def _visible(uv, d, w, h):
    """Points in front of the camera, inside the image and away from rounding ties."""
    frac = np.abs((uv[:, 0] % 1.0) - 0.5)
    return (d > 0.5) & (uv[:, 0] >= 0) & (uv[:, 0] <= w - 1) & (uv[:, 1] >= 0) & (uv[:, 1] <= h - 1) & (frac > 1e-3)


def test_mirror_calibration_stays_a_rotation_and_undoes_itself(sample):
    m = mirror(sample)
    R = m["cam_to_ego"][:3, :3]
    assert np.allclose(R @ R.T, np.eye(3), atol=1e-9) and np.isclose(np.linalg.det(R), 1.0)
    w = sample["image"].shape[1]
    assert np.isclose(m["K"][0, 2], w - 1 - sample["K"][0, 2])
    mm = mirror(m)
    for k in ("image", "K", "cam_to_ego", "points", "depth_target"):
        assert np.allclose(mm[k], sample[k]), k
    assert sample["points"][:, 1].sum() != 0 and np.allclose(m["points"][:, 1], -sample["points"][:, 1])


def test_mirrored_points_project_onto_the_same_image_content_and_depth(sample, cfg):
    w, h = cfg.image_size
    m = mirror(sample)
    uv, d = project_to_image(sample["points"], sample["K"], sample["cam_to_ego"])
    uv2, d2 = project_to_image(m["points"], m["K"], m["cam_to_ego"])
    ok = _visible(uv, d, w, h)
    assert ok.sum() > 100
    assert np.allclose(uv2[ok, 0], w - 1 - uv[ok, 0]) and np.allclose(uv2[ok, 1], uv[ok, 1])
    assert np.allclose(d2[ok], d[ok])
    # the pixel each point lands on shows the same content in the augmented image
    u, v = np.round(uv[ok]).astype(int).T
    u2, v2 = np.round(uv2[ok]).astype(int).T
    assert np.array_equal(m["image"][v2, u2], sample["image"][v, u])
    # the sparse depth the network sees (recomputed from the augmented points and rig)
    # is the flipped original, and the flipped depth target is the target of that depth
    s1 = sparse_depth_image(sample["points"], sample["K"], sample["cam_to_ego"], (w, h))
    s2 = sparse_depth_image(m["points"], m["K"], m["cam_to_ego"], (w, h))
    assert (s2 > 0).sum() > 100
    assert np.mean(s2 == s1[:, ::-1]) > 0.995
    t2 = depth_bin_target(s2, cfg.feature_size[::-1], cfg.depth_min, cfg.depth_max, cfg.depth_step)
    assert np.mean(t2 == m["depth_target"]) > 0.98
    assert (m["depth_target"] < cfg.n_depth_bins).sum() > 5


def test_frustum_of_the_mirrored_rig_is_the_mirrored_frustum(sample, cfg):
    m = mirror(sample)
    P = frustum_points_ego(sample["K"], sample["cam_to_ego"], cfg)  # (D, h_f, w_f, 3)
    P2 = frustum_points_ego(m["K"], m["cam_to_ego"], cfg)
    expect = P[:, :, ::-1].copy()
    expect[..., 1] *= -1
    assert np.allclose(P2, expect, atol=1e-9)


def test_gt_rasters_of_mirrored_elements_are_mirrored_rasters(sample, cfg):
    g = rasterize(sample["elements"], cfg.grid)
    m = mirror(sample)
    g2 = rasterize(m["elements"], cfg.grid)
    line = (g.semantic > 0) | (g2.semantic > 0)
    # y -> -y is row i -> H - 1 - i on the symmetric grid
    assert np.mean(g2.semantic[line] == g.semantic[::-1][line]) > 0.97
    # mirrored direction labels: angle a -> -a, label l -> (36 - (l - 1)) % 36 + 1
    d = g.direction[:, ::-1]
    both = (d[0] > 0) & (g2.direction[0] > 0)
    mirrored = (36 - (d.astype(int) - 1)) % 36 + 1
    assert np.mean(g2.direction[:, both] == mirrored[:, both]) > 0.95


def test_mirrored_diagonal_line_has_mirrored_direction_labels(cfg):
    s = {"image": np.zeros((64, 128, 3), np.uint8), "K": np.eye(3), "cam_to_ego": np.eye(4),
         "points": np.zeros((0, 5), np.float32), "depth_target": None,
         "elements": [MapElement(1, [[10.0, 2.0], [40.0, 12.0]])]}
    g = rasterize(s["elements"], cfg.grid)
    g2 = rasterize(mirror(s)["elements"], cfg.grid)
    # atan2(10, 30) = 18.4 deg -> label 3, backward 198.4 deg -> 21; mirrored 341.6 -> 35, 161.6 -> 17
    fwd, bwd = g.direction[:, g.semantic == 1]
    fwd2, bwd2 = g2.direction[:, g2.semantic == 1]
    assert set(fwd) == {3} and set(bwd) == {21}
    assert set(fwd2) == {35} and set(bwd2) == {17}
    assert g2.semantic[:, :].sum() == g.semantic.sum()


def test_yaw_rotation_keeps_projections_and_moves_the_map(sample, cfg):
    w, h = cfg.image_size
    r = rotate_yaw(sample, np.radians(4.0))
    R = r["cam_to_ego"][:3, :3]
    assert np.isclose(np.linalg.det(R), 1.0)
    uv, d = project_to_image(sample["points"], sample["K"], sample["cam_to_ego"])
    uv2, d2 = project_to_image(r["points"], r["K"], r["cam_to_ego"])
    ok = _visible(uv, d, w, h)
    assert np.allclose(uv2[ok], uv[ok], atol=1e-3) and np.allclose(d2[ok], d[ok], atol=1e-4)
    assert np.array_equal(r["image"], sample["image"]) and np.array_equal(r["depth_target"], sample["depth_target"])
    e, e2 = sample["elements"][0].points, r["elements"][0].points
    assert np.allclose(np.hypot(*e.T), np.hypot(*e2.T))
    assert np.allclose(np.arctan2(e2[:, 1], e2[:, 0]) - np.arctan2(e[:, 1], e[:, 0]), np.radians(4.0), atol=1e-9)


def test_photometric_jitter_touches_only_the_image_and_is_seeded(sample):
    a = augment(sample, np.random.default_rng(5), AugmentConfig(mirror_prob=0.0))
    b = augment(sample, np.random.default_rng(5), AugmentConfig(mirror_prob=0.0))
    assert np.array_equal(a["image"], b["image"]) and not np.array_equal(a["image"], sample["image"])
    assert a["image"].dtype == np.uint8 and a["image"].shape == sample["image"].shape
    for k in ("K", "cam_to_ego", "points", "depth_target"):
        assert np.array_equal(a[k], sample[k])
    assert not a["mirrored"]
    m = augment(sample, np.random.default_rng(5), AugmentConfig(mirror_prob=1.0, brightness=0, contrast=0,
                                                                saturation=0))
    assert m["mirrored"] and np.array_equal(m["points"], mirror(sample)["points"])
    off = augment(sample, np.random.default_rng(5), AugmentConfig(enabled=False))
    assert off is sample
    with pytest.raises(ValueError, match="image"):
        photometric(np.zeros((4, 4), np.uint8), np.random.default_rng(0))


def test_intensity_perturbation_touches_only_the_intensity_is_seeded_and_smooth_in_space(sample):
    from superfusion.export.augment import perturb_intensity

    cfg = AugmentConfig(mirror_prob=0.0, intensity_gain=0.5, intensity_texture=0.8, intensity_texture_m=1.0)
    a = augment(sample, np.random.default_rng(7), cfg)
    b = augment(sample, np.random.default_rng(7), cfg)
    assert np.array_equal(a["points"], b["points"])  # one rng state, one result
    p, q = sample["points"], a["points"]
    assert np.array_equal(p[:, [0, 1, 2, 4]], q[:, [0, 1, 2, 4]])  # geometry and time untouched
    assert not np.array_equal(p[:, 3], q[:, 3])
    assert np.array_equal(q[:, 3], np.round(q[:, 3])) and q[:, 3].min() >= 0 and q[:, 3].max() <= 255
    for k in ("image", "K", "cam_to_ego", "depth_target"):  # the image is jittered as without it
        assert np.array_equal(a[k], augment(sample, np.random.default_rng(7), AugmentConfig(mirror_prob=0.0))[k])
    # the texture: points close together share their factor, far apart they do not
    rng = np.random.default_rng(0)
    xy = rng.uniform(-40, 40, (4000, 2))
    pts = np.column_stack([xy, np.zeros(4000), np.full(4000, 100.0), np.zeros(4000)]).astype(np.float32)
    near = pts.copy()
    near[:, 0] += 0.05
    far = pts.copy()
    far[:, 0] += 7.0
    both = perturb_intensity(np.concatenate([pts, near, far]), np.random.default_rng(3), texture=0.5)[:, 3]
    f0, f1, f2 = np.log(np.maximum(both[:4000], 1)), np.log(np.maximum(both[4000:8000], 1)), np.log(
        np.maximum(both[8000:], 1))
    assert np.corrcoef(f0, f1)[0, 1] > 0.9 and abs(np.corrcoef(f0, f2)[0, 1]) < 0.1
    # off draws nothing: the same rng state afterwards, the same points
    r = np.random.default_rng(9)
    assert np.array_equal(perturb_intensity(p, r), p) and r.random() == np.random.default_rng(9).random()
    with pytest.raises(Exception, match="intensity_texture_m"):
        perturb_intensity(p, rng, texture=0.5, texture_m=0.0)


def test_train_refuses_a_negative_intensity_perturbation(tmp_path, capsys):
    from superfusion.cli.main import main

    assert main(["train", "--preset", "tiny", "--dataroot", str(tmp_path), "--out", str(tmp_path / "o"),
                 "--intensity-gain", "-1"]) != 0
    assert "--intensity-gain" in capsys.readouterr().err


def test_white_balance_scales_each_channel_within_its_range_and_touches_only_the_image(sample):
    """``white_balance``: one gain per colour channel in [exp(-w), exp(w)], drawn after the other
    jitter (so a run without it is unchanged); the points, calibration and targets stay."""
    from superfusion.export.augment import white_balance

    img = np.full((8, 8, 3), 100, np.uint8)
    gains = []
    for seed in range(200):
        out = white_balance(img, np.random.default_rng(seed), 0.15).astype(np.float64)
        assert out.shape == img.shape
        gains.append(out[0, 0] / 100.0)
    g = np.array(gains)
    assert g.min() >= np.exp(-0.15) - 0.01 and g.max() <= np.exp(0.15) + 0.01
    assert g.std(0).min() > 0.05 and abs(np.corrcoef(g[:, 0], g[:, 2])[0, 1]) < 0.3  # the channels apart
    # a warm cast (red up, blue down by 10 %) lies inside the range of 0.15
    assert ((g[:, 0] > 1.05) & (g[:, 2] < 0.95)).any()
    # off draws nothing: the same rng state afterwards, the same image
    r = np.random.default_rng(9)
    assert white_balance(img, r, 0.0) is img and r.random() == np.random.default_rng(9).random()
    cfg = AugmentConfig(mirror_prob=0.0, white_balance=0.15)
    a, b = augment(sample, np.random.default_rng(4), cfg), augment(sample, np.random.default_rng(4), cfg)
    plain = augment(sample, np.random.default_rng(4), AugmentConfig(mirror_prob=0.0))
    assert np.array_equal(a["image"], b["image"]) and not np.array_equal(a["image"], plain["image"])
    for k in ("K", "cam_to_ego", "points", "depth_target"):
        assert np.array_equal(a[k], sample[k])
    with pytest.raises(ValueError, match="image"):
        white_balance(np.zeros((4, 4), np.uint8), np.random.default_rng(0), 0.1)


def test_train_refuses_a_negative_white_balance_or_a_contrast_jitter_of_1(tmp_path, capsys):
    from superfusion.cli.main import main

    for flag, bad in (("--white-balance", "-0.1"), ("--contrast", "1.0"), ("--contrast", "-0.2")):
        assert main(["train", "--preset", "tiny", "--dataroot", str(tmp_path), "--out", str(tmp_path / "o"),
                     flag, bad]) != 0
        assert flag in capsys.readouterr().err
