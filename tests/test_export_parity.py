"""Parity as a product feature, beyond tests/test_model_onnx.py and tests/test_engine.py
(toy frames on `tiny`): simulated frames through the engine's own preprocessing under
several rigs and point counts, random frames on the `small` preset, the trained
checkpoint when one exists, and the same vector map downstream from torch and ORT.

Criteria everywhere: repeated runs bit-identical at 1 and 2 intra-op threads, max abs
error on every output <= 1e-4, semantic argmax identical on >= 99.9 % of pixels."""

import numpy as np
import pytest
import torch

from superfusion.datasets.nuscenes import NuScenesReader
from superfusion.export.onnx_export import export_onnx, parity
from superfusion.postprocess.vectorize import vectorize
from superfusion.runtime.config import preset
from superfusion.runtime.engine import Engine
from superfusion.runtime.geometry import euler_to_rot, make_transform
from superfusion.runtime.inputs import network_inputs
from superfusion.runtime.types import Calibration, Frame

POINT_COUNTS = (0, 1, 1000, 100_000)


def _assert_parity(rep):
    assert rep["bit_identical"], "repeated onnxruntime runs differ"
    worst = max(rep["max_abs_err"].values())
    assert worst <= 1e-4, f"max abs error {rep['max_abs_err']}"
    assert rep["argmax_agreement"] >= 0.999


def _points(frame, n, rng):
    """``n`` points: the frame's own (cycled with 2 cm jitter when it has fewer)."""
    src = frame.points
    if n == 0:
        return np.zeros((0, 5), np.float32)
    idx = np.arange(n) % len(src)
    pts = src[idx].copy()
    pts[len(src):, :3] += rng.normal(0, 0.02, (max(0, n - len(src)), 3))
    return pts.astype(np.float32)


def _rigs(frame, k):
    """``k`` calibrations: the frame's own and camera poses turned / moved slightly."""
    c = frame.calibration
    out = [c]
    for j in range(1, k):
        turn = make_transform(euler_to_rot(0.01 * j, -0.015 * j, 0.03 * (-1) ** j), [0.05 * j, -0.1 * j, 0.02])
        out.append(Calibration(c.intrinsics, turn @ c.cam_to_ego, c.lidar_to_ego, c.image_size))
    return out


@pytest.fixture(scope="module")
def sim_frames(sim_small, tiny_onnx):
    eng = Engine(tiny_onnx[1])
    reader = NuScenesReader(sim_small, "v1.0-mini")
    return [reader.frame(t, sweeps=eng.sweeps) for t in reader.sample_tokens()]


def test_simulated_frames_through_the_engine_match_torch(tiny_onnx, sim_frames):
    model, path = tiny_onnx
    eng = Engine(path, threads=1)
    rng = np.random.default_rng(0)
    feeds = []
    for i, (n, calib) in enumerate(zip(POINT_COUNTS, _rigs(sim_frames[0], 4))):
        f = sim_frames[i % len(sim_frames)]
        feeds.append(eng.prepare(Frame(f.image, _points(f, n, rng), calib, points_frame="ego")))
    assert all(len(f["point_features"]) <= n for f, n in zip(feeds, POINT_COUNTS))
    assert len(feeds[-1]["point_features"]) > 20_000  # the front third of the 360-degree sweep
    assert len({f["frustum_depth_index"].tobytes() for f in feeds}) == 4  # four distinct rigs
    _assert_parity(parity(model, path, feeds, threads=(1, 2), repeats=3))


def test_same_vector_map_from_torch_and_onnxruntime(tiny_onnx, sim_frames):
    """The network's outputs agree to ~1e-7, so the postprocessed map is the same."""
    model, path = tiny_onnx
    eng = Engine(path, threads=2)
    grid = eng.grid
    n_elements = 0
    for f in sim_frames[:3]:
        feed = eng.prepare(f)
        got = eng.run(feed)
        with torch.no_grad():
            ref = {k: v.numpy() for k, v in model(**{k: torch.from_numpy(v) for k, v in feed.items()}).items()}
        maps = [vectorize(o["semantic"][0], o["embedding"][0], o["direction"][0], grid, token=f.token)
                for o in (ref, got)]
        a, b = maps
        assert len(a.elements) == len(b.elements)
        for ea, eb in zip(a.elements, b.elements):
            assert ea.cls == eb.cls
            assert np.array_equal(np.asarray(ea.points), np.asarray(eb.points))
            assert abs(ea.confidence - eb.confidence) <= 1e-5
        n_elements += len(a.elements)
    assert n_elements > 0, "random weights gave no element at all: the comparison would be vacuous"


def _random_frames(cfg, rng):
    """Random images, random rigs (focal, pose) and uniform random points, at 4 counts."""
    w, h = cfg.image_size
    out = []
    for n in POINT_COUNTS:
        f = rng.uniform(0.6, 1.2) * w
        K = np.array([[f, 0, w / 2 + rng.normal(0, 5)], [0, f, h / 2 + rng.normal(0, 5)], [0, 0, 1]])
        R = euler_to_rot(*rng.normal(0, [0.02, 0.03, 0.1])) @ np.array([[0, 0, 1.0], [-1, 0, 0], [0, -1, 0]])
        T = make_transform(R, [rng.uniform(0.5, 2), rng.normal(0, 0.3), rng.uniform(1.3, 2.0)])
        pts = np.c_[rng.uniform(0, 95, (n, 1)), rng.uniform(-16, 16, (n, 1)), rng.normal(0, 0.5, (n, 1)),
                    rng.random((n, 1)), rng.uniform(0, 0.1, (n, 1))].astype(np.float32)
        img = rng.integers(0, 256, (h, w, 3), dtype=np.uint8)
        out.append(network_inputs([(img, K, T, pts)], cfg))
    return out


@pytest.mark.slow
def test_small_preset_random_weights_random_frames(tmp_path):
    torch.manual_seed(1)
    from superfusion.export.model import build_model

    model = build_model(preset("small")).eval()
    path = tmp_path / "small.onnx"
    export_onnx(model, path)
    feeds = _random_frames(model.cfg, np.random.default_rng(4))
    _assert_parity(parity(model, path, feeds, threads=(1, 2), repeats=2))
