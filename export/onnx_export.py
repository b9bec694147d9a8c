"""Export a SuperFusion model to ONE ONNX graph, with its config in the metadata, and
check it: no reducing scatter, onnx.checker, and torch-vs-onnxruntime parity.

``pooling`` (``export.pooling.POOLINGS``): the default "segment-sum" graph has no scatter
with a reduction at all; "scatter-add" pools with ``ScatterElements(reduction=add)``
(exact and race-free in onnxruntime), is recorded as ``superfusion.pooling`` in the
metadata, and the guard still refuses any reducing ``ScatterND`` (racy on > 1 thread).

The graph's inputs are ``SuperFusion.INPUTS`` with dynamic point (N), pillar (P + 1),
frustum-point (M) and frustum-segment (U + 1) counts, so one file serves any rig and any
point count (0 included); the image size, BEV grid and batch (1) are fixed by the config.
"""
from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import torch

from superfusion.runtime.config import METADATA_KEY, POOLING_KEY

from .inputs import network_inputs
from .model import OUTPUTS, ExportWrapper, SuperFusion
from .pooling import POOLINGS, pooling_mode
from .toy import toy_sample

OPSET = 18


def example_inputs(cfg) -> dict[str, np.ndarray]:
    """A toy frame's network inputs (batch 1), to trace the export with."""
    s = toy_sample(cfg, 0)
    return network_inputs([(s.image, s.K, s.cam_to_ego, s.points)], cfg)


def output_names(cfg) -> list[str]:
    return [k for k in OUTPUTS if k != "depth" or cfg.use_camera]


def drop_stale_external_data(path: str | Path) -> None:
    """torch's exporter writes weights to ``<out>.data``; ``export_onnx`` re-saves the
    model self-contained, so that file is a stale copy (291 MiB for `paper`): delete it
    when the saved graph references no external data."""
    import onnx
    from onnx.external_data_helper import uses_external_data

    path = Path(path)
    side = path.with_name(path.name + ".data")
    if side.is_file():
        proto = onnx.load(str(path), load_external_data=False)
        if not any(uses_external_data(t) for t in proto.graph.initializer):
            side.unlink()


def export_onnx(model: SuperFusion, path: str | Path, example: dict[str, np.ndarray] | None = None,
                metadata: dict[str, str] | None = None, pooling: str = "segment-sum"):
    """Write ``model`` (put in eval mode) to ``path``; returns the checked ``onnx.ModelProto``.

    Metadata: ``superfusion.config`` (the ModelConfig JSON), ``superfusion.inputs`` /
    ``superfusion.outputs`` (JSON lists), ``superfusion.pooling`` when ``pooling`` is not
    the default, plus ``metadata`` (e.g. training data, commit)."""
    import onnx

    if pooling not in POOLINGS:
        raise ValueError(f"pooling: expected one of {', '.join(POOLINGS)}, got {pooling!r}")

    model = model.eval()
    cfg = model.cfg
    example = example if example is not None else example_inputs(cfg)
    N, P1, M, U1 = (torch.export.Dim(n) for n in ("N", "P1", "M", "U1"))
    dyn = (None, None, {0: N}, {0: P1}, None, {0: M}, {0: M}, {0: U1}, None)
    args = tuple(torch.from_numpy(np.ascontiguousarray(example[k])) for k in SuperFusion.INPUTS)
    path = Path(path)
    with pooling_mode(pooling):
        torch.onnx.export(ExportWrapper(model).eval(), args, str(path), input_names=list(SuperFusion.INPUTS),
                          output_names=output_names(cfg), opset_version=OPSET, dynamic_shapes=dyn,
                          dynamo=True, verbose=False)
    proto = onnx.load(str(path))
    meta = {METADATA_KEY: cfg.to_json(), "superfusion.inputs": json.dumps(list(SuperFusion.INPUTS)),
            "superfusion.outputs": json.dumps(output_names(cfg)),
            **({POOLING_KEY: pooling} if pooling != "segment-sum" else {}), **(metadata or {})}
    del proto.metadata_props[:]
    for k, v in meta.items():
        proto.metadata_props.add(key=k, value=str(v))
    onnx.checker.check_model(proto)
    bad = racy_scatters(proto, pooling)
    if bad:
        raise RuntimeError(f"exported graph has scatter(s) with a reduction (racy in onnxruntime): {bad}")
    onnx.save(proto, str(path))
    return proto


def reducing_scatters(proto) -> list[str]:
    """"op(reduction):name" of the Scatter* nodes with a reduction other than none ([] for the
    default pooling; only ScatterElements(add) ones for "scatter-add")."""
    out = []
    for n in proto.graph.node:
        if n.op_type.startswith("Scatter"):
            red = [a.s for a in n.attribute if a.name == "reduction"]
            if red and red[0] not in (b"", b"none"):
                out.append(f"{n.op_type}({red[0].decode()}):{n.name}")
    return out


def racy_scatters(proto, pooling: str = "segment-sum") -> list[str]:
    """The reducing scatters ``export_onnx`` refuses for ``pooling``: all of them for the
    default; for "scatter-add" all but ``ScatterElements(add)`` (onnxruntime adds its
    updates in order on one thread; ``ScatterND``'s add races on > 1 thread)."""
    bad = reducing_scatters(proto)
    if pooling == "scatter-add":
        bad = [b for b in bad if not b.startswith("ScatterElements(add):")]
    return bad


def parity(model: SuperFusion, path: str | Path, feeds: list[dict[str, np.ndarray]],
           threads: tuple[int, ...] = (1, 2), repeats: int = 3) -> dict:
    """torch vs onnxruntime on ``feeds``: per output the max abs error, whether repeated
    runs are bit-identical, and the semantic argmax agreement (worst over feeds/threads)."""
    import onnxruntime as ort

    model = model.eval()
    report = {"max_abs_err": {}, "bit_identical": True, "argmax_agreement": 1.0}
    for t in threads:
        so = ort.SessionOptions()
        so.intra_op_num_threads = t
        sess = ort.InferenceSession(str(path), so, providers=["CPUExecutionProvider"])
        names = [o.name for o in sess.get_outputs()]
        for feed in feeds:
            runs = [[np.asarray(o) for o in sess.run(None, feed)] for _ in range(repeats)]
            same = all(np.array_equal(a, b) for r in runs[1:] for a, b in zip(runs[0], r))
            report["bit_identical"] &= bool(same)
            with torch.no_grad():
                ref = model(**{k: torch.from_numpy(v) for k, v in feed.items()})
            _fold(report, dict(zip(names, runs[0])), {k: v.numpy() for k, v in ref.items()})
    return report


def _fold(report: dict, got: dict[str, np.ndarray], ref: dict[str, np.ndarray]) -> None:
    """Add one comparison of ``got`` against ``ref`` (per output) to ``report``: the worst
    max abs error per output and the worst semantic argmax agreement so far."""
    for name, a in got.items():
        err = float(np.abs(a - ref[name]).max())
        report["max_abs_err"][name] = max(err, report["max_abs_err"].get(name, 0.0))
    agree = float((got["semantic"].argmax(1) == ref["semantic"].argmax(1)).mean())
    report["argmax_agreement"] = min(report["argmax_agreement"], agree)


def torch_envelope(model: SuperFusion, feeds: list[dict[str, np.ndarray]], threads: int = 2) -> dict:
    """How far torch's own outputs move on ``feeds`` (the same report keys as ``parity``)
    when only its rounding changes: at ``threads`` intra-op threads instead of 1, and with its
    oneDNN kernels switched off (its own convolution code, which sums in another order, as
    another library's kernels do). That is the floating-point noise of the network itself.
    For a network whose outputs are discontinuous in its inputs (the public architecture's
    max-unpooling: a near-tied window's maximum jumps a pixel on an ulp), an exported graph
    cannot agree with torch better than torch agrees with itself. Threads alone can miss it:
    on an AVX-512 EPYC, one toy frame's semantic output moved 1.6e-2 with the oneDNN kernels
    off (and as far under onnxruntime) and 5e-5 between thread counts."""
    model = model.eval()
    before = torch.get_num_threads()
    report = {"max_abs_err": {}, "argmax_agreement": 1.0, "threads": [1, threads], "kernels": ["onednn", "native"]}

    onednn = torch.backends.mkldnn.enabled

    def run(feed, n: int, use_onednn: bool = True) -> dict[str, np.ndarray]:
        # only this switch: mkldnn.flags() would also reset its deterministic and TF32 flags
        torch.set_num_threads(n)
        torch.backends.mkldnn.enabled = use_onednn
        with torch.no_grad():
            return {k: v.numpy() for k, v in model(**{k: torch.from_numpy(v) for k, v in feed.items()}).items()}

    try:
        for feed in feeds:
            ref = run(feed, 1)
            _fold(report, run(feed, threads), ref)
            _fold(report, run(feed, 1, use_onednn=False), ref)
    finally:
        torch.set_num_threads(before)
        torch.backends.mkldnn.enabled = onednn
    return report
