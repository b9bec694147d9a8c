"""The scatter-add pooling export (``superfusion export --pooling scatter-add``) on the tiny
preset: each pooling step is ONNX ``ScatterElements(reduction=add)`` (never ``ScatterND``,
no float64 anywhere), onnxruntime matches torch eager (the default float64 segment sums)
to 1e-4 at 1 and 2 threads with bit-identical repeats, OpenVINO runs the same file
(nothing to rewrite) within 1e-4 of onnxruntime, and the default export is untouched."""
import json

import numpy as np
import pytest
import torch

from superfusion.export import pooling
from superfusion.export.model import build_model
from superfusion.export.onnx_export import OPSET, POOLING_KEY, export_onnx, parity, reducing_scatters
from superfusion.export.pooling import LiftSplat, PillarMean, lift_splat, pillar_mean, pooling_mode, segment_ids, segment_sum
from superfusion.export.toy import toy_camera
from superfusion.runtime.config import preset
from superfusion.runtime.frustum import frustum_index
from superfusion.runtime.pillars import pillarize

onnx = pytest.importorskip("onnx")
ort = pytest.importorskip("onnxruntime")

HEADS = ("semantic", "embedding", "direction")


def _random_points(n, rng):
    return np.c_[rng.uniform(-5, 95, n), rng.uniform(-18, 18, n), rng.uniform(-1, 3, n),
                 rng.random(n), rng.uniform(0, 0.1, n)].astype(np.float32)


def _ops(proto):
    return [n.op_type for n in proto.graph.node]


def _reduction(node):
    red = [a.s for a in node.attribute if a.name == "reduction"]
    return red[0].decode() if red else "none"


def _elem_types(proto):
    """Element types of every typed value of the graph (after ONNX shape inference)."""
    inferred = onnx.shape_inference.infer_shapes(proto)
    g = inferred.graph
    types = {vi.type.tensor_type.elem_type for vi in [*g.value_info, *g.input, *g.output]}
    return types | {t.data_type for t in g.initializer}


@pytest.fixture(scope="module")
def scatter_onnx(tmp_path_factory, tiny_onnx):
    """(model, path, proto) of the tiny model of ``tiny_onnx`` exported with scatter-add pooling."""
    model, _ = tiny_onnx
    path = tmp_path_factory.mktemp("scatter") / "tiny-scatter.onnx"
    proto = export_onnx(model, path, metadata={"superfusion.training_data": "none (random weights)"},
                        pooling="scatter-add")
    return model, path, proto


@pytest.fixture(scope="module")
def feeds(scatter_onnx, sim_small):
    """Network inputs: toy frames (three rigs, 20k and 0 points) and simulated frames
    through the engine's preprocessing with 1, 1000 and 100k points."""
    from superfusion.datasets.nuscenes import NuScenesReader
    from superfusion.jobs.export import toy_feeds
    from superfusion.runtime.engine import Engine
    from superfusion.runtime.types import Frame

    model, path, _ = scatter_onnx
    eng = Engine(path)
    out, _ = toy_feeds(model.cfg, eng.frustums)
    reader = NuScenesReader(sim_small, "v1.0-mini")
    rng = np.random.default_rng(0)
    for tok, n in zip(reader.sample_tokens(), (1, 1000, 100_000)):
        f = reader.frame(tok, sweeps=eng.sweeps)
        idx = np.arange(n) % len(f.points)
        pts = f.points[idx].copy()
        pts[len(f.points):, :3] += rng.normal(0, 0.02, (max(0, n - len(f.points)), 3))
        out.append(eng.prepare(Frame(f.image, pts.astype(np.float32), f.calibration, f.points_frame)))
    assert len(out[-1]["point_features"]) > 20_000
    return out


def test_scatter_export_pools_with_scatter_elements_add_only(scatter_onnx, tiny_onnx):
    _, path, proto = scatter_onnx
    saved = onnx.load(str(path))
    ops = _ops(saved)
    assert "ScatterND" not in ops
    scatters = [n for n in saved.graph.node if n.op_type == "ScatterElements"]
    # per pooling step (camera lift-splat, pillar mean): one for the row ids, one for the sums
    assert len(scatters) == 4 and all(_reduction(n) == "add" for n in scatters)
    assert all(r.startswith("ScatterElements(add):") for r in reducing_scatters(saved))
    # the segment ids' running count is an integer CumSum; no float64 prefix, no float64 at all
    assert ops.count("CumSum") == 2
    assert onnx.TensorProto.DOUBLE not in _elem_types(saved)
    meta = {p.key: p.value for p in saved.metadata_props}
    assert meta[POOLING_KEY] == "scatter-add"
    # the default export: no reducing scatter, the float64 prefix, no pooling key
    default = onnx.load(str(tiny_onnx[1]))
    assert not reducing_scatters(default) and not {"ScatterND", "ScatterElements"} & set(_ops(default))
    assert onnx.TensorProto.DOUBLE in _elem_types(default)
    assert POOLING_KEY not in {p.key for p in default.metadata_props}
    assert pooling.POOLING == "segment-sum"  # the export's mode did not leak


def test_scatter_export_matches_torch_and_is_bit_identical_at_1_and_2_threads(scatter_onnx, feeds):
    model, path, _ = scatter_onnx
    rep = parity(model, path, feeds, threads=(1, 2), repeats=4)  # eager torch: the float64 segment sums
    assert rep["bit_identical"], "repeated onnxruntime runs differ"
    assert max(rep["max_abs_err"].values()) <= 1e-4, rep["max_abs_err"]
    assert rep["argmax_agreement"] >= 0.999
    # and 1 thread vs 2 threads: the same bits
    sessions = []
    for t in (1, 2):
        so = ort.SessionOptions()
        so.intra_op_num_threads = t
        sessions.append(ort.InferenceSession(str(path), so, providers=["CPUExecutionProvider"]))
    for feed in feeds:
        a, b = (s.run(None, feed) for s in sessions)
        assert all(np.array_equal(x, y) for x, y in zip(a, b))


def test_openvino_runs_the_scatter_export_as_onnxruntime_does(scatter_onnx, feeds):
    pytest.importorskip("openvino")
    from superfusion.runtime.backends import read_openvino_model
    from superfusion.runtime.engine import Engine

    _, path, _ = scatter_onnx
    _, ov_model, facts = read_openvino_model(path)
    assert facts["rewrites"] == 0  # no float64 prefix chain to rewrite
    assert "ScatterElementsUpdate" in {op.get_type_name() for op in ov_model.get_ordered_ops()}
    ref = Engine(path)
    fp32 = {t: Engine(path, threads=t, backend="openvino", precision="fp32") for t in (1, 2)}
    for feed in feeds[3:]:  # the toy frame without points and the simulated ones
        a, b, c = ref.run(feed), fp32[1].run(feed), fp32[2].run(feed)
        for k in HEADS:
            assert b[k].dtype == np.float32 and np.abs(b[k] - a[k]).max() <= 1e-4, k
        assert all(np.array_equal(b[k], c[k]) for k in b)


def test_segment_ids_and_scatter_sums_in_eager_torch():
    bounds = torch.tensor([0, 3, 3, 4, 9, 9, 9])  # empty segments inside and at the end
    assert segment_ids(bounds, 9).tolist() == [0, 0, 0, 2, 3, 3, 3, 3, 3]
    assert segment_ids(torch.tensor([0]), 0).tolist() == []
    rng = np.random.default_rng(1)
    v = torch.from_numpy(rng.normal(size=(9, 5)).astype(np.float32))
    ref = segment_sum(v, bounds)  # float64 prefix
    with pooling_mode("scatter-add"):
        got = segment_sum(v, bounds)
    assert got.dtype == torch.float32 and torch.allclose(got.double(), ref, atol=1e-6)
    assert torch.all(got[[1, 4, 5]] == 0)
    with pytest.raises(ValueError, match="pooling: expected one of segment-sum, scatter-add"):
        with pooling_mode("scatternd"):
            pass
    assert pooling.POOLING == "segment-sum"


def _session(path, threads):
    so = ort.SessionOptions()
    so.intra_op_num_threads = threads
    return ort.InferenceSession(str(path), so, providers=["CPUExecutionProvider"])


def _export(module, args, names, dynamic, path):
    with pooling_mode("scatter-add"):
        torch.onnx.export(module.eval(), args, str(path), input_names=names, opset_version=OPSET,
                          dynamic_shapes=dynamic, dynamo=True, verbose=False)
    proto = onnx.load(str(path))
    onnx.checker.check_model(proto)
    assert "ScatterND" not in _ops(proto) and "ScatterElements" in _ops(proto)
    return proto


def test_lift_splat_and_pillar_mean_scatter_graphs_with_empty_inputs(tmp_path):
    """Camera rigs with M = U = 0 and frames with 0 points give zero BEVs; counts change per input."""
    cfg = preset("tiny")
    H, W = cfg.bev_shape
    D, (hf, wf), C = cfg.n_depth_bins, cfg.feature_size, cfg.context_channels
    rng = np.random.default_rng(0)
    depth = torch.from_numpy(rng.random((1, D, hf, wf)).astype(np.float32)).softmax(1)
    ctx = torch.from_numpy(rng.normal(size=(1, C, hf, wf)).astype(np.float32))
    K, T = toy_camera(cfg)
    back = T.copy()
    back[:3, :3] = np.diag([-1.0, -1.0, 1.0]) @ T[:3, :3]
    rigs = [frustum_index(K, T, cfg), frustum_index(*toy_camera(cfg, rng), cfg), frustum_index(K, back, cfg)]
    assert rigs[2].n_points == 0
    names = ["depth", "context", "depth_index", "feature_index", "bounds", "cell_map"]
    M, U1 = torch.export.Dim("M"), torch.export.Dim("U1")
    dyn = {"depth": None, "context": None, "depth_index": {0: M}, "feature_index": {0: M},
           "bounds": {0: U1}, "cell_map": None}
    _export(LiftSplat(H, W), (depth, ctx, *(torch.from_numpy(a) for a in rigs[0].arrays().values())),
            names, dyn, tmp_path / "lift.onnx")
    sess = _session(tmp_path / "lift.onnx", 2)
    for fi in rigs:
        di, fe, bo, cm = (torch.from_numpy(a) for a in fi.arrays().values())
        got = sess.run(None, dict(zip(names, [depth.numpy(), ctx.numpy(), *fi.arrays().values()])))[0]
        ref = lift_splat(depth, ctx, di, fe, bo, cm, H, W).numpy()
        assert np.abs(got - ref).max() <= 1e-5
    assert np.all(got == 0)

    ex = pillarize(_random_points(50, rng), cfg)
    N, P1 = torch.export.Dim("N"), torch.export.Dim("P1")
    pnames = ["point_features", "bounds", "cell_map"]
    _export(PillarMean(H, W), tuple(torch.from_numpy(a) for a in ex.arrays().values()), pnames,
            {"point_features": {0: N}, "bounds": {0: P1}, "cell_map": None}, tmp_path / "pillar.onnx")
    sess = _session(tmp_path / "pillar.onnx", 2)
    for n in (0, 1, 20_000):
        pi = pillarize(_random_points(n, rng), cfg)
        runs = [sess.run(None, dict(zip(pnames, pi.arrays().values())))[0] for _ in range(3)]
        assert all(np.array_equal(runs[0], r) for r in runs[1:])
        pf, bo, cm = (torch.from_numpy(a) for a in pi.arrays().values())
        ref = pillar_mean(pf, bo, cm, 1, H, W).numpy()  # raw features up to ~90 m: float32 rounding, relative
        assert np.abs(runs[0] - ref).max() <= 1e-6 * max(1.0, np.abs(ref).max())
        if n == 0:
            assert np.all(runs[0] == 0)


def test_reducing_scatter_guard_refuses_scatternd_under_either_pooling(onnx_model):
    from onnx import TensorProto, helper

    from superfusion.export.onnx_export import racy_scatters

    def graph(op, **attrs):
        node = helper.make_node(op, ["x", "i", "u"], ["y"], name="s", **attrs)
        g = helper.make_graph([node], "g", [helper.make_tensor_value_info(n, TensorProto.FLOAT, None)
                                            for n in ("x", "i", "u")],
                              [helper.make_tensor_value_info("y", TensorProto.FLOAT, None)])
        return onnx_model(g)

    nd, el = graph("ScatterND", reduction="add"), graph("ScatterElements", reduction="add", axis=0)
    plain = graph("ScatterElements", axis=0)
    assert racy_scatters(nd, "segment-sum") == racy_scatters(nd, "scatter-add") == ["ScatterND(add):s"]
    assert racy_scatters(el, "segment-sum") == ["ScatterElements(add):s"]
    assert racy_scatters(el, "scatter-add") == [] and racy_scatters(plain, "segment-sum") == []


def test_export_cli_pooling_scatter_add(tmp_path, capsys):
    from superfusion.cli.main import main
    from superfusion.export.metadata import read_metadata
    from superfusion.runtime.config import ModelConfig

    out, report = tmp_path / "s.onnx", tmp_path / "r.json"
    assert main(["export", "--preset", "tiny", "--random-init", "--seed", "4", "--out", str(out),
                 "--pooling", "scatter-add", "--report", str(report)]) == 0
    text = capsys.readouterr().out
    assert "pooling: ScatterElements(reduction=add), no reducing ScatterND" in text
    assert "parity: PASS" in text and "bit-identical repeats: yes" in text
    rep = json.loads(report.read_text())
    assert rep["pooling"] == "scatter-add" and rep["parity"]["pass"] and rep["parity"]["threads"] == [1, 2]
    meta = read_metadata(out)
    assert meta[POOLING_KEY] == "scatter-add" and ModelConfig.from_metadata(meta) == preset("tiny")
    torch.manual_seed(4)  # the same weights in eager mode under either pooling: the same outputs to 1e-5
    model = build_model(preset("tiny")).eval()
    from superfusion.export.onnx_export import example_inputs

    ex = {k: torch.from_numpy(v) for k, v in example_inputs(model.cfg).items()}
    with torch.no_grad():
        a = model(**ex)
        with pooling_mode("scatter-add"):
            b = model(**ex)
    assert all(torch.allclose(a[k], b[k], atol=1e-5) for k in a)
