"""Static int8 quantisation (QDQ, S8S8 by default, per-channel weights) of an exported model.

What is quantised: ``Conv``, ``MatMul`` and ``Gemm`` nodes (``QUANTIZED_OPS``) - the
convolutional trunks, the BEV prediction module with its attention, the decoder and
the heads, i.e. nearly all of the arithmetic. What stays in fp32, untouched:

- every index / pooling / geometry node: the Gather + CumSum segment sums of the camera
  BEV pooling and of the pillar pooling, the ScatterND that writes pillars into the BEV
  grid, GridSample, Casts and all int64 arithmetic (they are not in ``QUANTIZED_OPS``,
  so they get no Q/DQ pair);
- the nodes of the module scopes ``FP32_SCOPES``: the BEV alignment (its flow convs
  produce the sampling offsets of GridSample, i.e. geometry) and the PointNet of the
  pillars (its inputs are raw coordinates in metres up to 90 m, which an int8 scale
  would cut to ~0.7 m steps);
- the camera trunk's stem (``model.camera.trunk.stem``, one conv): its input is the image
  (about -2 to 2.6 after normalisation) stacked with the sparse depth prior in metres (0
  to ~100), and one activation scale over both leaves the image about ten int8 steps. On
  sim-v4's superfusion arm (ImageNet trunk) quantising it cost 2.7 points of mean IoU on
  16 held-out frames (argmax agreement with fp32 91 %); with it kept fp32 the int8 model
  is within a point of fp32 (+0.8, agreement 96 %) at the same 7.0 MiB (docs/training.md, "int8 export");
- the LiDAR trunk's first block (``model.lidar.block1``): its input is the pillar grid the
  fp32 PointNet writes, unbounded features with empty cells at zero. On the same arm trained
  with the horizon blur, quantising it cost 15.5 points (argmax agreement 76 %); kept fp32,
  1.2 points (94 %), +0.1 MiB.

Activation ranges are calibrated (MinMax) on real network inputs: pass feeds built by
``runtime.engine.Engine.prepare`` from simulated frames (``engine_feeds``). The fp32
model's metadata is carried over and ``superfusion.quantization`` records the settings.
"""
from __future__ import annotations

import ast
import json
from pathlib import Path
from typing import Iterable

import numpy as np

from superfusion.runtime.config import QUANT_KEY
from superfusion.runtime.errors import InputError, ModelError

QUANTIZED_OPS = ("Conv", "MatMul", "Gemm")
FP32_SCOPES = ("model.align", "model.lidar.pointnet", "model.camera.trunk.stem", "model.lidar.block1")
#: op types that must never be quantised (checked on the result)
FP32_OPS = ("ScatterND", "ScatterElements", "GridSample", "CumSum", "Gather", "GatherND", "GatherElements")


def node_scopes(node) -> list[str]:
    """The torch module scopes the dynamo exporter recorded on an ONNX node ([] if none)."""
    for p in node.metadata_props:
        if p.key == "pkg.torch.onnx.name_scopes":
            try:
                return [str(s) for s in ast.literal_eval(p.value)]
            except (ValueError, SyntaxError):
                return []
    return []


def fp32_nodes(proto, scopes: Iterable[str] = FP32_SCOPES) -> list[str]:
    """Names of the ``QUANTIZED_OPS`` nodes inside one of ``scopes`` (kept fp32)."""
    scopes = tuple(scopes)
    out = []
    for n in proto.graph.node:
        if n.op_type in QUANTIZED_OPS and any(s == sc or s.startswith(sc + ".") for s in node_scopes(n) for sc in scopes):
            out.append(n.name)
    return out


class FeedReader:
    """An onnxruntime ``CalibrationDataReader`` over a list of feed dicts (name -> array)."""

    def __init__(self, feeds: list[dict[str, np.ndarray]]):
        if not feeds:
            raise InputError("calibration feeds", "at least one frame", "none")
        self.feeds = feeds
        self._it = iter(feeds)

    def get_next(self):
        return next(self._it, None)

    def rewind(self) -> None:
        self._it = iter(self.feeds)


def engine_feeds(engine, frames) -> list[dict[str, np.ndarray]]:
    """``engine.prepare(frame)`` for each frame: the exact inputs the runtime feeds."""
    return [engine.prepare(f) for f in frames]


def quantize_int8(fp32_path: str | Path, out_path: str | Path, feeds: list[dict[str, np.ndarray]],
                  per_channel: bool = True, scopes: Iterable[str] = FP32_SCOPES, activations: str = "int8") -> dict:
    """Write the QDQ model of ``fp32_path`` to ``out_path``, calibrated on ``feeds``.

    ``activations``: "int8" (S8S8, the default) or "uint8" (U8S8: on this repo's
    AVX-512-VNNI CPU with onnxruntime 1.32 measured faster, see bench/README.md);
    weights are always signed int8, symmetric, per output channel with ``per_channel``.

    Returns a summary: the number of quantised / fp32-kept nodes, the op counts that
    stayed fp32, the calibration frame count and the file sizes in bytes."""
    import onnx
    from onnxruntime.quantization import CalibrationMethod, QuantFormat, QuantType, quantize_static

    fp32_path, out_path = Path(fp32_path), Path(out_path)
    src = onnx.load(str(fp32_path))
    meta = {p.key: p.value for p in src.metadata_props}
    exclude = fp32_nodes(src, scopes)
    n_candidates = sum(n.op_type in QUANTIZED_OPS for n in src.graph.node)
    # the torch exporter's per-node metadata is large and unused by onnxruntime
    for n in src.graph.node:
        del n.metadata_props[:]
    if activations not in ("int8", "uint8"):
        raise InputError("activations", "'int8' or 'uint8'", repr(activations))
    reader = FeedReader(feeds)
    out_path.parent.mkdir(parents=True, exist_ok=True)
    try:
        quantize_static(src, str(out_path), reader,  # pyright: ignore[reportArgumentType] - duck-typed reader (no onnx import at module load)
                        quant_format=QuantFormat.QDQ,
                        op_types_to_quantize=list(QUANTIZED_OPS), per_channel=per_channel,
                        activation_type=QuantType.QInt8 if activations == "int8" else QuantType.QUInt8,
                        weight_type=QuantType.QInt8,
                        nodes_to_exclude=exclude, calibrate_method=CalibrationMethod.MinMax,
                        extra_options={"ActivationSymmetric": False, "WeightSymmetric": True})
    except Exception as e:  # noqa: BLE001 - report which model failed and why
        raise ModelError(f"int8 quantisation of {str(fp32_path)!r} failed: {e}") from None
    q = onnx.load(str(out_path))
    summary = {"format": "QDQ", "activation_type": activations, "weight_type": "int8", "per_channel": per_channel,
               "calibration": "MinMax", "calibration_frames": len(feeds), "quantized_ops": list(QUANTIZED_OPS),
               "fp32_scopes": list(scopes), "quantizable_nodes": n_candidates, "fp32_kept_nodes": len(exclude),
               "fp32_ops": fp32_op_report(q)}
    meta[QUANT_KEY] = json.dumps(summary, sort_keys=True)
    del q.metadata_props[:]
    for k, v in meta.items():
        q.metadata_props.add(key=k, value=v)
    onnx.checker.check_model(q)
    onnx.save(q, str(out_path))
    bad = quantized_fp32_ops(q)
    if bad:
        raise ModelError(f"int8 model {str(out_path)!r}: fp32-only node(s) fed by DequantizeLinear: {bad}")
    summary.update(fp32_bytes=fp32_path.stat().st_size, int8_bytes=out_path.stat().st_size)
    return summary


#: metadata key of a model whose weights are stored in float16 (``half_weights``); its
#: arithmetic is float32, so it is not a quantised model (no ``QUANT_KEY``)
WEIGHTS_KEY = "superfusion.weight_storage"
#: initializers smaller than this stay float32 (biases, norms: no size to save)
HALF_MIN_ELEMENTS = 256


def half_weights(fp32_path: str | Path, out_path: str | Path, min_elements: int = HALF_MIN_ELEMENTS) -> dict:
    """Write ``fp32_path`` with its float32 weight tensors stored as float16, each read back
    by a ``Cast`` to float32 at the top of the graph: every op still computes in float32,
    and onnxruntime folds the casts into float32 constants when it loads the model, so the
    file is about half the size at the fp32 model's speed. The arithmetic changes only by
    the weights' rounding to 11 significant bits (about 5e-4 relative). Tensors with fewer
    than ``min_elements`` values, or any value float16 cannot hold, stay float32.
    Returns a summary: tensors converted and kept, the file sizes in bytes."""
    import onnx
    from onnx import TensorProto, helper, numpy_helper

    fp32_path, out_path = Path(fp32_path), Path(out_path)
    m = onnx.load(str(fp32_path))
    g = m.graph
    casts, kept = [], 0
    fmax = float(np.finfo(np.float16).max)
    for init in list(g.initializer):
        if init.data_type != TensorProto.FLOAT:
            continue
        a = numpy_helper.to_array(init)
        if a.size < min_elements or not np.isfinite(a).all() or float(np.abs(a).max()) >= fmax:
            kept += 1
            continue
        half = numpy_helper.from_array(a.astype(np.float16), init.name + "__fp16")
        g.initializer.remove(init)
        g.initializer.append(half)
        casts.append(helper.make_node("Cast", [half.name], [init.name], to=TensorProto.FLOAT,
                                      name=init.name + "__to_fp32"))
    for c in reversed(casts):
        g.node.insert(0, c)
    summary = {"storage": "float16", "arithmetic": "float32", "tensors_fp16": len(casts),
               "tensors_fp32": kept, "min_elements": min_elements}
    m.metadata_props.add(key=WEIGHTS_KEY, value=json.dumps(summary, sort_keys=True))
    onnx.checker.check_model(m)
    out_path.parent.mkdir(parents=True, exist_ok=True)
    onnx.save(m, str(out_path))
    summary.update(fp32_bytes=fp32_path.stat().st_size, fp16_bytes=out_path.stat().st_size)
    return summary


def fp32_op_report(proto) -> dict[str, int]:
    """Counts of the ``FP32_OPS`` node types in a graph."""
    counts: dict[str, int] = {}
    for n in proto.graph.node:
        if n.op_type in FP32_OPS:
            counts[n.op_type] = counts.get(n.op_type, 0) + 1
    return counts


def quantized_fp32_ops(proto) -> list[str]:
    """``FP32_OPS`` nodes whose inputs come straight from a DequantizeLinear, or that were
    replaced by a quantised kernel (should be [])."""
    dq_out = {o for n in proto.graph.node if n.op_type == "DequantizeLinear" for o in n.output}
    bad = [f"{n.op_type}:{n.name}" for n in proto.graph.node
           if n.op_type in FP32_OPS and any(i in dq_out for i in n.input)]
    bad += [f"{n.op_type}:{n.name}" for n in proto.graph.node if n.op_type.startswith("QLinear")
            and n.op_type[len("QLinear"):] in FP32_OPS]
    return bad
