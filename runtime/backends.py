"""Inference backends behind ``runtime.engine.Engine``: one ``.onnx`` file, one interface.

A backend reads the model file and satisfies ``Backend``: ``name``, ``precision``,
``precision_in_effect``, ``metadata`` (the ONNX file's custom metadata, where
``superfusion.config`` lives), ``input_names``, ``output_names`` and
``run(inputs) -> {output name: array}`` (batched, float32). ``runtime.registry`` names
each one, says which extra it needs and builds it; its module is imported here only when
a backend is built (the registry checks it first and names the extra when it is missing).

- ``OrtBackend``: onnxruntime, the reference (fp32, bit-identical on any thread count).
- ``OpenVinoBackend``: OpenVINO's CPU plugin on the same ``.onnx`` (the optional extra
  ``pip install 'superfusion[openvino]'``), precision ``fp32`` or ``bf16`` (the CPU
  plugin's inference-precision hint: convolutions and matrix products in bf16, on AMX /
  AVX-512-BF16 units where the CPU has them). The point and frustum counts are dynamic
  dimensions of the exported graph, so one compiled model takes every frame.

Segment sums under OpenVINO (``rewrite_segment_sums``). The graph's BEV pooling is a
float64 prefix sum over rows sorted by cell, differenced at the segment bounds
(``export.pooling``). OpenVINO's CPU plugin has no float64: it runs that prefix in
float32 (outputs drift ~1e-3 from onnxruntime), under the bf16 hint in bf16 (argmax
agreement ~0.55, logits off by up to ~10: useless), and its CumSum is a reference
kernel that took most of a frame's time. So before compiling, the backend replaces each
``Convert(f64) -> CumSum(axis 0) -> Concat(zero row) -> Gather(bounds) -> Slice[1:] -
Slice[:-1]`` chain by ``EmbeddingBagOffsetsSum(rows, arange(M), bounds[:-1])``: the same
segment sums, each a sequential float32 sum of its own rows (no prefix to cancel), one
segment per output row, so the result does not depend on the thread count. A graph
without that chain compiles as it is.
"""
from __future__ import annotations

import queue
import threading
from pathlib import Path
from typing import Protocol, runtime_checkable

import numpy as np

from .errors import ModelError


@runtime_checkable
class Backend(Protocol):
    """What ``runtime.engine.Engine`` uses of a backend. ``name``: what it is running as
    (a ``runtime.registry.BACKENDS`` name: "ort", "openvino-int8", ...); ``precision``: what
    was asked ("fp32" / "bf16"), ``precision_in_effect``: what the runtime does (a CPU
    without bf16 units runs fp32 whatever was asked); ``metadata``: the ONNX file's custom
    metadata; ``run``: batched outputs by name, float32, for inputs by name. ``run`` must
    give the same outputs for the same inputs, run to run and at any thread count."""

    name: str
    precision: str
    precision_in_effect: str
    metadata: dict[str, str]
    input_names: list[str]
    output_names: list[str]

    def run(self, inputs: dict[str, np.ndarray]) -> dict[str, np.ndarray]: ...


class OrtBackend:
    """An onnxruntime session (CPU). ``optimized_cache``: where onnxruntime saves the
    optimised graph, loaded from there next time when it is newer than the model."""

    name = "ort"
    precision = "fp32"
    precision_in_effect = "fp32"

    def __init__(self, path: Path, threads: int = 1, graph_optimization: str = "all",
                 optimized_cache: str | Path | None = None, providers: list[str] | None = None):
        import onnxruntime as ort

        levels = {"none": ort.GraphOptimizationLevel.ORT_DISABLE_ALL,
                  "basic": ort.GraphOptimizationLevel.ORT_ENABLE_BASIC,
                  "extended": ort.GraphOptimizationLevel.ORT_ENABLE_EXTENDED,
                  "all": ort.GraphOptimizationLevel.ORT_ENABLE_ALL}
        if graph_optimization not in levels:
            raise ModelError(f"graph_optimization: expected one of {sorted(levels)}, got {graph_optimization!r}")
        so = ort.SessionOptions()
        so.intra_op_num_threads = int(threads)
        so.inter_op_num_threads = 1
        so.execution_mode = ort.ExecutionMode.ORT_SEQUENTIAL
        so.graph_optimization_level = levels[graph_optimization]
        # point and frustum counts vary per frame: memory patterns would grow without bound
        so.enable_mem_pattern = False
        load_from = str(path)
        if optimized_cache is not None:
            cache = Path(optimized_cache)
            if cache.is_file() and cache.stat().st_mtime >= path.stat().st_mtime:
                load_from = str(cache)
                so.graph_optimization_level = ort.GraphOptimizationLevel.ORT_DISABLE_ALL
            else:
                cache.parent.mkdir(parents=True, exist_ok=True)
                so.optimized_model_filepath = str(cache)
        try:
            self.session = ort.InferenceSession(load_from, so, providers=providers or ["CPUExecutionProvider"])
        except Exception as e:
            raise ModelError(f"model {str(path)!r}: onnxruntime cannot load it ({e})") from None
        # (an optimised model saved by onnxruntime keeps the custom metadata)
        self.metadata: dict[str, str] = dict(self.session.get_modelmeta().custom_metadata_map)
        self.input_names = [i.name for i in self.session.get_inputs()]
        self.output_names = [o.name for o in self.session.get_outputs()]

    def run(self, inputs: dict[str, np.ndarray]) -> dict[str, np.ndarray]:
        outs = self.session.run(self.output_names, inputs)
        return {name: np.asarray(v) for name, v in zip(self.output_names, outs)}


def _constant(output) -> list | None:
    node = output.get_node()
    return node.get_data().ravel().tolist() if node.get_type_name() == "Constant" else None


def _consumers(node) -> list:
    return [t.get_node() for out in node.outputs() for t in out.get_target_inputs()]


def rewrite_segment_sums(model) -> int:
    """Replace the float64 prefix-sum pooling chains of an ``openvino.Model`` (read from a
    SuperFusion ONNX file) by ``EmbeddingBagOffsetsSum``; returns how many (module
    docstring). Chains that do not match exactly are left alone."""
    import openvino as ov
    import openvino.opset13 as ops

    done = 0
    for cumsum in [op for op in model.get_ordered_ops() if op.get_type_name() == "CumSum"]:
        to_f64 = cumsum.input_value(0).get_node()
        if (to_f64.get_type_name() != "Convert" or to_f64.get_output_element_type(0) != ov.Type.f64
                or _constant(cumsum.input_value(1)) != [0] or any(cumsum.get_attributes().values())):
            continue  # (attributes: exclusive / reverse)
        cat = _consumers(cumsum)
        if len(cat) != 1 or cat[0].get_type_name() != "Concat" or cat[0].input_value(1).get_node() is not cumsum:
            continue
        gather = _consumers(cat[0])
        if len(gather) != 1 or gather[0].get_type_name() != "Gather" or _constant(gather[0].input_value(2)) != [0]:
            continue
        gather = gather[0]
        subs = {id(n): n for s in _consumers(gather) for n in _consumers(s)}
        if len(subs) != 1 or len(_consumers(gather)) != 2:
            continue
        sub = next(iter(subs.values()))
        if sub.get_type_name() != "Subtract":
            continue
        hi, lo = sub.input_value(0).get_node(), sub.input_value(1).get_node()
        if not all(n.get_type_name() == "Slice" and n.input_value(0).get_node() is gather for n in (hi, lo)):
            continue
        spans = [[_constant(n.input_value(i)) for i in range(1, 5)] for n in (hi, lo)]
        if spans != [[[1], [2 ** 63 - 1], [1], [0]], [[0], [-1], [1], [0]]]:
            continue  # not prefix[bounds[1:]] - prefix[bounds[:-1]]
        rows = to_f64.input_value(0)
        bounds = gather.input_value(1)
        offsets = ops.slice(bounds, np.array([0]), np.array([-1]), np.array([1]))
        n_rows = ops.gather(ops.shape_of(rows, "i64"), np.array(0, np.int64), np.array(0, np.int64))
        index = ops.range(np.array(0, np.int64), n_rows, np.array(1, np.int64), "i64")
        sums = ops.embedding_bag_offsets_sum(rows, index, ops.convert(offsets, "i64"))
        sub.output(0).replace(ops.convert(sums, sub.get_output_element_type(0)).output(0))
        done += 1
    if done:
        model.validate_nodes_and_infer_types()
    return done


_CORE = None
_CORE_LOCK = threading.Lock()


def _shared_core(ov):
    """The process's one ``openvino.Core``, made on first use and kept until exit.

    Each Core loads its own CPU plugin, and the plugin installs an alternate signal stack
    on the calling thread when it starts and, when it is destroyed, puts back the one it
    found. Cores that end out of order (A, B made; A, then B gone) leave the thread on a
    freed stack, and the next Python signal handler run there (a DataLoader worker's
    SIGCHLD) kills the process with SIGSEGV. One Core for the whole process never ends
    before exit."""
    global _CORE
    with _CORE_LOCK:
        if _CORE is None:
            _CORE = ov.Core()
        return _CORE


def read_openvino_model(path: Path):
    """(core, model, facts) of a SuperFusion ``.onnx`` read by OpenVINO, its segment sums
    rewritten; facts: metadata, quantized (int8 QDQ nodes), rewrites."""
    import openvino as ov

    core = _shared_core(ov)
    try:
        model = core.read_model(str(path))
    except Exception as e:
        raise ModelError(f"model {str(path)!r}: openvino cannot read it ({e})") from None
    facts = {"metadata": _framework_metadata(model),
             "quantized": any(op.get_type_name() == "FakeQuantize" for op in model.get_ordered_ops()),
             "rewrites": rewrite_segment_sums(model)}
    return core, model, facts


class OpenVinoBackend:
    """OpenVINO CPU inference of a SuperFusion ``.onnx`` at ``precision`` fp32 or bf16.

    ``run`` may be called from several threads at once (one infer request per caller,
    pooled). ``precision_in_effect`` is what the compiled model reports (a CPU without
    bf16 units runs fp32 whatever was asked); ``quantized``: the graph holds int8 QDQ
    nodes (OpenVINO runs them as its own int8 kernels). ``loaded``: a
    ``read_openvino_model`` result to compile again (it is not changed by compiling)."""

    def __init__(self, path: Path, threads: int = 1, precision: str = "fp32", loaded=None):
        if precision not in ("fp32", "bf16"):
            raise ModelError(f"precision: expected 'fp32' or 'bf16' for the openvino backend, got {precision!r}")
        core, model, facts = loaded or read_openvino_model(path)
        self.metadata: dict[str, str] = facts["metadata"]
        self.quantized: bool = facts["quantized"]
        self.rewrites: int = facts["rewrites"]
        hint = {"fp32": "f32", "bf16": "bf16"}[precision]
        config = {"INFERENCE_NUM_THREADS": int(threads), "INFERENCE_PRECISION_HINT": hint,
                  "PERFORMANCE_HINT": "LATENCY", "NUM_STREAMS": 1}
        try:
            self.compiled = core.compile_model(model, "CPU", config)
        except Exception as e:
            raise ModelError(f"model {str(path)!r}: openvino cannot compile it for the CPU ({e})") from None
        self.precision = precision
        # an int8 (QDQ) graph runs its quantised nodes as OpenVINO int8 kernels
        self.name = "openvino-int8" if self.quantized else f"openvino-{precision}"
        in_effect = self.compiled.get_property("INFERENCE_PRECISION_HINT")
        in_effect = getattr(in_effect, "get_type_name", lambda: str(in_effect))()
        self.precision_in_effect = {"f32": "fp32"}.get(in_effect, in_effect)
        self.input_names = [i.get_any_name() for i in self.compiled.inputs]
        self._outputs = list(self.compiled.outputs)
        self.output_names = [o.get_any_name() for o in self._outputs]
        self._requests: queue.SimpleQueue = queue.SimpleQueue()

    def run(self, inputs: dict[str, np.ndarray]) -> dict[str, np.ndarray]:
        try:
            request = self._requests.get_nowait()
        except queue.Empty:
            request = self.compiled.create_infer_request()
        try:
            result = request.infer(inputs)  # outputs copied (share_outputs=False)
            return {name: np.asarray(result[port]) for name, port in zip(self.output_names, self._outputs)}
        finally:
            self._requests.put(request)


def _framework_metadata(model) -> dict[str, str]:
    """The ONNX file's custom metadata, as OpenVINO's ONNX reader keeps it (rt_info
    "framework": {key: value})."""
    info = model.get_rt_info()
    if "framework" not in info:
        return {}
    return {str(k): v.astype(str) for k, v in dict(info["framework"]).items()}
