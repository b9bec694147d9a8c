"""The whole `tiny` network exports to ONE ONNX graph (pooling, pillar mean and the
grid_sample warp included) that onnxruntime runs exactly and deterministically with 1
and 2 intra-op threads, for several rigs and point counts (0 included)."""
from pathlib import Path

import numpy as np
import pytest
import torch

from superfusion.export.inputs import network_inputs
from superfusion.export.model import SuperFusion, build_model
from superfusion.export.onnx_export import export_onnx, parity, reducing_scatters
from superfusion.export.toy import toy_sample
from superfusion.runtime.config import ModelConfig, preset

onnx = pytest.importorskip("onnx")
ort = pytest.importorskip("onnxruntime")


def _randomise(model):
    """Non-trivial BN statistics and a non-zero flow, so parity is tested on real arithmetic."""
    g = torch.Generator().manual_seed(0)
    with torch.no_grad():
        for m in model.modules():
            if isinstance(m, (torch.nn.BatchNorm1d, torch.nn.BatchNorm2d)):
                m.running_mean.copy_(torch.rand(m.running_mean.shape, generator=g) * 0.2 - 0.1)
                m.running_var.copy_(torch.rand(m.running_var.shape, generator=g) + 0.5)
        model.align.flow.weight.normal_(0, 0.05, generator=g)
    return model.eval()


@pytest.fixture(scope="module")
def tiny_onnx(tmp_path_factory):
    cfg = preset("tiny")
    model = _randomise(build_model(cfg))
    s = toy_sample(cfg, 0)
    ex = network_inputs([(s.image, s.K, s.cam_to_ego, s.points)], cfg)
    path = tmp_path_factory.mktemp("onnx") / "tiny.onnx"
    return cfg, model, export_onnx(model, path, ex, metadata={"superfusion.commit": "test"}), path


def test_graph_has_no_reducing_scatter_and_keeps_pooling_and_warp(tiny_onnx):
    _, _, proto, _ = tiny_onnx
    ops = {n.op_type for n in proto.graph.node}
    for n in proto.graph.node:
        if n.op_type.startswith("Scatter"):
            red = [a.s for a in n.attribute if a.name == "reduction"]
            assert not red or red[0] in (b"", b"none"), f"{n.op_type} reduction {red}"
    assert reducing_scatters(proto) == []
    assert {"CumSum", "Gather", "GridSample"} <= ops
    assert proto.opset_import[0].version >= 18
    assert [i.name for i in proto.graph.input] == list(SuperFusion.INPUTS)


def test_every_onnx_file_names_an_opset_the_installed_onnxruntime_loads(tiny_onnx, onnx_model, ort_max_opset):
    """The exporter, the test graphs and the bundled model name their opset (the exporter's
    OPSET), and it is one this onnxruntime loads: onnx's default follows the newest onnx release
    (onnx 1.24: opset 29, which onnxruntime 1.32 refuses), so nothing may rely on it."""
    from onnx import TensorProto, helper

    from superfusion.export.onnx_export import OPSET

    def default_opsets(m):
        return [o.version for o in m.opset_import if o.domain in ("", "ai.onnx")]

    g = helper.make_graph([helper.make_node("Identity", ["x"], ["y"])], "g",
                          [helper.make_tensor_value_info("x", TensorProto.FLOAT, [1])],
                          [helper.make_tensor_value_info("y", TensorProto.FLOAT, [1])])
    assert OPSET <= ort_max_opset
    assert default_opsets(tiny_onnx[2]) == default_opsets(onnx_model(g)) == [OPSET]
    for bundled in sorted(Path(__file__).parents[1].joinpath("models").glob("*.onnx")):
        assert default_opsets(onnx.load(str(bundled), load_external_data=False))[0] <= ort_max_opset, bundled


@pytest.mark.parametrize("threads", [1, 2])
def test_onnxruntime_matches_torch_bit_stably(tiny_onnx, threads):
    cfg, model, _, path = tiny_onnx
    so = ort.SessionOptions()
    so.intra_op_num_threads = threads
    sess = ort.InferenceSession(str(path), so, providers=["CPUExecutionProvider"])
    rng = np.random.default_rng(threads)
    for seed, n_points in [(1, 0), (2, 1), (3, 1000), (4, 100_000)]:  # three rigs (jittered cameras)
        s = toy_sample(cfg, seed, n_points=max(n_points, 1))
        pts = s.points[:n_points]
        if n_points == 100_000:
            pts = np.c_[rng.uniform(0, 90, (n_points, 1)), rng.uniform(-15, 15, (n_points, 1)),
                        rng.normal(0, 0.3, (n_points, 1)), rng.random((n_points, 2)) * [1, 0.1]].astype(np.float32)
        feed = network_inputs([(s.image, s.K, s.cam_to_ego, pts)], cfg)
        runs = [sess.run(None, feed) for _ in range(3)]
        for r in runs[1:]:
            assert all(np.array_equal(a, b) for a, b in zip(runs[0], r)), "repeated runs differ"
        with torch.no_grad():
            ref = model(**{k: torch.from_numpy(v) for k, v in feed.items()})
        for name, got in zip([o.name for o in sess.get_outputs()], runs[0]):
            err = np.abs(got - ref[name].numpy()).max()
            assert err <= 1e-4, f"{name}: max abs error {err} (N={n_points})"
        agree = (runs[0][0].argmax(1) == ref["semantic"].numpy().argmax(1)).mean()
        assert agree >= 0.999


def test_runtime_rebuilds_the_config_from_the_file_alone(tiny_onnx):
    cfg, _, _, path = tiny_onnx
    meta = ort.InferenceSession(str(path), providers=["CPUExecutionProvider"]).get_modelmeta().custom_metadata_map
    assert ModelConfig.from_metadata(meta) == cfg and meta["superfusion.commit"] == "test"


def test_parity_helper_reports_exact_runs(tiny_onnx):
    cfg, model, _, path = tiny_onnx
    s = toy_sample(cfg, 7)
    rep = parity(model, path, [network_inputs([(s.image, s.K, s.cam_to_ego, s.points)], cfg)], threads=(2,))
    assert rep["bit_identical"] and max(rep["max_abs_err"].values()) <= 1e-4 and rep["argmax_agreement"] >= 0.999


@pytest.mark.parametrize("variant", ["hdmapnet_fusion", "bevfusion", "align_dynamic", "depth_encoder_bin"])
def test_baselines_and_module_alternatives_export_and_run_exactly(variant, tmp_path):
    from superfusion.jobs.export import toy_feeds

    cfg = preset("tiny", variant)
    torch.manual_seed(1)
    model = build_model(cfg).eval()
    path = tmp_path / f"{variant}.onnx"
    proto = export_onnx(model, path)
    feeds, _ = toy_feeds(cfg)
    rep = parity(model, path, feeds[:2], threads=(1, 2))
    assert rep["bit_identical"] and max(rep["max_abs_err"].values()) < 1e-4 and rep["argmax_agreement"] == 1.0
    assert ("depth" in rep["max_abs_err"]) == (cfg.camera_view == "lss")  # HDMapNet's camera has no depth
    assert not reducing_scatters(proto)
