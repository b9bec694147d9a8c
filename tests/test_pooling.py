"""The BEV and pillar pooling: exact against a naive scatter-add, and exact and
deterministic in onnxruntime with several intra-op threads (no reducing scatter)."""
import numpy as np
import pytest
import torch

from superfusion.export.onnx_export import OPSET
from superfusion.export.pooling import LiftSplat, PillarMean, lift_splat, pillar_mean
from superfusion.export.toy import toy_camera
from superfusion.runtime.config import POINT_FEATURES, preset
from superfusion.runtime.errors import CalibrationError, InputError
from superfusion.runtime.frustum import FrustumCache, batch_frustum, frustum_index, frustum_points_ego
from superfusion.runtime.pillars import batch_pillars, pillarize

onnx = pytest.importorskip("onnx")
ort = pytest.importorskip("onnxruntime")


def _naive_lift(depth, context, fi, H, W):
    """float64 np.add.at reference: sum of depth x context per BEV cell."""
    B, C = context.shape[:2]
    d = depth.reshape(-1).astype(np.float64)[fi.depth_index]
    f = context.transpose(0, 2, 3, 1).reshape(-1, C).astype(np.float64)[fi.feature_index]
    seg_of_row = np.repeat(np.arange(fi.n_segments), np.diff(fi.bounds))
    cell_of_seg = np.empty(fi.n_segments, np.int64)
    filled = fi.cell_map < fi.n_segments
    cell_of_seg[fi.cell_map[filled]] = np.flatnonzero(filled)
    out = np.zeros((B * H * W, C))
    np.add.at(out, cell_of_seg[seg_of_row], d[:, None] * f)
    return out.reshape(B, H, W, C).transpose(0, 3, 1, 2)


def _calibrations(cfg):
    rng = np.random.default_rng(3)
    return [toy_camera(cfg)] + [toy_camera(cfg, rng) for _ in range(2)]


def _random_points(n, rng):
    return np.c_[rng.uniform(-5, 95, n), rng.uniform(-18, 18, n), rng.uniform(-1, 3, n),
                 rng.random(n), rng.uniform(0, 0.1, n)].astype(np.float32)


def test_frustum_index_is_sorted_and_covers_each_cell_once():
    cfg = preset("small")
    K, T = toy_camera(cfg)
    fi = frustum_index(K, T, cfg)
    H, W = cfg.bev_shape
    assert fi.bounds[0] == 0 and fi.bounds[-1] == fi.n_points and np.all(np.diff(fi.bounds) > 0)
    assert fi.cell_map.shape == (H * W,) and fi.cell_map.max() == fi.n_segments
    filled = np.flatnonzero(fi.cell_map < fi.n_segments)
    assert len(filled) == fi.n_segments  # each segment is read by exactly one cell
    # every kept frustum point really lies in the cell its segment is assigned to
    pts = frustum_points_ego(K, T, cfg).reshape(-1, 3)[fi.depth_index]
    row, col = cfg.grid.cell_index(pts[:, :2])
    seg = np.repeat(np.arange(fi.n_segments), np.diff(fi.bounds))
    assert np.array_equal(fi.cell_map[row * W + col], seg)
    hw = cfg.feature_size[0] * cfg.feature_size[1]
    assert np.array_equal(fi.feature_index, fi.depth_index % hw)


def test_frustum_points_project_back_to_their_pixel_and_depth():
    from superfusion.runtime.preprocess import project_to_image

    cfg = preset("tiny")
    K, T = toy_camera(cfg, np.random.default_rng(5))
    pts = frustum_points_ego(K, T, cfg)  # (D, h_f, w_f, 3)
    s = cfg.feature_stride
    uv, depth = project_to_image(pts.reshape(-1, 3), K, T)
    D, (hf, wf) = cfg.n_depth_bins, cfg.feature_size
    k, v, u = np.unravel_index(np.arange(D * hf * wf), (D, hf, wf))
    assert np.allclose(uv[:, 0], u * s + (s - 1) / 2) and np.allclose(uv[:, 1], v * s + (s - 1) / 2)
    assert np.allclose(depth, cfg.depth_min + (k + 0.5) * cfg.depth_step)  # bin centres, metres


def test_frustum_rejects_singular_intrinsics_and_caches():
    cfg = preset("tiny")
    K, T = toy_camera(cfg)
    with pytest.raises(CalibrationError, match="intrinsics"):
        frustum_index(np.zeros((3, 3)), T, cfg)
    cache = FrustumCache(cfg, maxsize=2)
    a = cache(K, T)
    assert cache(K, T) is a
    K2 = K.copy()
    K2[0, 0] *= 1.1
    assert cache(K2, T) is not a


def test_lift_splat_equals_naive_scatter_add_for_a_batch_of_rigs():
    cfg = preset("tiny")
    H, W = cfg.bev_shape
    D, (hf, wf), C = cfg.n_depth_bins, cfg.feature_size, 5
    fis = [frustum_index(K, T, cfg) for K, T in _calibrations(cfg)]
    fb = batch_frustum(fis, cfg)
    rng = np.random.default_rng(0)
    depth = rng.random((3, D, hf, wf)).astype(np.float32)
    ctx = rng.normal(size=(3, C, hf, wf)).astype(np.float32)
    t = {k: torch.from_numpy(v) for k, v in fb.arrays().items()}
    got = lift_splat(torch.from_numpy(depth), torch.from_numpy(ctx), t["frustum_depth_index"],
                     t["frustum_feature_index"], t["frustum_bounds"], t["frustum_cell_map"], H, W).numpy()
    assert np.abs(got - _naive_lift(depth, ctx, fb, H, W)).max() < 1e-5
    # the batch is the per-sample pooling stacked
    for b, fi in enumerate(fis):
        one = _naive_lift(depth[b:b + 1], ctx[b:b + 1], fi, H, W)
        assert np.abs(got[b:b + 1] - one).max() < 1e-5


def test_pillarize_features_and_filters():
    cfg = preset("tiny")
    pts = np.array([[10.2, 0.3, 0.0, 0.5, 0.0], [10.8, 0.9, 1.0, 0.7, 0.05],  # same 1 m cell
                    [50.5, -3.5, 0.2, 0.1, 0.0],
                    [1.0, 0.5, 0.0, 0.0, 0.0],  # within 2.2 m of the ego: dropped
                    [95.0, 0.0, 0.0, 0.0, 0.0], [20.0, 0.0, 12.0, 0.0, 0.0]], np.float32)  # outside
    pi = pillarize(pts, cfg)
    assert pi.n_points == 3 and pi.n_pillars == 2 and pi.features.shape == (3, len(POINT_FEATURES))
    f = {name: pi.features[:, i] for i, name in enumerate(POINT_FEATURES)}
    # sorted by cell, row-major: y = -3.5 (row 11) comes before y = 0.3 / 0.9 (row 15)
    assert np.allclose(f["x"], [50.5, 10.2, 10.8]) and np.allclose(f["count"], [1, 2, 2])
    assert np.allclose(f["x_mean"][1:], 10.5) and np.allclose(f["dx_mean"][1:], [-0.3, 0.3], atol=1e-5)
    assert np.allclose(f["dx_centre"][1:], [-0.3, 0.3], atol=1e-5)  # cell centre x = 10.5
    assert np.allclose(f["dz_centre"], f["z"])  # z centre of [-10, 10) is 0
    H, W = cfg.bev_shape
    row, col = cfg.grid.cell_index(np.array([[10.2, 0.3]]))
    assert pi.cell_map[row[0] * W + col[0]] == 1
    assert (pi.cell_map == pi.n_pillars).sum() == H * W - 2
    empty = pillarize(np.zeros((0, 5), np.float32), cfg)
    assert empty.n_points == 0 and list(empty.bounds) == [0] and np.all(empty.cell_map == 0)
    with pytest.raises(InputError, match="points"):
        pillarize(np.zeros((4, 3)), cfg)


def test_pillar_mean_equals_naive_mean_per_cell():
    cfg = preset("tiny")
    H, W = cfg.bev_shape
    rng = np.random.default_rng(1)
    items = [pillarize(_random_points(n, rng), cfg) for n in (500, 0, 3000)]
    pb = batch_pillars(items)
    feats = torch.from_numpy(pb.features)
    got = pillar_mean(feats, torch.from_numpy(pb.bounds), torch.from_numpy(pb.cell_map), 3, H, W).numpy()
    ref = np.zeros((3 * H * W, feats.shape[1]))
    cnt = np.zeros(3 * H * W)
    seg = np.repeat(np.arange(pb.n_pillars), np.diff(pb.bounds))
    cell_of_seg = np.empty(pb.n_pillars, np.int64)
    filled = pb.cell_map < pb.n_pillars
    cell_of_seg[pb.cell_map[filled]] = np.flatnonzero(filled)
    np.add.at(ref, cell_of_seg[seg], pb.features.astype(np.float64))
    np.add.at(cnt, cell_of_seg[seg], 1)
    ref = (ref / np.maximum(cnt, 1)[:, None]).reshape(3, H, W, -1).transpose(0, 3, 1, 2)
    assert np.abs(got - ref).max() < 1e-4
    assert np.all(got[1] == 0)  # the frame without points


def _export(module, args, names, dynamic, path):
    torch.onnx.export(module, args, str(path), input_names=names, opset_version=OPSET,
                      dynamic_shapes=dynamic, dynamo=True, verbose=False)
    model = onnx.load(str(path))
    onnx.checker.check_model(model)
    return model


def _assert_no_reducing_scatter(model):
    for node in model.graph.node:
        if node.op_type in ("ScatterND", "ScatterElements", "Scatter"):
            attrs = {a.name: a for a in node.attribute}
            red = attrs.get("reduction")
            assert red is None or red.s in (b"", b"none"), f"{node.op_type} with reduction {red.s!r}"


def _session(path, threads):
    so = ort.SessionOptions()
    so.intra_op_num_threads = threads
    return ort.InferenceSession(str(path), so, providers=["CPUExecutionProvider"])


def test_lift_splat_onnx_is_exact_and_deterministic_with_two_threads(tmp_path):
    cfg = preset("small")
    H, W = cfg.bev_shape
    D, (hf, wf), C = cfg.n_depth_bins, cfg.feature_size, cfg.context_channels
    cals = _calibrations(cfg)
    fi0 = frustum_index(*cals[0], cfg)
    rng = np.random.default_rng(0)
    depth = torch.from_numpy(rng.random((1, D, hf, wf)).astype(np.float32)).softmax(1)
    ctx = torch.from_numpy(rng.normal(size=(1, C, hf, wf)).astype(np.float32))
    names = ["depth", "context", "depth_index", "feature_index", "bounds", "cell_map"]
    M, U1 = torch.export.Dim("M"), torch.export.Dim("U1")
    dyn = {"depth": None, "context": None, "depth_index": {0: M}, "feature_index": {0: M},
           "bounds": {0: U1}, "cell_map": None}
    args = (depth, ctx, *(torch.from_numpy(a) for a in fi0.arrays().values()))
    model = _export(LiftSplat(H, W), args, names, dyn, tmp_path / "lift.onnx")
    _assert_no_reducing_scatter(model)
    ops = {n.op_type for n in model.graph.node}
    assert not ops & {"ScatterND", "ScatterElements"} and "CumSum" in ops
    for threads in (1, 2):
        sess = _session(tmp_path / "lift.onnx", threads)
        for K, T in cals:  # one graph, any rig: M and U change with the calibration
            fi = frustum_index(K, T, cfg)
            feed = dict(zip(names, [depth.numpy(), ctx.numpy(), *fi.arrays().values()]))
            runs = [sess.run(None, feed)[0] for _ in range(4)]
            assert all(np.array_equal(runs[0], r) for r in runs[1:]), "runs differ bit-wise"
            ref = lift_splat(depth, ctx, *(torch.from_numpy(a) for a in fi.arrays().values()), H, W).numpy()
            assert np.abs(runs[0] - ref).max() <= 1e-4
            assert np.abs(runs[0] - _naive_lift(depth.numpy(), ctx.numpy(), fi, H, W)).max() <= 1e-4
    # a camera looking backwards sees no BEV cell: M = U = 0, an all-zero camera BEV
    K, T = cals[0]
    back = T.copy()
    back[:3, :3] = np.diag([-1.0, -1.0, 1.0]) @ T[:3, :3]
    fi = frustum_index(K, back, cfg)
    assert fi.n_points == 0 and fi.n_segments == 0
    feed = dict(zip(names, [depth.numpy(), ctx.numpy(), *fi.arrays().values()]))
    assert np.all(_session(tmp_path / "lift.onnx", 2).run(None, feed)[0] == 0)


@pytest.fixture(scope="module")
def pillar_onnx(tmp_path_factory):
    cfg = preset("small")
    H, W = cfg.bev_shape
    ex = pillarize(_random_points(50, np.random.default_rng(9)), cfg)
    N, P1 = torch.export.Dim("N"), torch.export.Dim("P1")
    names = ["point_features", "bounds", "cell_map"]
    args = tuple(torch.from_numpy(a) for a in ex.arrays().values())
    path = tmp_path_factory.mktemp("pillar") / "pillar.onnx"
    model = _export(PillarMean(H, W), args, names, {"point_features": {0: N}, "bounds": {0: P1}, "cell_map": None}, path)
    return cfg, path, model, names


@pytest.mark.parametrize("n_points", [0, 1, 1000, 100_000])
def test_pillar_mean_onnx_is_exact_and_deterministic_with_two_threads(pillar_onnx, n_points):
    cfg, path, model, names = pillar_onnx
    H, W = cfg.bev_shape
    rng = np.random.default_rng(n_points)
    _assert_no_reducing_scatter(model)
    assert not {n.op_type for n in model.graph.node} & {"ScatterND", "ScatterElements"}
    pi = pillarize(_random_points(n_points, rng), cfg)
    feed = dict(zip(names, pi.arrays().values()))
    ref = PillarMean(H, W)(*(torch.from_numpy(a) for a in pi.arrays().values())).numpy()
    sess = _session(path, 2)
    runs = [sess.run(None, feed)[0] for _ in range(4)]
    assert all(np.array_equal(runs[0], r) for r in runs[1:])
    assert np.abs(runs[0] - ref).max() <= 1e-4
    if n_points == 0:
        assert np.all(runs[0] == 0)


def test_float64_prefix_is_exact_on_a_paper_sized_frustum():
    """~500k+ frustum rows (the paper's 64x176 features x 88 bins): a float32 prefix sum
    would drift by ~1e-4..1e-3 here; the float64 one stays at float32 rounding."""
    cfg = preset("paper")
    H, W = cfg.bev_shape
    K, T = toy_camera(cfg)
    fi = frustum_index(K, T, cfg)
    assert fi.n_points > 300_000
    D, (hf, wf), C = cfg.n_depth_bins, cfg.feature_size, 4
    rng = np.random.default_rng(2)
    depth = rng.random((1, D, hf, wf)).astype(np.float32)
    ctx = (rng.random((1, C, hf, wf)) + 1.0).astype(np.float32)  # positive: the prefix grows large
    t = [torch.from_numpy(a) for a in fi.arrays().values()]
    got = lift_splat(torch.from_numpy(depth), torch.from_numpy(ctx), *t, H, W).numpy()
    ref = _naive_lift(depth, ctx, fi, H, W)
    assert np.abs(got - ref).max() <= 1e-5 * max(1.0, np.abs(ref).max())
