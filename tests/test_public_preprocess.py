"""The public preprocessing (``preprocessing="public"``, runtime/public.py) gives the arrays
the authors' code computes, bit for bit: each of their steps is re-stated here plainly in
torch / numpy as their code runs it (their loops and float32 tensors), and compared on
random inputs built to hit the edge cases and on the real nuScenes frames of
../shared/real-nuscenes. The project's preprocessing is untouched by it."""
import os
from pathlib import Path

import numpy as np
import pytest
import torch

from superfusion.datasets.nuscenes import NuScenesReader, devkit_rotation, frame_options, pose_matrix
from superfusion.runtime import kernels, public
from superfusion.runtime.config import POINT_FEATURES, preset
from superfusion.runtime.frustum import FrustumCache, frustum_index
from superfusion.runtime.geometry import CAM_AXES, euler_to_rot, make_transform, quat_to_rot
from superfusion.runtime.inputs import network_inputs
from superfusion.runtime.pillars import batch_pillars, pillarize
from superfusion.runtime.preprocess import camera_inputs, network_image, normalize_image, sparse_depth_image

REPO = Path(__file__).resolve().parents[1]
REAL = Path(os.environ.get("SUPERFUSION_REAL_NUSCENES", REPO.parent / "shared" / "real-nuscenes"))
HAVE_REAL = (REAL / "v1.0-mini" / "sample.json").is_file()
T = torch.float32


@pytest.fixture(scope="module", autouse=True)
def one_thread():
    n = torch.get_num_threads()
    torch.set_num_threads(1)
    yield
    torch.set_num_threads(n)


# ---- their steps, re-stated -------------------------------------------------------------
def their_depth(points_ego, K_src, src_size, size, rot, trans, max_depth=100.0):
    """Their depth channel: float32 tensors, post_rot = diag(w / W0, h / H0) times the source
    intrinsics, points into the camera as (R^T (p - t)), a projection, rounded pixels; then
    their per-pixel loop, where every value is read from the depth image BEFORE any is
    written (the list is built first), so the last point on a pixel wins."""
    w, h = size
    post = torch.eye(3)
    post[:2, :2] = torch.Tensor([[w / src_size[0], 0], [0, h / src_size[1]]])
    cam_p = post @ torch.Tensor(K_src)
    pts = torch.Tensor(np.asarray(points_ego, np.float64)[:, :3].T)
    cam = torch.Tensor(rot).permute(1, 0).matmul(pts - torch.Tensor(trans).unsqueeze(1))
    img = cam_p.matmul(cam)
    img[:2] /= img[2:3]
    pix = np.round(img[:2].numpy()).astype(np.int32)  # their np.int32(np.round(...))
    inside = (pix[0] >= 0) & (pix[0] < w) & (pix[1] >= 0) & (pix[1] < h)
    kept = cam.T[torch.from_numpy(inside)].clone()
    pix = pix[:, inside]
    kept[:, 2] = max_depth - kept[:, 2]
    out = np.zeros((h, w))
    values = [max(out[pix[1, i], pix[0, i]], kept[i, 2]) for i in range(pix.shape[1])]
    out[pix[1], pix[0]] = values
    out[pix[1], pix[0]] = max_depth - out[pix[1], pix[0]]
    out[out < 0] = 0
    return out.astype(np.float32)


def their_frustum_cells(K_net, rot, trans, config, K_src=None, src_size=None):
    """Their create_frustum / get_geometry / voxel_pooling cell step for one camera, in
    float32 torch: without a source camera, the network image's K and no post transform."""
    w, h = config.image_size
    h_f, w_f = config.feature_size
    D = config.n_depth_bins
    ds = torch.arange(config.depth_min, config.depth_max, config.depth_step, dtype=torch.float)[:D]
    ds = ds.view(-1, 1, 1).expand(-1, h_f, w_f)
    xs = torch.linspace(0, w - 1, w_f, dtype=torch.float).view(1, 1, w_f).expand(D, h_f, w_f)
    ys = torch.linspace(0, h - 1, h_f, dtype=torch.float).view(1, h_f, 1).expand(D, h_f, w_f)
    frustum = torch.stack((xs, ys, ds), -1)
    post = torch.eye(3)
    if K_src is None:
        intrins = torch.Tensor(K_net)
    else:
        assert src_size is not None
        post[:2, :2] = torch.Tensor([[w / src_size[0], 0], [0, h / src_size[1]]])
        intrins = torch.Tensor(K_src)
    pts = torch.inverse(post).view(1, 1, 1, 3, 3).matmul(frustum.unsqueeze(-1))
    pts = torch.cat((pts[..., :2, :] * pts[..., 2:3, :], pts[..., 2:3, :]), -2)
    combine = torch.Tensor(rot).matmul(torch.inverse(intrins))
    geom = combine.view(1, 1, 1, 3, 3).matmul(pts).squeeze(-1) + torch.Tensor(trans).view(1, 1, 1, 3)
    grid = config.grid
    z0, z1 = config.z_range
    bounds = [(grid.xmin, grid.xmax, grid.resolution), (grid.ymin, grid.ymax, grid.resolution), (z0, z1, z1 - z0)]
    dx = torch.Tensor([b[2] for b in bounds])
    bx = torch.Tensor([b[0] + b[2] / 2.0 for b in bounds])
    nx = torch.LongTensor([(b[1] - b[0]) / b[2] for b in bounds])
    g = ((geom - (bx - dx / 2.0)) / dx).long().view(-1, 3)
    kept = ((g >= 0) & (g < nx)).all(dim=1)
    return geom.numpy(), torch.where(kept, g[:, 1] * int(nx[0]) + g[:, 0], -1).numpy()


def their_point_features(points, config, max_points):
    """Their LiDAR input and the per-point features their pillar encoder reads: pad or trim
    to ``max_points`` rows, the mask, voxels by ``.int()``, padded rows to index 0, counts
    and centroids by scatter sums over ALL rows (torch's scatter_add_, as the model's
    scatter functions do on a CPU), the 15 columns concatenated. Returns (features (M, 15),
    mask (M,), index (M,) in their x-major ravel)."""
    pts = np.asarray(points, np.float64)
    rows = np.pad(pts, [(0, max(0, max_points - len(pts))), (0, 0)])[:max_points].astype("float32")
    mask = np.ones(max_points, "float32")
    mask[len(pts):] = 0.0
    p, m = torch.from_numpy(rows)[None], torch.from_numpy(mask)[None]
    xyz = p[:, :, :3]
    grid = config.grid
    z0, z1 = config.z_range
    size = torch.Tensor(np.asarray([grid.resolution, grid.resolution, z1 - z0]))
    offset = torch.Tensor([grid.xmin, grid.ymin, z0])
    n_axis = torch.from_numpy(np.asarray([(grid.xmax - grid.xmin) / grid.resolution,
                                          (grid.ymax - grid.ymin) / grid.resolution, 1.0]).astype("int32"))
    coords = ((xyz - offset) / size).int()
    padded = (m < 1.0) | ((coords >= n_axis) | (coords < 0)).any(dim=-1)
    mult = torch.Tensor([float(n_axis[1] * n_axis[2]), float(n_axis[2]), 1.0])
    index = torch.where(padded, 0.0, (coords * mult).sum(dim=-1)).long()
    centres = (0.5 + coords.float()) * size + offset
    n_vox = int(n_axis.prod())
    valid = 1.0 - padded.float()

    def scatter_sum(src):
        idx = index.unsqueeze(-1).expand_as(src) if src.dim() == 3 else index
        return src.new_zeros(src.shape[:1] + (n_vox,) + src.shape[2:]).scatter_add_(1, idx, src)

    count = torch.gather(scatter_sum(valid), 1, index)
    centroid_v = scatter_sum(xyz) / scatter_sum(torch.ones_like(xyz)).clamp(min=1)
    centroid = torch.gather(centroid_v, 1, index.unsqueeze(-1).repeat(1, 1, 3))
    feats = torch.cat([p, count.unsqueeze(-1), xyz - centroid, centroid, xyz - centres], dim=-1)
    return feats[0].numpy(), valid[0].numpy(), index[0].numpy()


# ---- inputs ---------------------------------------------------------------------------------
def _camera(rng, size=(1600, 900)):
    """A front camera at 1.6 m with a random tilt and nuScenes-like intrinsics for ``size``."""
    w, h = size
    f = rng.uniform(0.75, 0.85) * w
    K = np.array([[f, 0, w / 2 + rng.uniform(-20, 20)], [0, f * rng.uniform(0.99, 1.01), h / 2 + rng.uniform(-20, 20)],
                  [0, 0, 1]])
    R = euler_to_rot(rng.uniform(-0.02, 0.02), rng.uniform(-0.03, 0.03), rng.uniform(-0.02, 0.02)) @ CAM_AXES
    return K, make_transform(R, [1.7 + rng.uniform(-0.1, 0.1), rng.uniform(-0.05, 0.05), 1.5 + rng.uniform(-0.1, 0.1)])


def _clouds(rng, n=30_000):
    """Points over and around the BEV grid (the strips just outside each edge included, and
    z down to -30 m, which truncation keeps), a few in the same spot, and sweeps' dt."""
    x = np.r_[rng.uniform(-20, 110, n), rng.uniform(-0.3, 0.3, 500), rng.uniform(89.7, 90.3, 500)]
    y = np.r_[rng.uniform(-20, 20, n), rng.uniform(-15.3, -14.7, 500), rng.uniform(14.7, 15.3, 500)]
    z = np.r_[rng.uniform(-35, 12, n), rng.uniform(-12, 12, 1000)]
    pts = np.c_[x, y, z, rng.integers(0, 256, len(x)), rng.choice([0.0, 0.05, 0.1], len(x))]
    same = np.tile([[10.2, 0.1, 0.5, 3, 0]], (40, 1))
    return np.r_[pts, same].astype(np.float32)


# ---- the depth channel ------------------------------------------------------------------
def test_depth_channel_last_point_wins_100_m_beyond_zero_behind():
    size = (64, 32)
    K = np.array([[40.0, 0, 32], [0, 40.0, 16], [0, 0, 1]])
    cam = make_transform(CAM_AXES, [0, 0, 0])  # ego x forward = camera z
    ahead = lambda d: [d, 0.0, 0.0]  # noqa: E731 - the centre pixel at depth d
    cases = {(10, 5, 20): 20.0, (20, 5): 5.0, (5, 120): 100.0, (120,): 100.0, (5, -3): 0.0, (100,): 100.0}
    for depths, want in cases.items():
        pts = np.array([ahead(d) for d in depths], np.float32)
        got = public.depth_image(pts, K, cam, size)
        assert got[16, 32] == np.float32(want), (depths, got[16, 32])
        assert got.sum() == np.float32(want)
        assert np.array_equal(got, their_depth(pts, K, (64, 32), size, cam[:3, :3], cam[:3, 3]))


@pytest.mark.parametrize("src", [(1600, 900), (480, 270)])
def test_depth_channel_equals_their_loop_on_random_points(src):
    rng = np.random.default_rng(src[0])
    size = (704, 256)
    K, cam = _camera(rng, src)
    pts = _clouds(rng, 40_000)
    pts = np.r_[pts, np.tile(pts[:3000], (2, 1)) + rng.normal(0, 0.01, (6000, 5)).astype(np.float32)]  # shared pixels
    behind = pts[:2000].copy()
    behind[:, 0] = -behind[:, 0] - 1.0  # behind the camera, some project into the image
    pts = np.r_[pts, behind]
    _, K_net = network_image(np.zeros((src[1], src[0], 3), np.uint8), K, size, preprocessing="public")
    got = public.depth_image(pts, K_net, cam, size)
    want = their_depth(pts, K, src, size, cam[:3, :3].astype(np.float32), cam[:3, 3].astype(np.float32))
    assert (want > 0).sum() > 5000 and (want == 100).any()
    assert np.array_equal(got, want)


# ---- the frustum ---------------------------------------------------------------------------
def test_linspace_is_torchs():
    for w, n in [(703, 176), (255, 64), (127, 16), (351, 44), (479, 120), (1599, 400), (7, 1), (63, 8)]:
        ours, theirs = public.linspace(0, w, n), torch.linspace(0, w, n, dtype=torch.float).numpy()
        assert np.array_equal(ours, theirs), (w, n, np.flatnonzero(ours != theirs))


@pytest.mark.parametrize("name", ["public", "tiny"])
def test_frustum_cells_are_their_voxel_pooling_cells(name):
    cfg = preset(name, "public")
    rng = np.random.default_rng(7)
    src = (1600, 900)
    K, cam = _camera(rng, src)
    _, K_net = network_image(np.zeros((src[1], src[0], 3), np.uint8), K, cfg.image_size, preprocessing="public")
    R, t = cam[:3, :3].astype(np.float32), cam[:3, 3].astype(np.float32)
    geom, cells = their_frustum_cells(K_net.astype(np.float32), R, t, cfg)
    assert np.array_equal(public.frustum_points(K_net, cam, cfg), geom)
    assert np.array_equal(public.frustum_cells(K_net, cam, cfg), cells)
    # with the source camera and their resize as the inverse image transform: their pipeline
    geom_src, cells_src = their_frustum_cells(None, R, t, cfg, K.astype(np.float32), src)
    assert np.array_equal(public.frustum_points(K_net, cam, cfg, src), geom_src)
    assert np.array_equal(public.frustum_cells(K_net, cam, cfg, src), cells_src)
    assert (cells_src >= 0).mean() > 0.2
    idx = frustum_index(K_net, cam, cfg, src)  # the contract: kept points sorted by cell, segments
    H, W = cfg.grid.shape
    kept = np.flatnonzero(cells_src >= 0)
    assert np.array_equal(np.sort(idx.depth_index), kept)
    cell_of = cells_src[idx.depth_index]
    assert (np.diff(cell_of) >= 0).all()
    assert np.array_equal(idx.feature_index, idx.depth_index % (cfg.feature_size[0] * cfg.feature_size[1]))
    per_cell = np.bincount(cell_of, minlength=H * W)
    full = idx.cell_map < idx.n_segments
    assert np.array_equal(per_cell[full], np.diff(idx.bounds)[idx.cell_map[full]]) and not per_cell[~full].any()
    assert np.array_equal(FrustumCache(cfg)(K_net, cam, src).depth_index, idx.depth_index)
    with pytest.raises(Exception, match="intrinsics"):  # K not the scaled intrinsics of that source size
        public.frustum_points(K_net, cam, cfg, (1280, 720))


# ---- the LiDAR input -------------------------------------------------------------------
@pytest.mark.parametrize("n", [0, 5_000, 33_000, 45_000])
def test_point_features_are_their_voxel_features(n):
    cfg = preset("tiny", "public", max_points=32_768)
    rng = np.random.default_rng(n)
    pts = _clouds(rng, 45_000)[:n]
    feats, cell = public.voxel_features(pts, cfg)
    want, mask, index = their_point_features(pts, cfg, cfg.max_points)
    assert feats.shape == (cfg.max_points, len(POINT_FEATURES) + 1) and feats.dtype == np.float32
    assert np.array_equal(feats[:, :15], want) and np.array_equal(feats[:, 15], mask)
    H, W = cfg.grid.shape
    assert np.array_equal(cell, np.where(mask > 0, (index % H) * W + index // H, 0))
    if n:
        assert 0 < mask.sum() < min(n, cfg.max_points)  # points outside the grid are padded


def test_the_networks_masked_mean_is_their_scatter_mean():
    """What the network does with the 16 columns (encode, times the mask, the mean over the
    pillar's rows) is their scatter mean over voxel indices, padding counted in (0, 0)."""
    cfg = preset("tiny", "public", max_points=8192)
    rng = np.random.default_rng(3)
    pts = _clouds(rng, 6000)
    pts[:50, :2] = [0.3, -14.8]  # some valid points in cell (0, 0)
    H, W = cfg.grid.shape
    idx = pillarize(pts, cfg)
    weight = rng.normal(size=(15, 8))  # a stand-in point encoder, in float64 on both sides
    enc = np.maximum(idx.features[:, :15] @ weight, 0) * idx.features[:, 15:]
    sums = np.add.reduceat(enc, idx.bounds[:-1], axis=0)
    mean = np.r_[sums / np.diff(idx.bounds)[:, None], np.zeros((1, 8))][idx.cell_map].reshape(H, W, 8)
    want, mask, index = their_point_features(pts, cfg, cfg.max_points)
    enc_t = torch.from_numpy(np.maximum(want.astype(np.float64) @ weight, 0) * mask[:, None])
    ix = torch.from_numpy(index)[:, None].expand_as(enc_t)
    s = torch.zeros(H * W, 8, dtype=torch.double).scatter_add_(0, ix, enc_t)
    c = torch.zeros(H * W, 8, dtype=torch.double).scatter_add_(0, ix, torch.ones_like(enc_t)).clamp(min=1)
    theirs = (s / c).numpy().reshape(W, H, 8).transpose(1, 0, 2)  # their grid is (x, y)
    assert np.abs(mean - theirs).max() < 1e-9
    first = slice(idx.bounds[idx.cell_map[0]], idx.bounds[idx.cell_map[0] + 1])  # the pillar of cell (0, 0)
    assert (idx.features[first, 15] == 0).sum() == (idx.features[:, 15] == 0).sum() > 8192 - len(pts)
    assert (idx.features[first, 15] == 1).sum() > 0


def test_batching_and_the_compiled_kernels_keep_out(monkeypatch):
    cfg = preset("tiny", "public", max_points=4096)
    monkeypatch.setattr(kernels, "compiled", lambda: (_ for _ in ()).throw(AssertionError("compiled path taken")))
    rng = np.random.default_rng(5)
    a, b = pillarize(_clouds(rng, 3000), cfg), pillarize(_clouds(rng, 5000), cfg)
    batch = batch_pillars([a, b])
    assert batch.features.shape == (2 * 4096, 16) and batch.n_pillars == a.n_pillars + b.n_pillars
    assert np.array_equal(batch.features[4096:], b.features)
    assert np.array_equal(batch.bounds[a.n_pillars:] - 4096, b.bounds)
    H, W = cfg.grid.shape
    second = batch.cell_map[H * W:]
    assert np.array_equal(np.where(second < batch.n_pillars, second - a.n_pillars, b.n_pillars), b.cell_map)
    K, cam = _camera(rng, (320, 180))
    image = rng.integers(0, 256, (180, 320, 3), dtype=np.uint8)
    img, K_net = network_image(image, K, cfg.image_size, preprocessing="public")
    out = network_inputs([(img, K_net, cam, _clouds(rng, 3000), (320, 180))] * 2, cfg)
    assert out["point_features"].shape == (2 * 4096, 16) and out["sparse_depth"].shape == (2, 1, 64, 128)


# ---- the image -------------------------------------------------------------------------------
def test_image_is_pillows_bicubic_resize_with_their_intrinsics():
    from PIL import Image

    rng = np.random.default_rng(9)
    image = rng.integers(0, 256, (270, 480, 3), dtype=np.uint8)
    K = np.array([[400.0, 0, 241.3], [0, 401.2, 133.9], [0, 0, 1]])
    img, K_net = network_image(image, K, (704, 256), preprocessing="public")
    assert np.array_equal(img, np.asarray(Image.fromarray(image).resize((704, 256))))
    post = torch.eye(3)
    post[:2, :2] = torch.Tensor([[704 / 480, 0], [0, 256 / 270]])
    assert np.array_equal(K_net.astype(np.float32), (post @ torch.Tensor(K)).numpy())
    with pytest.raises(Exception, match="image_crop"):
        network_image(image, K, (704, 256), (0.2, 1.0), preprocessing="public")


# ---- the project's preprocessing is unchanged ------------------------------------------------
def test_project_preprocessing_never_calls_the_public_module(sim_small, monkeypatch):
    cfg = preset("tiny")
    reader = NuScenesReader(sim_small, "v1.0-mini")
    tok = reader.sample_tokens()[2]
    before = reader.frame(tok, sweeps=2)
    for name in ("network_image", "depth_image", "frustum_cells", "voxel_features", "scaled_intrinsics"):
        monkeypatch.setattr(public, name, lambda *a, **k: (_ for _ in ()).throw(AssertionError("public path taken")))
    frame = reader.frame(tok, sweeps=2, **frame_options(cfg))
    assert np.array_equal(frame.points, before.points)
    assert np.array_equal(frame.calibration.cam_to_ego, before.calibration.cam_to_ego)
    img, K, depth = camera_inputs(frame, cfg.image_size, cfg.image_crop)
    out = network_inputs([(img, K, frame.calibration.cam_to_ego, frame.points, (480, 270))], cfg)
    assert np.array_equal(out["sparse_depth"][0, 0], depth)
    assert np.array_equal(out["sparse_depth"][0, 0], sparse_depth_image(frame.points, K, frame.calibration.cam_to_ego,
                                                                       cfg.image_size))
    assert np.array_equal(out["frustum_depth_index"], frustum_index(K, frame.calibration.cam_to_ego, cfg).depth_index)
    assert np.array_equal(out["point_features"], pillarize(frame.points, cfg).features)
    assert out["point_features"].shape[1] == 15


def test_public_reader_mode_on_simulated_sweeps(sim_small):
    cfg = preset("public")
    reader = NuScenesReader(sim_small, "v1.0-mini")
    tok = reader.sample_tokens()[3]
    ours = reader.frame(tok, sweeps=2, min_distance=2.2)
    theirs = reader.frame(tok, sweeps=2, **frame_options(cfg))
    recs = reader.lidar_sweeps(tok, 2)
    dts = sorted({1e-6 * recs[0]["timestamp"] - 1e-6 * r["timestamp"] for r in recs})
    assert np.array_equal(np.unique(theirs.points[:, 4]), np.array(dts, np.float32))  # their float64 steps
    for rec in recs:  # the 2.2 m box in each sweep's own sensor frame
        raw = np.fromfile(reader.path(rec), np.float32).reshape(-1, 5)
        keep = ~((np.abs(raw[:, 0]) < 2.2) & (np.abs(raw[:, 1]) < 2.2))
        dt = np.float32(1e-6 * recs[0]["timestamp"] - 1e-6 * rec["timestamp"])
        assert (theirs.points[:, 4] == dt).sum() == keep.sum()
    assert np.abs(theirs.points[:, :4] - ours.points[:, :4]).max() < 1e-4  # the devkit's steps: last bits only
    cam = reader.key_sample_data(tok, "CAM_FRONT")
    calib = reader.get("calibrated_sensor", cam["calibrated_sensor_token"])
    assert np.abs(theirs.calibration.cam_to_ego - pose_matrix(calib)).max() < 1e-12  # no ego motion folded in
    for rec in reader.table("calibrated_sensor") + reader.table("ego_pose"):
        R = devkit_rotation(rec["rotation"])
        assert np.abs(R - quat_to_rot(rec["rotation"])).max() < 1e-14


# ---- real nuScenes frames -------------------------------------------------------------------
@pytest.mark.skipif(not HAVE_REAL, reason=f"no real nuScenes extract at {REAL}")
def test_real_frames_give_their_arrays():
    from PIL import Image

    cfg = preset("public")
    reader = NuScenesReader(REAL, "v1.0-mini")
    for tok in reader.sample_tokens()[::19]:
        frame = reader.frame(tok, sweeps=2, skip_missing_sweeps=True, **frame_options(cfg))
        cam = reader.key_sample_data(tok, "CAM_FRONT")
        assert np.array_equal(frame.image, np.asarray(Image.open(reader.path(cam)).convert("RGB")))  # decode
        calib = reader.get("calibrated_sensor", cam["calibrated_sensor_token"])
        K_src, src = np.asarray(calib["camera_intrinsic"]), (1600, 900)
        img, K, depth = camera_inputs(frame, cfg.image_size, preprocessing="public")
        assert np.array_equal(img, np.asarray(Image.open(reader.path(cam)).resize((704, 256))))
        rot = torch.Tensor(devkit_rotation(calib["rotation"])).numpy()  # pyquaternion's steps
        trans = torch.Tensor(calib["translation"]).numpy()
        assert np.array_equal(frame.calibration.cam_to_ego[:3, :3].astype(np.float32), rot)
        assert np.array_equal(depth, their_depth(frame.points, K_src, src, cfg.image_size, rot, trans))
        assert (depth > 0).sum() > 1000
        feats, cell = public.voxel_features(frame.points, cfg)
        want, mask, _ = their_point_features(frame.points, cfg, 81920)
        assert np.array_equal(feats[:, :15], want) and np.array_equal(feats[:, 15], mask)
        _, cells = their_frustum_cells(None, rot, trans, cfg, K_src.astype(np.float32), src)
        arrays = network_inputs([(img, K, frame.calibration.cam_to_ego, frame.points, src)], cfg)
        assert np.array_equal(np.sort(arrays["frustum_depth_index"]), np.flatnonzero(cells >= 0))
        assert np.array_equal(arrays["image"][0], normalize_image(img))
        assert arrays["point_features"].shape == (81920, 16)
