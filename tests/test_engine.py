"""The torch-free ONNX engine on an exported tiny model: config from metadata, raw
frames of any size, parity with torch through the same preprocessing, thread-independence."""
import numpy as np
import pytest
import torch

from superfusion.export.toy import toy_sample
from superfusion.runtime.engine import Engine
from superfusion.runtime.errors import ModelError
from superfusion.runtime.preprocess import resize_image, resize_intrinsics
from superfusion.runtime.types import Calibration, Frame


def _frame(cfg, seed=1, scale=2):
    """A toy frame at ``scale`` times the network input size (the engine must resize)."""
    s = toy_sample(cfg, seed)
    w, h = cfg.image_size
    big = (w * scale, h * scale)
    K = resize_intrinsics(s.K, (w, h), big)
    return Frame(resize_image(s.image, big), s.points, Calibration(K, s.cam_to_ego, np.eye(4), big),
                 points_frame="ego", token=f"toy-{seed}")


def test_engine_rebuilds_config_and_shapes_from_the_file(tiny_onnx):
    model, path = tiny_onnx
    eng = Engine(path, threads=2)
    assert eng.config == model.cfg
    assert eng.metadata["superfusion.training_data"].startswith("none")
    out, timings = eng.infer(_frame(eng.config))
    H, W = eng.config.bev_shape
    assert out["semantic"].shape == (4, H, W) and out["embedding"].shape == (16, H, W)
    assert out["direction"].shape == (37, H, W)
    assert set(timings) == {"preprocess", "inference"}
    assert len(eng.sha256) == 64


def test_engine_matches_torch_and_is_thread_independent(tiny_onnx):
    model, path = tiny_onnx
    frames = [_frame(model.cfg, seed) for seed in (1, 2, 3)]  # three calibrations (toy camera jitter)
    frames.append(Frame(frames[0].image, np.zeros((0, 5), np.float32), frames[0].calibration, points_frame="ego"))
    e1, e2 = Engine(path, threads=1), Engine(path, threads=2)
    for f in frames:
        feed = e2.prepare(f)
        a, b = e1.run(feed), e2.run(feed)
        assert all(np.array_equal(a[k], b[k]) for k in a)
        with torch.no_grad():
            ref = model(**{k: torch.from_numpy(v) for k, v in feed.items()})
        for k in ("semantic", "embedding", "direction"):
            assert np.abs(b[k] - ref[k].numpy()).max() <= 1e-4
        agree = (b["semantic"].argmax(1) == ref["semantic"].numpy().argmax(1)).mean()
        assert agree >= 0.999


def test_lidar_frame_points_are_moved_to_ego(tiny_onnx):
    _, path = tiny_onnx
    eng = Engine(path)
    f = _frame(eng.config)
    lidar_to_ego = np.array([[0, 1, 0, 0.9], [-1, 0, 0, 0], [0, 0, 1, 1.8], [0, 0, 0, 1.0]])
    pts = f.points.copy()
    pts[:, :3] = (pts[:, :3] - lidar_to_ego[:3, 3]) @ lidar_to_ego[:3, :3]  # ego -> lidar
    g = Frame(f.image, pts, Calibration(f.calibration.intrinsics, f.calibration.cam_to_ego, lidar_to_ego,
                                        f.calibration.image_size), points_frame="lidar")
    a, b = eng.prepare(f), eng.prepare(g)
    assert np.allclose(a["point_features"], b["point_features"], atol=1e-4)


def test_engine_errors_name_the_problem(tmp_path, onnx_model):
    with pytest.raises(ModelError, match="no such file"):
        Engine(tmp_path / "missing.onnx")
    import onnx
    from onnx import TensorProto, helper

    g = helper.make_graph([helper.make_node("Identity", ["x"], ["semantic"])], "g",
                          [helper.make_tensor_value_info("x", TensorProto.FLOAT, [1])],
                          [helper.make_tensor_value_info("semantic", TensorProto.FLOAT, [1])])
    onnx.save(onnx_model(g), tmp_path / "plain.onnx")
    with pytest.raises(ModelError, match="superfusion.config"):
        Engine(tmp_path / "plain.onnx")
    (tmp_path / "junk.onnx").write_bytes(b"not a model")
    with pytest.raises(ModelError, match="cannot load"):
        Engine(tmp_path / "junk.onnx")


def test_optimised_model_cache_is_written_then_reused(tiny_onnx, tmp_path):
    _, path = tiny_onnx
    cache = tmp_path / "cache" / "tiny.opt.onnx"
    first = Engine(path, optimized_cache=cache)
    assert cache.is_file()
    second = Engine(path, optimized_cache=cache)  # loads the saved optimised graph
    assert second.config == first.config and second.sha256 == first.sha256
    feed = first.prepare(_frame(first.config))
    a, b = first.run(feed), second.run(feed)
    assert all(np.array_equal(a[k], b[k]) for k in a)


def test_kernels_import_none_of_the_preprocessing_and_warm_compiles_them():
    """runtime.kernels is imported by the preprocessing (pillars, frustum, preprocess): it
    must import none of it back (it imports no project module at all); the warm-up that
    preprocesses a synthetic frame lives in the engine."""
    import ast
    from pathlib import Path

    from superfusion.runtime import kernels
    from superfusion.runtime.engine import warm_kernels

    tree = ast.parse(Path(kernels.__file__).read_text(encoding="utf-8"))
    local = [n.module for n in ast.walk(tree) if isinstance(n, ast.ImportFrom) and (n.level or 0) > 0]
    absolute = [a.name for n in ast.walk(tree) if isinstance(n, ast.Import) for a in n.names]
    absolute += [n.module or "" for n in ast.walk(tree) if isinstance(n, ast.ImportFrom) and not n.level]
    assert local == [] and not [m for m in absolute if m.startswith("superfusion")]
    warm_kernels()
    assert kernels._COMPILED is not None  # (the test install has numba)


def test_a_model_trained_with_horizon_blur_is_served_with_it(tiny_onnx, tmp_path):
    """``horizon_blur`` travels in the exported file's config, and the engine's image input is
    then blurred above the far end of the map and equal below it to a plain model's."""
    from superfusion.export.model import build_model
    from superfusion.export.onnx_export import export_onnx
    from superfusion.runtime.config import preset
    from superfusion.runtime.preprocess import ground_row, network_image

    _, plain_path = tiny_onnx
    torch.manual_seed(0)
    path = tmp_path / "blur.onnx"
    export_onnx(build_model(preset("tiny", horizon_blur=3.0)).eval(), path)
    plain, blurred = Engine(plain_path), Engine(path)
    assert blurred.config.horizon_blur == 3.0 and plain.config.horizon_blur == 0.0
    f = _frame(plain.config)
    a, b = plain.prepare(f)["image"][0], blurred.prepare(f)["image"][0]
    cfg = plain.config
    _, K = network_image(f.image, f.calibration.intrinsics, cfg.image_size, cfg.image_crop)
    cut = int(np.ceil(ground_row(K, f.calibration.cam_to_ego, cfg.x_range[1])))
    assert 0 < cut < cfg.image_size[1]
    assert np.array_equal(a[:, cut:], b[:, cut:]) and not np.allclose(a[:, :cut], b[:, :cut])
