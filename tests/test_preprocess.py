"""The fast preprocessing paths equal their plain formulations bit for bit: the sparse depth
image (a float32 first cut, then the exact float64 projection) and the image normalisation
(a lookup table)."""
import numpy as np
import pytest

from superfusion.datasets.sim.rig import IMAGE_SIZE, camera_to_ego, intrinsics
from superfusion.runtime.geometry import invert_transform
from superfusion.runtime.preprocess import IMAGENET_MEAN, IMAGENET_STD, normalize_image, sparse_depth_image


def reference_sparse_depth(points_ego, K, cam_to_ego, size, min_depth=0.5, max_depth=200.0):
    """Every point through the float64 projection, nearest wins."""
    w, h = size
    out = np.zeros((h, w), np.float32)
    p = np.asarray(points_ego, dtype=np.float64)[:, :3]
    T = invert_transform(cam_to_ego)
    with np.errstate(divide="ignore", invalid="ignore", over="ignore"):
        cam = p @ T[:3, :3].T + T[:3, 3]
        uvw = cam @ np.asarray(K, np.float64).T
        uv = uvw[:, :2] / uvw[:, 2:3]
    d = cam[:, 2]
    ok = (d > min_depth) & (d < max_depth) & np.isfinite(uv).all(axis=1)
    u = np.floor(uv[ok, 0] + 0.5).astype(np.int64)
    v = np.floor(uv[ok, 1] + 0.5).astype(np.int64)
    d = d[ok]
    inside = (u >= 0) & (u < w) & (v >= 0) & (v < h)
    u, v, d = u[inside], v[inside], d[inside]
    order = np.argsort(-d, kind="stable")
    out[v[order], u[order]] = d[order]
    return out


def _camera():
    return intrinsics("CAM_FRONT"), camera_to_ego("CAM_FRONT", pitch_deg=1.5)


def _clouds(K, cam_to_ego, size):
    rng = np.random.default_rng(11)
    w, h = size
    spread = np.c_[rng.uniform(-30, 220, (60_000, 1)), rng.uniform(-60, 60, (60_000, 1)),
                   rng.uniform(-4, 8, (60_000, 1)), rng.uniform(0, 255, (60_000, 2))]
    # points on the image's borders and at the depth limits: back-project pixels near the edges
    uu = np.r_[rng.uniform(-1.5, 1.5, 3000), rng.uniform(w - 1.5, w + 1.5, 3000), rng.uniform(0, w, 6000)]
    vv = np.r_[rng.uniform(0, h, 6000), rng.uniform(-1.5, 1.5, 3000), rng.uniform(h - 1.5, h + 1.5, 3000)]
    dd = np.r_[rng.uniform(0.45, 0.55, 4000), rng.uniform(199.9, 200.1, 4000), rng.uniform(0.5, 200, 4000)]
    cam = np.linalg.inv(K) @ np.stack([uu * dd, vv * dd, dd])
    ego = (cam_to_ego[:3, :3] @ cam).T + cam_to_ego[:3, 3]
    edges = np.c_[ego, np.zeros((len(ego), 2))]
    bad = spread[:500].copy()
    bad[::5, 0] = np.nan
    bad[1::5, 1] = np.inf
    bad[2::5, 2] = 1e30
    return {"spread": spread.astype(np.float32), "edges": edges.astype(np.float32), "bad": bad.astype(np.float32),
            "float64": spread[:5000], "empty": np.zeros((0, 5), np.float32)}


@pytest.mark.parametrize("size", [IMAGE_SIZE, (352, 224)])
def test_sparse_depth_equals_the_plain_projection(size, index_path):
    K0, cam_to_ego = _camera()
    sx, sy = size[0] / IMAGE_SIZE[0], size[1] / IMAGE_SIZE[1]
    K = np.diag([sx, sy, 1.0]) @ K0
    for name, pts in _clouds(K, cam_to_ego, size).items():
        fast = sparse_depth_image(pts, K, cam_to_ego, size)
        ref = reference_sparse_depth(pts, K, cam_to_ego, size)
        assert np.array_equal(fast.view(np.uint32), ref.view(np.uint32)), name
        if name == "edges":
            assert (ref > 0).sum() > 1000  # the border points really land on the image


def test_normalisation_equals_the_float32_formula():
    rng = np.random.default_rng(2)
    img = rng.integers(0, 256, (37, 53, 3), dtype=np.uint8)
    img[0, :3] = [[0, 0, 0], [255, 255, 255], [1, 128, 254]]
    ref = np.ascontiguousarray(((img.astype(np.float32) / 255.0 - IMAGENET_MEAN) / IMAGENET_STD).transpose(2, 0, 1))
    out = normalize_image(img)
    assert out.dtype == np.float32 and out.shape == (3, 37, 53) and out.flags["C_CONTIGUOUS"]
    assert np.array_equal(out.view(np.uint32), ref.view(np.uint32))
    assert np.array_equal(normalize_image(img[:, ::-1]), ref[:, :, ::-1])  # a mirrored view (augmentation)
    with pytest.raises(Exception, match="image"):
        normalize_image(img.astype(np.float32))


def test_numpy_blas_threads_change_nothing_and_the_engine_uses_one(tiny_onnx):
    from threadpoolctl import ThreadpoolController, threadpool_limits

    from superfusion.runtime.engine import Engine
    from superfusion.runtime.preprocess import project_to_image

    K, cam_to_ego = _camera()
    pts = _clouds(K, cam_to_ego, IMAGE_SIZE)["spread"]
    out = {}
    for n in (2, 1):
        with threadpool_limits(limits=n, user_api="blas"):
            out[n] = (sparse_depth_image(pts, K, cam_to_ego, IMAGE_SIZE), *project_to_image(pts, K, cam_to_ego))
    assert all(np.array_equal(a, b) for a, b in zip(out[2], out[1]))
    Engine(tiny_onnx[1])
    blas = ThreadpoolController().select(internal_api="openblas")
    assert blas.info() and all(i["num_threads"] == 1 for i in blas.info())


def _rigs(config):
    """Camera rigs (network-input intrinsics, cam_to_ego) for the frustum index: the
    simulator's, centred ones whose middle column of feature rays runs exactly along the
    cell border y = 0 (principal point on that column's centre, axes exact), and seeded
    random ones."""
    from scipy.spatial.transform import Rotation

    from superfusion.runtime.geometry import CAM_AXES, make_transform
    from superfusion.runtime.preprocess import network_image

    def net(K0):
        return network_image(np.zeros((IMAGE_SIZE[1], IMAGE_SIZE[0], 3), np.uint8), K0, config.image_size,
                             config.image_crop)[1]

    K0, cam_to_ego = _camera()
    rigs = [(net(K0), cam_to_ego)]
    (w, h), st = config.image_size, config.feature_stride
    u = (w // st // 2) * st + (st - 1) / 2
    Kc = np.array([[0.8 * w, 0, u], [0, 0.8 * w, h / 2], [0, 0, 1]])
    rigs += [(Kc, make_transform(CAM_AXES, [x, 0.0, z])) for x in (0.0, 1.5) for z in (0.0, 1.5)]
    rng = np.random.default_rng(5)
    for _ in range(4):
        T = make_transform(CAM_AXES, rng.normal([1.5, 0, 1.6], 0.3))
        T[:3, :3] = Rotation.from_euler("xyz", rng.normal(0, [0.05, 0.05, 0.3])).as_matrix() @ T[:3, :3]
        K0 = np.array([[rng.uniform(800, 1500), 0, 800.0], [0, rng.uniform(800, 1500), 450.0], [0, 0, 1]])
        rigs.append((net(K0), T))
    return rigs


@pytest.mark.parametrize("name,near", [("tiny", None), ("long", None), ("small", None), ("long", 1.0)])
def test_frustum_index_equals_the_plain_formulation(name, near, monkeypatch, index_path):
    """The index places every frustum point in the cell of ``frustum_points_ego``'s point,
    bit for bit, also where rays run exactly along cell borders (the cheap coordinates are
    redone exactly there; with every point redone, too)."""
    from superfusion.runtime import frustum
    from superfusion.runtime.config import preset
    from superfusion.runtime.frustum import frustum_index, frustum_points_ego

    if near is not None:  # every point counts as near a border: all of them take the exact path
        monkeypatch.setattr(frustum, "_NEAR", near)
    config = preset(name)
    on_border = 0
    for K, cam_to_ego in _rigs(config):
        fi = frustum_index(K, cam_to_ego, config)
        pts = frustum_points_ego(K, cam_to_ego, config).reshape(-1, 3)
        row, col = config.grid.cell_index(pts[:, :2])
        keep = (row >= 0) & (pts[:, 2] >= config.z_range[0]) & (pts[:, 2] < config.z_range[1])
        cell = row[keep] * config.grid.W + col[keep]
        order = np.argsort(cell, kind="stable")
        assert len(order) > 1000
        assert np.array_equal(fi.depth_index, np.flatnonzero(keep)[order])
        assert np.array_equal(fi.feature_index, fi.depth_index % (config.feature_size[0] * config.feature_size[1]))
        assert np.array_equal(fi.cell_map[cell[order]], np.searchsorted(fi.bounds, np.arange(len(order)), "right") - 1)
        c = (pts[:, 1] - config.grid.ymin) / config.grid.resolution
        on_border += int((c == np.floor(c)).sum())
    assert on_border > 100  # the centred rigs really put points on cell borders


def test_compiled_kernels_give_the_numpy_paths_inputs_on_simulated_frames(sim_small, monkeypatch):
    """Every network input of real reader frames (sweeps, float32 and float64 points) is the
    same array, dtype and bytes, whether runtime.kernels' compiled loops or numpy build it;
    SUPERFUSION_KERNELS=numpy switches them off."""
    from superfusion.datasets.nuscenes import NuScenesReader
    from superfusion.runtime import kernels
    from superfusion.runtime.config import preset
    from superfusion.runtime.inputs import network_inputs
    from superfusion.runtime.preprocess import camera_inputs, points_in_ego

    assert kernels.available()
    reader = NuScenesReader(sim_small)
    for name in ("long", "tiny"):
        config = preset(name)
        for tok in reader.sample_tokens()[:3]:
            f = reader.frame(tok, sweeps=2)
            image, K, _ = camera_inputs(f, config.image_size, config.image_crop)
            for pts in (points_in_ego(f), points_in_ego(f).astype(np.float64)):
                sample = [(image, K, f.calibration.cam_to_ego, pts)]
                monkeypatch.delenv(kernels.ENV, raising=False)
                fast = network_inputs(sample, config)
                monkeypatch.setenv(kernels.ENV, "numpy")
                assert not kernels.available()
                plain = network_inputs(sample, config)
                assert fast.keys() == plain.keys()
                for k in plain:
                    assert fast[k].dtype == plain[k].dtype and fast[k].shape == plain[k].shape, k
                    assert fast[k].tobytes() == plain[k].tobytes(), k
                assert len(plain["point_features"]) > 1000


def test_horizon_blur_touches_only_the_rows_above_the_far_end_of_the_map():
    """``ModelConfig.horizon_blur``: the network's image, through the one preprocessing path of
    training and inference, is blurred above the row of the ground 90 m ahead and left as it
    was below; 0 changes nothing, a negative sigma is refused by name, and it survives the
    config's round trip (so an exported model carries it to the runtime)."""
    import cv2

    from superfusion.runtime.config import ConfigError, ModelConfig, preset
    from superfusion.runtime.inputs import network_inputs
    from superfusion.runtime.preprocess import blur_above_ground_row, ground_row, network_image

    K0, T = _camera()
    rng = np.random.default_rng(3)
    source = cv2.resize(rng.integers(0, 256, (90, 160, 3), dtype=np.uint8), IMAGE_SIZE, interpolation=cv2.INTER_NEAREST)
    plain = preset("long")
    blurred = preset("long", horizon_blur=6.0)
    image, K = network_image(source, K0, plain.image_size, plain.image_crop)
    cut = int(np.ceil(ground_row(K, T, plain.x_range[1])))
    assert 5 < cut < plain.image_size[1] // 3  # the top of the long crop lies above the far end of the map
    points = np.zeros((0, 5), np.float32)
    a = network_inputs([(image, K, T, points)], plain)["image"][0]
    b = network_inputs([(image, K, T, points)], blurred)["image"][0]
    assert np.array_equal(a[:, cut:], b[:, cut:]) and not np.allclose(a[:, :cut], b[:, :cut])
    assert np.array_equal(b, normalize_image(blur_above_ground_row(image, K, T, 90.0, 6.0)))
    assert np.array_equal(b[:, :cut], normalize_image(cv2.GaussianBlur(image, (0, 0), 6.0))[:, :cut])
    assert blur_above_ground_row(image, K, T, 90.0, 0.0) is image
    assert ModelConfig.from_json(blurred.to_json()).horizon_blur == 6.0
    with pytest.raises(ConfigError, match="horizon_blur"):
        preset("long", horizon_blur=-1.0)
