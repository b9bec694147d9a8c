"""int8 static QDQ quantisation of the exported tiny model: it loads in the engine with its
config, the pooling / warp / geometry nodes stay fp32, and its outputs track fp32.

Why "tracks fp32" is checked by correlation and argmax agreement and not by a tolerance:
int8 rounds every quantised activation to 1/255 of its calibrated range, so the logits
move by ~1 % of their range by design; on random weights (no trained checkpoint in
the test) the meaningful claim is that they are the same function up to that rounding
(measured: correlation 0.99999, argmax agreement 100 % on these frames)."""
import json

import numpy as np
import onnx
import pytest

from superfusion.datasets.nuscenes import NuScenesReader
from superfusion.export.quantize import (
    FP32_OPS,
    QUANT_KEY,
    WEIGHTS_KEY,
    engine_feeds,
    fp32_nodes,
    fp32_op_report,
    half_weights,
    quantize_int8,
    quantized_fp32_ops,
)
from superfusion.runtime.engine import Engine
from superfusion.runtime.errors import InputError


@pytest.fixture(scope="module")
def int8_model(tiny_onnx, sim_small, tmp_path_factory):
    _, path = tiny_onnx
    eng = Engine(path, threads=2)
    reader = NuScenesReader(sim_small, "v1.0-mini")
    tokens = reader.sample_tokens()
    frames = [reader.frame(t, sweeps=eng.sweeps) for t in tokens]
    out = tmp_path_factory.mktemp("int8") / "tiny.int8.onnx"
    summary = quantize_int8(path, out, engine_feeds(eng, frames[:3]))
    return {"fp32": eng, "path": out, "summary": summary, "held_out": frames[3:]}


def test_int8_loads_in_the_engine_with_the_fp32_metadata(int8_model, tiny_onnx):
    eng8 = Engine(int8_model["path"], threads=2)
    fp32 = int8_model["fp32"]
    assert eng8.config == fp32.config
    for k, v in fp32.metadata.items():
        assert eng8.metadata[k] == v
    q = json.loads(eng8.metadata[QUANT_KEY])
    assert q["activation_type"] == q["weight_type"] == "int8" and q["per_channel"] and q["format"] == "QDQ"
    assert q["calibration_frames"] == 3
    assert int8_model["summary"]["int8_bytes"] < 0.5 * int8_model["summary"]["fp32_bytes"]


def test_int8_file_names_an_opset_the_installed_onnxruntime_loads(int8_model, ort_max_opset):
    from superfusion.export.onnx_export import OPSET

    q = onnx.load(str(int8_model["path"]))
    default = [o.version for o in q.opset_import if o.domain in ("", "ai.onnx")]
    assert default == [OPSET] and OPSET <= ort_max_opset


def test_pooling_warp_and_geometry_stay_fp32(int8_model, tiny_onnx):
    src = onnx.load(str(tiny_onnx[1]))
    q = onnx.load(str(int8_model["path"]))
    ops = {n.op_type for n in q.graph.node}
    assert {"QuantizeLinear", "DequantizeLinear"} <= ops
    assert not any(o.startswith("QLinear") or o == "ConvInteger" for o in ops)  # QDQ, not operator format
    # the same pooling / warp nodes as fp32, none fed by a DequantizeLinear
    assert fp32_op_report(q) == fp32_op_report(src)
    assert {"CumSum", "Gather", "GridSample"} <= set(fp32_op_report(q))
    assert quantized_fp32_ops(q) == []
    # the alignment flow (GridSample's offsets) and the PointNet keep fp32 weights
    kept = set(fp32_nodes(src))
    assert len(kept) >= 3
    # the camera trunk's stem (image and depth in metres in one tensor) and the LiDAR trunk's
    # first block (the PointNet's unbounded pillar grid) keep fp32 weights too
    for scope in ("model.camera.trunk.stem", "model.lidar.block1"):
        assert fp32_nodes(src, [scope]) and set(fp32_nodes(src, [scope])) <= kept, scope
    dq_out = {o for n in q.graph.node if n.op_type == "DequantizeLinear" for o in n.output}
    by_name = {n.name: n for n in q.graph.node}
    for name in kept:
        assert not any(i in dq_out for i in by_name[name].input), f"{name} was quantised"
    conv_q = [n for n in q.graph.node if n.op_type == "Conv" and n.input[1] in dq_out]
    assert len(conv_q) >= 0.9 * (sum(n.op_type == "Conv" for n in src.graph.node) - len(kept))
    # integer inputs are untouched
    assert [(i.name, i.type.tensor_type.elem_type) for i in q.graph.input] == \
        [(i.name, i.type.tensor_type.elem_type) for i in src.graph.input]


def test_int8_outputs_track_fp32_on_held_out_frames(int8_model):
    fp32 = int8_model["fp32"]
    e1, e2 = Engine(int8_model["path"], threads=1), Engine(int8_model["path"], threads=2)
    H, W = fp32.config.bev_shape
    frames = int8_model["held_out"]
    empty = frames[0].__class__(frames[0].image, np.zeros((0, 5), np.float32), frames[0].calibration,
                                points_frame="ego")
    for f in frames + [empty]:
        feed = fp32.prepare(f)
        a, b, c = fp32.run(feed), e1.run(feed), e2.run(feed)
        assert b["semantic"].shape == (1, 4, H, W) and b["direction"].shape == (1, 37, H, W)
        for k in a:
            assert np.isfinite(b[k]).all()
            assert np.array_equal(b[k], c[k]), f"int8 {k}: 1 and 2 threads differ"
            r = np.corrcoef(a[k].ravel(), b[k].ravel())[0, 1]
            assert r > 0.99, f"{k}: correlation with fp32 {r:.4f}"
        assert (a["semantic"].argmax(1) == b["semantic"].argmax(1)).mean() > 0.95


def test_quantize_needs_calibration_frames(tiny_onnx, tmp_path):
    with pytest.raises(InputError, match="calibration feeds"):
        quantize_int8(tiny_onnx[1], tmp_path / "x.onnx", [])
    with pytest.raises(InputError, match="activations"):
        quantize_int8(tiny_onnx[1], tmp_path / "x.onnx", [{}], activations="fp8")
    assert set(FP32_OPS) >= {"ScatterND", "GridSample", "CumSum"}


def test_fp16_weights_halve_the_file_and_compute_in_fp32(tiny_onnx, sim_small, tmp_path):
    """--quantize fp16-weights: the same graph with its weight tensors stored as float16 and
    cast back at load; the engine reads its config, the ops are fp32's (plus the casts), and
    the outputs are fp32's to the weights' rounding, at 1 and 2 threads alike."""
    _, path = tiny_onnx
    out = tmp_path / "tiny.fp16w.onnx"
    summary = half_weights(path, out)
    # the tiny network: 62 % (its small tensors and int64 tables stay); the long one: 54 %
    assert summary["fp16_bytes"] < 0.7 * summary["fp32_bytes"] and summary["tensors_fp16"] > 10
    src, half = onnx.load(str(path)), onnx.load(str(out))
    count = lambda g: {o: sum(n.op_type == o for n in g.node) for o in {n.op_type for n in g.node}}  # noqa: E731
    c_src, c_half = count(src.graph), count(half.graph)
    assert c_half.pop("Cast") == c_src.pop("Cast", 0) + summary["tensors_fp16"] and c_half == c_src
    assert sum(i.data_type == onnx.TensorProto.FLOAT16 for i in half.graph.initializer) == summary["tensors_fp16"]
    fp32, e1, e2 = Engine(path, threads=1), Engine(out, threads=1), Engine(out, threads=2)
    assert e1.config == fp32.config and WEIGHTS_KEY in e1.metadata and QUANT_KEY not in e1.metadata
    reader = NuScenesReader(sim_small, "v1.0-mini")
    for t in reader.sample_tokens()[:3]:
        feed = fp32.prepare(reader.frame(t, sweeps=fp32.sweeps))
        a, b, c = fp32.run(feed), e1.run(feed), e2.run(feed)
        for k in a:
            assert np.array_equal(b[k], c[k]), f"fp16 weights {k}: 1 and 2 threads differ"
            scale = float(np.abs(a[k]).max()) or 1.0
            assert float(np.abs(a[k] - b[k]).max()) < 1e-2 * scale, k
        assert (a["semantic"].argmax(1) == b["semantic"].argmax(1)).mean() > 0.99
