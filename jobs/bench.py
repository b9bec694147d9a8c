"""The measuring of ``superfusion bench`` (``cli/bench.py`` parses its flags and calls ``bench``):
where a frame's time goes, and the inference backends side by side.

On N frames of a nuScenes-format dataset it times every stage of the pipeline -- decode
(the JPEG and the LiDAR files into a ``Frame``: ``NuScenesReader.frame``), preprocess
(``Engine.prepare``), inference, vectorise (``postprocess.vectorize`` with the
``MapPipeline``'s parameters), serialise (the REST body as JSON) -- and runs every backend
asked for on each frame's same inputs, interleaved frame by frame (the order rotates), so
that on a shared machine the ratios stay comparable. The reference is onnxruntime on
``--model`` ("ort", always run): every backend is scored by its max abs error on the
semantic / embedding / direction heads and its semantic argmax agreement with it.

Backends: ort, openvino-fp32, openvino-bf16 (``--model`` on that backend), ort-int8,
openvino-int8 (``--int8-model`` on onnxruntime / on OpenVINO, whose fp32 hint runs the
quantised convolutions in int8 and the rest in fp32). A backend whose extra is not installed
(OpenVINO: the openvino extra; torch eager: the train extra) is skipped: one line per missing
extra in the output, ``skipped_backends`` (name -> reason) in the JSON; so the defaults run on
a plain install (onnxruntime only).

``--torch-checkpoint C`` adds "torch-eager": the training checkpoint of the same network
run by torch in eager mode (fp32, no autograd, ``torch.set_num_threads(threads)``) on the
same inputs (needs the train extra).

The default backend is what ``--backend auto`` (the CLI default) takes, by its rule
(``runtime.engine.choose_auto``: of the candidates that agree with onnxruntime on these
frames, the one with the lowest median here): for ``--int8-model`` (what ships) OpenVINO
int8 or onnxruntime int8, OpenVINO counting only when it agrees with onnxruntime int8 on
>= ``runtime.registry.MIN_AGREEMENT["int8"]`` of the cells; for ``--model`` alone onnxruntime, OpenVINO fp32
or bf16 (a hint the CPU runs at another precision is left out, as auto leaves it out), those
agreeing on >= ``MIN_AGREEMENT["fp32"]`` (an int8 ``--model``: ``MIN_AGREEMENT["int8"]``). The backends,
their extras, precisions and auto's candidates are ``runtime.registry``'s.

Speed-ups: ``speedup_*_vs_ort_fp32`` are against onnxruntime on an fp32 export of the
network: ``--model`` when it is fp32, else the first ``--compare-model`` that is fp32 (an
int8 ``--model`` with none: null, ``ort_fp32_baseline_note`` says why);
``speedup_*_vs_reference`` are against onnxruntime on ``--model`` whatever it is.

``--compare-model`` (repeatable): other exports of the same network, e.g. ``superfusion
export --pooling scatter-add``, or the fp32 export of an int8 ``--model``; every fp32 / bf16
backend also runs each of them in the same interleaved loop, so the two poolings are timed
side by side on each backend. Their rows are named ``backend[label]``, the label being the
file's pooling (metadata ``superfusion.pooling``, "segment-sum" when absent) or, when that
is not unique, its file name; every row records its model and pooling.

FLOPs per frame (``graph_flops``, of each model file timed): effective FLOPs, 2 x the
multiply-accumulates of every Conv / ConvTranspose / MatMul / Gemm (and integer forms) as the
direct algorithm does them, with shapes from ONNX shape inference on the first frame's input
shapes (elementwise ops, pooling, resizing and the segment sums are not counted; needs the
``onnx`` package, else not reported), split into int8 (quantised) nodes and the rest. Peak
(``cpu_peak``, ``peak_model``): min(threads, cores) x clock x FLOPs per cycle and core of the
widest unit lscpu lists, per precision; a row's fraction (``peak_fraction``) is the fastest
its FLOPs could run (int8 nodes at the int8 peak, the rest at the backend's fp32 / bf16 one)
over its median time, capped at 1 (``fraction_of_peak_raw`` and ``peak_exceeded`` keep the
uncapped ratio). An assumption, stated in the output; bench/README.md.
"""
from __future__ import annotations

import importlib.util
import json
import os
import platform
import re
import subprocess
import sys
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from superfusion.runtime import registry
from superfusion.runtime.config import POOLING_KEY, QUANT_KEY

#: the backends ``--backends`` names (``runtime.registry``, in its order) and the default
#: set: every backend that runs the float export (``--model``)
BACKEND_CHOICES = registry.cli_choices("bench")
DEFAULT_BACKENDS = ",".join(n for n, s in registry.BACKENDS.items() if not s.quantized)
#: the reference row: onnxruntime on --model
REFERENCE = registry.reference().name
STAGES = ("decode", "preprocess", "inference", "vectorize", "serialize")
HEADS = ("semantic", "embedding", "direction")
MAC_OPS = ("Conv", "ConvTranspose", "MatMul", "Gemm")
#: integer MAC ops and the input positions of their data and weight operands
INT8_MAC_OPS = {"QLinearConv": (0, 3), "ConvInteger": (0, 1), "QLinearMatMul": (0, 3), "MatMulInteger": (0, 1)}
DEFAULT_POOLING = "segment-sum"
#: the row of a training checkpoint run by torch in eager mode (not an engine backend:
#: ``--torch-checkpoint``), the package it needs and the extra that installs it
TORCH_EAGER = "torch-eager"
TORCH_EAGER_NEEDS = ("torch", "train")


#: with more than one thread, the pause before each backend's timed run: onnxruntime's
#: intra-op threads keep spinning after a run returns, and measured here (2 threads, a quiet
#: 2-core machine) an OpenVINO run right after one took 38.6 ms instead of 29.7 (37.1 after
#: a 10 ms pause, 30.8 after 50 ms), which made every backend look slower at 2 threads (and the
#: stages timed after a run)
SETTLE_S = 0.05


def parse_backends(spec: str, int8_model: str | None) -> list[str]:
    from superfusion.runtime.errors import InputError

    names = [s.strip() for s in str(spec).split(",") if s.strip()]
    bad = [n for n in names if n not in BACKEND_CHOICES]
    if bad or not names:
        raise InputError("--backends", f"a comma-separated list of {', '.join(BACKEND_CHOICES)}", repr(spec))
    if any(_quantized(n) for n in names) and not int8_model:
        raise InputError("--int8-model", "an int8 .onnx path for the backends "
                         + ", ".join(n for n in names if _quantized(n)), "none")
    return [REFERENCE] + [n for n in dict.fromkeys(names) if n != REFERENCE]


def _quantized(row: str) -> bool:
    """Whether a row is a registry backend that runs the int8 export (``--int8-model``)."""
    spec = registry.BACKENDS.get(row)
    return spec is not None and spec.quantized


def missing_extra(backend: str) -> str | None:
    """Why ``backend`` cannot run on this install (the package of its extra is absent), or
    None when it can (``runtime.registry.missing``; torch eager: the train extra)."""
    if backend != TORCH_EAGER:
        return registry.missing(backend)
    module, extra = TORCH_EAGER_NEEDS
    try:
        found = importlib.util.find_spec(module) is not None
    except (ImportError, ValueError):  # in sys.modules without a spec: loaded, so present
        found = sys.modules.get(module) is not None
    if found:
        return None
    return f"the {extra} extra is not installed (no {module} package; pip install 'superfusion[{extra}]')"


def _engine(name: str, model: str, int8_model: str | None, threads: int, path: str | None = None):
    from superfusion.runtime.engine import Engine

    path = path or (int8_model if _quantized(name) and int8_model else model)
    # the engine's spelling of the backend ("openvino" runs an int8 file with its int8 kernels)
    return Engine(path, threads=threads, backend=registry.get(name).cli)


def _stats(ms: list[float]) -> dict:
    import numpy as np

    a = np.asarray(ms, float)
    return {"median_ms": float(np.median(a)), "p95_ms": float(np.percentile(a, 95)), "runs": int(a.size)}


def pooling_of(metadata: dict[str, str]) -> str:
    """An export's pooling from its ONNX metadata ("segment-sum" for files without the key)."""
    return metadata.get(POOLING_KEY, DEFAULT_POOLING)


def _compare_labels(paths: list[str], poolings: list[str], main_pooling: str) -> list[str]:
    """Row label of each --compare-model: its pooling when unique (and not --model's), else its file name."""
    labels = []
    for path, pool in zip(paths, poolings):
        unique = poolings.count(pool) == 1 and pool != main_pooling
        label = pool if unique else Path(path).name
        while label in labels:
            label += "'"
        labels.append(label)
    return labels


def bench(model: str | Path, dataroot: str | Path, version: str = "v1.0-mini", frames: int = 20, threads: int = 1,
          backends: str = DEFAULT_BACKENDS, int8_model: str | None = None, warmup: int = 2,
          progress: bool = True, compare_models: list[str] | None = None,
          torch_checkpoint: str | None = None) -> dict:
    """Run the benchmark of the module docstring; returns the JSON-able result."""
    _check_counts(frames, threads, warmup)
    names, skipped, torch_checkpoint = _runnable_backends(backends, int8_model, torch_checkpoint)
    compare_models = [str(c) for c in compare_models or []]
    _check_files(model, int8_model, compare_models)
    reader, tokens = _sample_tokens(dataroot, version, frames)
    load_before = os.getloadavg()
    t_start = time.perf_counter()
    arms = _build_arms(names, str(model), int8_model, compare_models, torch_checkpoint, threads)
    timed = _time_frames(reader, tokens, arms, str(model), threads, warmup, progress)
    cpu = cpu_peak()
    per_backend = _backend_rows(arms, timed, cpu, threads)
    auto, auto_int8 = _auto_choices(per_backend, arms.ref_quantized, timed.int8_agree)
    default = auto_int8 or auto
    per_backend[default]["default"] = True
    return _result(model=model, int8_model=int8_model, compare_models=compare_models, dataroot=dataroot,
                   version=version, tokens=tokens, threads=threads, warmup=warmup, arms=arms, timed=timed,
                   per_backend=per_backend, skipped=skipped, auto=auto, auto_int8=auto_int8, cpu=cpu,
                   load_before=load_before, t_start=t_start)


def _check_counts(frames: int, threads: int, warmup: int) -> None:
    """The counts of frames, threads and warm-up runs, each named with what it must be."""
    from superfusion.runtime.errors import InputError

    if not isinstance(frames, int) or frames < 1:
        raise InputError("--frames", "an integer >= 1", repr(frames))
    if not isinstance(threads, int) or threads < 1:
        raise InputError("--threads", "an integer >= 1", repr(threads))
    if not isinstance(warmup, int) or warmup < 0:
        raise InputError("--warmup", "an integer >= 0", repr(warmup))


def _runnable_backends(backends: str, int8_model: str | None,
                       torch_checkpoint: str | None) -> tuple[list[str], dict[str, str], str | None]:
    """The backends asked for that this install can run ("ort" first), the skipped ones
    (name -> why: a missing extra, as on a plain install without openvino) and the torch
    checkpoint (None when torch eager is skipped)."""
    names = parse_backends(backends, int8_model)
    skipped = {n: why for n in names if (why := missing_extra(n))}
    if torch_checkpoint is not None and (why := missing_extra(TORCH_EAGER)):
        skipped[TORCH_EAGER] = why
        torch_checkpoint = None
    return [n for n in names if n not in skipped], skipped, torch_checkpoint


def _check_files(model: str | Path, int8_model: str | None, compare_models: list[str]) -> None:
    """Every model file given exists (the flag named when one does not)."""
    from superfusion.runtime.errors import ModelError

    for flag, path in (("--model", model), ("--int8-model", int8_model),
                       *(("--compare-model", c) for c in compare_models)):
        if path is not None and not os.path.isfile(path):
            raise ModelError(f"{flag}: no such file {str(path)!r}")


def _sample_tokens(dataroot: str | Path, version: str, frames: int):
    """The dataset's reader and its first ``frames`` sample tokens (at least one)."""
    from superfusion.datasets.nuscenes import NuScenesReader
    from superfusion.runtime.errors import DatasetError, InputError

    try:
        reader = NuScenesReader(dataroot, version)
        tokens = reader.sample_tokens()[:frames]
    except DatasetError as e:
        raise InputError("--dataroot", f"a nuScenes-format dataset with version {version}", str(e)) from None
    if not tokens:
        raise InputError("--dataroot", "a dataset with at least one sample", f"no samples in {dataroot}")
    return reader, tokens


@dataclass
class _Arms:
    """What is timed: ``engines`` (row name -> an engine with ``run``), in row order;
    ``row_model`` the file each row runs; ``ref`` onnxruntime on --model (the reference);
    ``fp32_row`` the fp32 onnxruntime row the speed-ups are taken against (None: none)."""

    engines: dict[str, Any]
    row_model: dict[str, str]
    ref: Any
    ref_quantized: bool
    fp32_row: str | None

    @property
    def names(self) -> list[str]:
        return list(self.engines)


def _build_arms(names: list[str], model: str, int8_model: str | None, compare_models: list[str],
                torch_checkpoint: str | None, threads: int) -> _Arms:
    """The engines of every backend row, of every --compare-model on the fp32 / bf16
    backends and of torch eager, each checked to be the same network as --model."""
    from superfusion.runtime.errors import InputError, ModelError

    engines = {}
    for n in names:
        try:
            engines[n] = _engine(n, model, int8_model, threads)
        except ModelError as e:
            raise ModelError(f"--backends {n}: {e}") from None
    ref = engines[REFERENCE]
    ref_quantized = QUANT_KEY in ref.metadata
    # the fp32 onnxruntime row the speed-ups are taken against: --model when it is fp32, else
    # the first --compare-model that is an fp32 export of the same network
    arms = _Arms(engines, {n: str(int8_model if _quantized(n) else model) for n in names}, ref,
                 ref_quantized, None if ref_quantized else REFERENCE)
    for n, e in engines.items():
        if e.config != ref.config:
            raise InputError("--int8-model", "the int8 model of the same network as --model (same config)", n)
    if compare_models:
        _add_compare_models(arms, names, model, compare_models, threads)
    if torch_checkpoint is not None:
        engines[TORCH_EAGER] = _TorchEager(torch_checkpoint, threads)
        if engines[TORCH_EAGER].config != ref.config:
            raise InputError("--torch-checkpoint", "a checkpoint of --model's network (same config)", torch_checkpoint)
        arms.row_model[TORCH_EAGER] = str(torch_checkpoint)
    return arms


def _add_compare_models(arms: _Arms, names: list[str], model: str, compare_models: list[str], threads: int) -> None:
    """Rows ``backend[label]`` for each --compare-model on each fp32 / bf16 backend of
    ``names``; for an int8 --model the first fp32 one becomes the fp32 baseline."""
    from superfusion.runtime.engine import Engine
    from superfusion.runtime.errors import InputError, ModelError

    firsts = [Engine(c, threads=threads) for c in compare_models]  # (their ort runs, and their metadata)
    for c, e in zip(compare_models, firsts):
        if e.config != arms.ref.config:
            raise InputError("--compare-model", "an export of the same network as --model (same config)", c)
    labels = _compare_labels(compare_models, [pooling_of(e.metadata) for e in firsts], pooling_of(arms.ref.metadata))
    if arms.fp32_row is None:
        arms.fp32_row = next((f"{REFERENCE}[{label}]" for label, e in zip(labels, firsts) if QUANT_KEY not in e.metadata),
                             None)
    for c, label, first in zip(compare_models, labels, firsts):
        for n in [n for n in names if not _quantized(n)]:
            try:
                arms.engines[f"{n}[{label}]"] = first if n == REFERENCE else _engine(n, model, None, threads, path=c)
            except ModelError as e:
                raise ModelError(f"--compare-model {c} on {n}: {e}") from None
            arms.row_model[f"{n}[{label}]"] = c


@dataclass
class _Timed:
    """What the frame loop measured: wall and CPU ms per stage and per row, each row's max
    abs error and argmax agreement against "ort", the points per frame, OpenVINO int8's
    agreement with onnxruntime int8 and the effective FLOPs of each model file timed."""

    names: list[str]
    stage_ms: dict[str, list[float]] = field(default_factory=lambda: {s: [] for s in STAGES})
    # CPU time of the process beside the wall time: on a shared machine the wall time of a
    # stage also counts the time other jobs held the core
    stage_cpu: dict[str, list[float]] = field(default_factory=lambda: {s: [] for s in ("decode", "preprocess")})
    run_ms: dict[str, list[float]] = field(default_factory=dict)
    run_cpu: dict[str, list[float]] = field(default_factory=dict)
    err: dict[str, float] = field(default_factory=dict)
    agree: dict[str, list[float]] = field(default_factory=dict)
    points: list[int] = field(default_factory=list)
    int8_agree: dict[str, list[float]] = field(default_factory=dict)  # int8 candidate -> vs onnxruntime int8
    flops_of: dict[str, dict | None] = field(default_factory=dict)  # effective FLOPs of each model file timed
    flops_file: dict[str, str] = field(default_factory=dict)  # the file whose FLOPs each row counts

    def __post_init__(self):
        for n in self.names:
            self.run_ms[n], self.run_cpu[n], self.err[n], self.agree[n] = [], [], 0.0, []


def _time_frames(reader, tokens: list[str], arms: _Arms, model: str, threads: int, warmup: int,
                 progress: bool) -> _Timed:
    """The frame loop: decode and preprocess each frame, run every row on its inputs (the
    order rotating; warm-up runs and the FLOP count on the first frame), vectorise and
    serialise onnxruntime's outputs."""
    from tqdm import tqdm

    from superfusion.postprocess.pipeline import MapPipeline

    ref, names = arms.ref, arms.names
    pipeline = MapPipeline(ref)
    timed = _Timed(names)
    timed.flops_file = {n: model if n == TORCH_EAGER else arms.row_model[n] for n in names}

    def settle():  # at 2+ threads: the previous run's pool threads stop spinning (SETTLE_S)
        if threads > 1:
            time.sleep(SETTLE_S)

    for i, tok in enumerate(tqdm(tokens, unit="frame", file=sys.stderr, disable=not progress, desc="bench")):
        settle()  # before the stages timed here too
        frame, feed = _decode_and_prepare(reader, tok, ref, timed)
        if i == 0:
            for path in dict.fromkeys([model, *timed.flops_file.values()]):
                timed.flops_of[path] = graph_flops(path, feed)
            for _ in range(warmup):
                for e in arms.engines.values():
                    e.run(feed)
        outs = _run_rows(arms, feed, i, timed, settle)
        settle()
        _time_postprocess(outs[REFERENCE], frame, ref, pipeline, timed)
    return timed


def _decode_and_prepare(reader, tok: str, ref, timed: _Timed):
    """One frame read from the dataset and prepared for the network, both stages timed."""
    t0, c0 = time.perf_counter(), time.process_time()
    frame = reader.frame(tok, sweeps=ref.sweeps, skip_missing_sweeps=True, **ref.frame_options)
    t1, c1 = time.perf_counter(), time.process_time()
    feed = ref.prepare(frame)
    t2, c2 = time.perf_counter(), time.process_time()
    timed.stage_ms["decode"].append((t1 - t0) * 1e3)
    timed.stage_ms["preprocess"].append((t2 - t1) * 1e3)
    timed.stage_cpu["decode"].append((c1 - c0) * 1e3)
    timed.stage_cpu["preprocess"].append((c2 - c1) * 1e3)
    timed.points.append(int(len(feed["point_features"])))
    return frame, feed


def _run_rows(arms: _Arms, feed: dict, i: int, timed: _Timed, settle) -> dict[str, dict]:
    """Every row run once on ``feed`` (frame ``i``: the order rotated by i), timed and
    compared with the "ort" row; returns each row's outputs."""
    import numpy as np

    names = arms.names
    k = i % len(names)
    outs = {}
    for n in names[k:] + names[:k]:  # rotate who runs first
        settle()
        t, c = time.perf_counter(), time.process_time()
        outs[n] = arms.engines[n].run(feed)
        timed.run_ms[n].append((time.perf_counter() - t) * 1e3)
        timed.run_cpu[n].append((time.process_time() - c) * 1e3)
    a = outs[REFERENCE]
    for n in names:
        timed.err[n] = max(timed.err[n], *(float(np.abs(outs[n][h] - a[h]).max()) for h in HEADS))
        timed.agree[n].append(float((outs[n]["semantic"].argmax(1) == a["semantic"].argmax(1)).mean()))
    int8_ref = _int8_row(REFERENCE)
    if int8_ref in outs:  # what auto compares for the int8 file: its candidates against onnxruntime int8
        for s in registry.auto_candidates(True):
            if s.name in outs:
                timed.int8_agree.setdefault(s.name, []).append(
                    float((outs[s.name]["semantic"].argmax(1) == outs[int8_ref]["semantic"].argmax(1)).mean()))
    return outs


def _int8_row(name: str) -> str:
    """The int8 backend run by ``name``'s engine (onnxruntime: "ort-int8")."""
    cli = registry.get(name).cli
    return next(s.name for s in registry.BACKENDS.values() if s.quantized and s.cli == cli)


def _float_row(name: str) -> str:
    """The float backend whose engine runs ``name`` on an int8 file (OpenVINO int8: "openvino-fp32")."""
    cli = registry.get(name).cli
    return next(s.name for s in registry.BACKENDS.values() if not s.quantized and s.cli == cli)


def _time_postprocess(o: dict, frame, ref, pipeline, timed: _Timed) -> None:
    """The vectorise and serialise stages on onnxruntime's outputs ``o`` of ``frame``."""
    from superfusion.postprocess.formats import to_rest
    from superfusion.postprocess.vectorize import vectorize

    t3 = time.perf_counter()
    pred = vectorize(o["semantic"][0], o["embedding"][0], o["direction"][0], ref.grid, token=frame.token,
                     ego_pose=frame.ego_pose, **pipeline.vectorize_params)
    t4 = time.perf_counter()
    json.dumps(to_rest(pred, model_sha256=ref.sha256))
    t5 = time.perf_counter()
    timed.stage_ms["inference"].append(timed.run_ms[REFERENCE][-1])
    timed.stage_ms["vectorize"].append((t4 - t3) * 1e3)
    timed.stage_ms["serialize"].append((t5 - t4) * 1e3)


_NO_PEAK = {"peak_gflops": None, "effective_gflops": None, "fraction_of_peak": None,
            "fraction_of_peak_raw": None, "peak_exceeded": False}


def _backend_rows(arms: _Arms, timed: _Timed, cpu: dict, threads: int) -> dict[str, dict]:
    """The JSON row of every backend: timings, error and agreement against "ort", speed-ups,
    precision and the fraction of the modelled peak."""
    import numpy as np

    ref_ms = float(np.median(timed.run_ms[REFERENCE]))
    fp32_ms = float(np.median(timed.run_ms[arms.fp32_row])) if arms.fp32_row else None
    per_backend = {}
    for n in arms.names:
        e = arms.engines[n]
        s = _stats(timed.run_ms[n])
        quantized = QUANT_KEY in e.metadata or getattr(e._impl, "quantized", False)
        precision = "int8" if quantized or _quantized(n) else e.precision
        in_effect = getattr(e._impl, "precision_in_effect", precision)
        fl = timed.flops_of.get(timed.flops_file[n])
        # the quantised nodes run at the int8 peak; the rest (all of an fp32 run) at the float one
        by_precision = ({"int8": fl["by_precision"]["int8"] if quantized else 0,
                         "float": fl["by_precision"]["float"] + (0 if quantized else fl["by_precision"]["int8"])}
                        if fl else None)
        float_precision = "bf16" if in_effect == "bf16" else "fp32"
        peak = (peak_fraction(by_precision, s["median_ms"] * 1e-3, cpu["peak_gflops_per_core"], threads,
                              float_precision, cpu["cores"]) if by_precision else dict(_NO_PEAK))
        per_backend[n] = {
            **s, "median_cpu_ms": float(np.median(timed.run_cpu[n])), "max_abs_err_vs_ort_fp32": timed.err[n],
            "argmax_agreement": float(np.mean(timed.agree[n])),
            "argmax_agreement_min": float(np.min(timed.agree[n])),
            "speedup_vs_ort_fp32": fp32_ms / s["median_ms"] if fp32_ms else None,
            "speedup_vs_reference": ref_ms / s["median_ms"],
            "model": arms.row_model[n], "pooling": pooling_of(e.metadata), "precision": precision,
            "precision_in_effect": in_effect, "flops_by_precision": by_precision,
            "peak_precisions": {"int8": "int8", "float": float_precision}, **peak}
    return per_backend


def _auto_of(per_backend: dict[str, dict], rows: dict[str, str], bar: float, agreement=None) -> str:
    """What --backend auto (the CLI default) takes by its rule (``runtime.engine.choose_auto``:
    the fastest candidate that agrees with onnxruntime) on these frames' medians. ``rows``:
    auto's candidate name -> this table's row; returns the chosen row."""
    from superfusion.runtime.engine import choose_auto

    table = {}
    for cand, row in rows.items():
        r = per_backend.get(row)
        hinted = row in registry.BACKENDS and registry.BACKENDS[row].module == "openvino"  # a precision hint
        if r is None or (hinted and r["precision"] != "int8" and r["precision_in_effect"] != r["precision"]):
            continue  # not run, or a hint this CPU does not honour (auto skips it too)
        table[cand] = {"median_ms": r["median_ms"],
                       "argmax_agreement": (agreement or {}).get(row, r["argmax_agreement"])}
    return rows[choose_auto(table, bar)]


def _auto_choices(per_backend: dict[str, dict], ref_quantized: bool,
                  int8_agree: dict[str, list[float]]) -> tuple[str, str | None]:
    """auto's row for --model, and for --int8-model when its rows ran (else None): the
    reference and auto's candidates for that kind of file (``registry.auto_candidates``),
    each looked up as the row that runs it."""
    import numpy as np

    int8, fp32 = registry.MIN_AGREEMENT["int8"], registry.MIN_AGREEMENT["fp32"]
    if ref_quantized:  # --model is itself int8: its float rows run the int8 candidates (OpenVINO's int8 kernels)
        rows = {REFERENCE: REFERENCE, **{s.name: _float_row(s.name) for s in registry.auto_candidates(True)}}
        auto = _auto_of(per_backend, rows, int8)
    else:
        auto = _auto_of(per_backend, {REFERENCE: REFERENCE, **{s.name: s.name for s in registry.auto_candidates(False)}},
                        fp32)
    auto_int8 = None
    int8_ref = _int8_row(REFERENCE)
    if int8_ref in per_backend:  # the int8 file's rows agree with onnxruntime's int8 run, not with --model
        cands = registry.auto_candidates(True)
        auto_int8 = _auto_of(per_backend, {REFERENCE: int8_ref, **{s.name: s.name for s in cands}}, int8,
                             {int8_ref: 1.0, **{s.name: float(np.mean(int8_agree[s.name])) if int8_agree.get(s.name)
                                                else 0.0 for s in cands}})
    return auto, auto_int8


def _fp32_note(fp32_row: str | None, row_model: dict[str, str]) -> str:
    """What the fp32 speed-ups are taken against, or why they are not computed."""
    if fp32_row == REFERENCE:
        return "onnxruntime on --model (fp32)"
    if fp32_row:
        return f"onnxruntime on the fp32 export {row_model[fp32_row]} (--compare-model), not on the int8 --model"
    return ("not computed: --model is an int8 export and no --compare-model is an fp32 export of the same "
            "network (superfusion export --checkpoint CKPT --out FP32.onnx writes one)")


def _openvino_version() -> str | None:
    try:
        import openvino
    except ImportError:
        return None
    return openvino.__version__


def _result(*, model, int8_model, compare_models, dataroot, version, tokens, threads, warmup, arms: _Arms,
            timed: _Timed, per_backend, skipped, auto, auto_int8, cpu, load_before, t_start) -> dict:
    """The JSON-able result of ``bench`` (bench/README.md reads its keys)."""
    import numpy as np

    default = auto_int8 or auto
    fp32_row, row_model, stage_ms, stage_cpu = arms.fp32_row, arms.row_model, timed.stage_ms, timed.stage_cpu
    fp32_note = _fp32_note(fp32_row, row_model)
    ov_version = _openvino_version()
    return {
        "model": str(model), "int8_model": str(int8_model) if int8_model else None,
        "compare_models": compare_models,
        "dataroot": str(dataroot), "version": version, "frames": len(tokens), "threads": threads,
        "preprocess_kernels": _kernels_name(),
        "warmup_runs": warmup, "points_per_frame_median": float(np.median(timed.points)),
        "default_backend": default,
        "default_rule": "--backend auto on " + ("--int8-model (what ships)" if auto_int8 else "--model"),
        "openvino_int8_vs_ort_int8_agreement": (float(np.mean(timed.int8_agree["openvino-int8"]))
                                                if timed.int8_agree.get("openvino-int8") else None),
        "stages_ms": {s: float(np.median(v)) for s, v in stage_ms.items()},
        "stages_p95_ms": {s: float(np.percentile(v, 95)) for s, v in stage_ms.items()},
        "stages_cpu_ms": {s: float(np.median(v)) for s, v in stage_cpu.items()},
        "preprocess_share_of_default_inference": {
            "wall": float(np.median(stage_ms["preprocess"])) / per_backend[default]["median_ms"],
            "cpu": float(np.median(stage_cpu["preprocess"])) / per_backend[default]["median_cpu_ms"]},
        "backends": per_backend,
        "skipped_backends": skipped,
        "speedup_default_vs_ort_fp32": per_backend[default]["speedup_vs_ort_fp32"],
        "ort_fp32_baseline": {"row": fp32_row, "model": row_model[fp32_row]} if fp32_row else None,
        "ort_fp32_baseline_note": fp32_note,
        "speedup_default_vs_reference": per_backend[default]["speedup_vs_reference"],
        "auto_choice": auto, "speedup_auto_vs_ort_fp32": per_backend[auto]["speedup_vs_ort_fp32"],
        "auto_choice_int8": auto_int8, "auto_min_agreement": registry.MIN_AGREEMENT["fp32"],
        "auto_min_agreement_int8": registry.MIN_AGREEMENT["int8"],
        "speedup_default_vs_torch_eager": (per_backend[TORCH_EAGER]["median_ms"] / per_backend[default]["median_ms"]
                                           if TORCH_EAGER in per_backend else None),
        "reference": "onnxruntime on --model (for an int8 --model that is onnxruntime's int8 execution)",
        "reference_quantized": arms.ref_quantized,
        "flops_per_frame": timed.flops_of.get(str(model)), "flops_per_frame_by_model": timed.flops_of, "cpu": cpu,
        "timed": "interleaved frame by frame, the backend order rotating; inference = the network call on "
                 "prepared inputs; the stages' inference is onnxruntime's on --model"
                 + (f"; a {SETTLE_S * 1e3:.0f} ms pause (untimed) before each backend's run, so that the "
                    "previous one's spinning threads have stopped" if threads > 1 else ""),
        "load_avg_before": list(load_before), "load_avg_after": list(os.getloadavg()),
        "wall_s": time.perf_counter() - t_start, "python": platform.python_version(),
        "onnxruntime": __import__("onnxruntime").__version__, "openvino": ov_version,
    }


class _TorchEager:
    """A training checkpoint run by torch in eager mode, with an engine's ``run`` (numpy
    feeds in, numpy outputs out)."""

    def __init__(self, checkpoint: str | Path, threads: int):
        import torch

        from superfusion.export.train import model_from_checkpoint

        torch.set_num_threads(int(threads))
        self.model, self.config = model_from_checkpoint(checkpoint)
        self.metadata: dict[str, str] = {}
        self.precision = "fp32"
        self._impl = None

    def run(self, feed: dict) -> dict:
        import numpy as np
        import torch

        with torch.inference_mode():
            out = self.model(**{k: torch.from_numpy(np.ascontiguousarray(v)) for k, v in feed.items()})
        return {k: v.float().numpy() for k, v in out.items()}


def graph_flops(model: str | Path, feed: dict) -> dict | None:
    """Effective FLOPs of one frame: 2 x MACs of the MAC_OPS / INT8_MAC_OPS nodes of the ONNX
    graph counted as the direct algorithm does them, shapes by ONNX shape inference with the
    graph inputs fixed to ``feed``'s shapes; None without the ``onnx`` package.

    ``by_precision`` splits them: "int8" the quantised nodes (a QDQ node whose data and weight
    inputs both come from DequantizeLinear, or an integer op), "float" the rest (what runs at
    the backend's fp32 / bf16 precision). ``winograd_eligible``: the part in 3x3 stride-1
    convolutions, which a Winograd kernel computes with 2.25-5x fewer multiplies than counted
    (the count stays the direct one: an "effective" FLOP rate)."""
    try:
        import onnx
        from onnx import shape_inference
    except ImportError:
        return None
    import numpy as np

    m = onnx.load(str(model))
    for i in m.graph.input:
        if i.name in feed:
            for d, n in zip(i.type.tensor_type.shape.dim, feed[i.name].shape):
                d.ClearField("dim_param")
                d.dim_value = int(n)
    m = shape_inference.infer_shapes(m, data_prop=True)
    shapes: dict[str, list[int]] = {t.name: list(t.dims) for t in m.graph.initializer}
    for vi in [*m.graph.value_info, *m.graph.input, *m.graph.output]:
        tt = vi.type.tensor_type
        if tt.HasField("shape") and all(d.HasField("dim_value") for d in tt.shape.dim):
            shapes[vi.name] = [d.dim_value for d in tt.shape.dim]
    producer = {o: n.op_type for n in m.graph.node for o in n.output}
    by_op: dict[str, int] = {}
    by_precision = {"int8": 0, "float": 0}
    winograd = 0
    unknown = 0
    for n in m.graph.node:
        if n.op_type not in MAC_OPS and n.op_type not in INT8_MAC_OPS:
            continue
        data, weight = INT8_MAC_OPS.get(n.op_type, (0, 1))
        try:
            out, a, w = shapes[n.output[0]], shapes[n.input[data]], shapes[n.input[weight]]
        except (KeyError, IndexError):
            unknown += 1
            continue
        attrs = {x.name: onnx.helper.get_attribute_value(x) for x in n.attribute}
        op = {"QLinearConv": "Conv", "ConvInteger": "Conv", "QLinearMatMul": "MatMul",
              "MatMulInteger": "MatMul"}.get(n.op_type, n.op_type)
        if op == "Conv":  # w (Cout, Cin/g, kh, kw)
            macs = int(np.prod(out)) * int(np.prod(w[1:]))
        elif op == "ConvTranspose":  # w (Cin, Cout/g, kh, kw)
            macs = int(np.prod(a)) * int(np.prod(w[1:]))
        elif op == "MatMul":
            macs = int(np.prod(out)) * int(a[-1])
        else:  # Gemm
            macs = int(np.prod(out)) * int(a[0] if attrs.get("transA", 0) else a[-1])
        by_op[op] = by_op.get(op, 0) + 2 * macs
        int8 = n.op_type in INT8_MAC_OPS or all(producer.get(n.input[i]) == "DequantizeLinear" for i in (0, 1))
        by_precision["int8" if int8 else "float"] += 2 * macs
        if (op == "Conv" and list(w[2:]) == [3, 3] and all(v == 1 for v in attrs.get("strides", [1]))
                and all(v == 1 for v in attrs.get("dilations", [1])) and attrs.get("group", 1) == 1):
            winograd += 2 * macs
    return {"flops": int(sum(by_op.values())), "by_op": by_op, "by_precision": by_precision,
            "winograd_eligible": winograd, "nodes_without_shapes": unknown,
            "how": "effective FLOPs: 2 x MACs of Conv/ConvTranspose/MatMul/Gemm (and their integer forms) in the "
                   "ONNX graph as a direct convolution / product does them (a Winograd kernel does fewer "
                   "multiplies), shapes from ONNX shape inference on the first frame's inputs"}


def peak_model(flags: set[str], ghz: float) -> dict:
    """FLOPs per cycle and core for fp32, bf16 and int8 work on a CPU with these lscpu flags,
    each with how it was derived: the widest unit the flags name with every port busy on its
    widest multiply-add (int8: 2 ops per 8-bit MAC), an upper bound for that unit."""
    if "avx512f" in flags:
        fp32 = (64, "AVX-512: 2 FMA units x 16 fp32 lanes x 2")
    elif "avx2" in flags and "fma" in flags:
        fp32 = (32, "AVX2: 2 FMA units x 8 fp32 lanes x 2")
    elif "avx" in flags:
        fp32 = (16, "AVX without FMA: 8-lane multiply + 8-lane add")
    else:
        fp32 = (8, "SSE: 4-lane multiply + 4-lane add")
    if "amx_bf16" in flags:
        bf16 = (1024, "AMX-BF16: 1024 bf16 FLOPs/cycle")
    elif "avx512_bf16" in flags:
        bf16 = (128, "AVX512-BF16: 2 units x 32 bf16 pairs x 2")
    else:
        bf16 = (fp32[0], "no bf16 unit: runs at the fp32 peak")
    if "amx_int8" in flags:
        int8 = (2048, "AMX-INT8: 2048 int8 ops/cycle")
    elif "avx512_vnni" in flags or "avx512bw" in flags:
        int8 = (256, "AVX-512 " + ("VNNI vpdpbusd" if "avx512_vnni" in flags else "BW vpmaddubsw")
                + ": 2 units x 64 int8 MACs x 2")
    elif "avx2" in flags:
        int8 = (128, ("AVX-VNNI vpdpbusd" if "avx_vnni" in flags else "AVX2 vpmaddubsw")
                + ": 2 units x 32 int8 MACs x 2 = 4 x fp32")
    else:
        int8 = (4 * fp32[0], "SSSE3 pmaddubsw: assumed 4 x fp32")
    units = {"fp32": fp32, "bf16": bf16, "int8": int8}
    return {"flops_per_cycle_per_core": {k: v[0] for k, v in units.items()},
            "units": {k: v[1] for k, v in units.items()},
            "peak_gflops_per_core": {k: v[0] * ghz for k, v in units.items()}}


def cpu_peak() -> dict:
    """Estimated peak GFLOP/s per core for fp32, bf16 and int8 work (``peak_model``): the clock
    (lscpu's max MHz, else /proc/cpuinfo) x FLOPs per cycle of the widest unit in lscpu's flags."""
    try:
        text = subprocess.run(["lscpu"], capture_output=True, text=True, timeout=10).stdout
    except (OSError, subprocess.SubprocessError):
        text = ""
    m = re.search(r"Flags:\s*(.*)", text)
    flags = set(m.group(1).split()) if m else set()
    m = re.search(r"CPU max MHz:\s*([\d.]+)", text)
    ghz, clock = (float(m.group(1)) / 1e3, "lscpu 'CPU max MHz'") if m else (None, "")
    if ghz is None:
        try:
            m = re.search(r"cpu MHz\s*:\s*([\d.]+)", Path("/proc/cpuinfo").read_text())
        except OSError:
            m = None
        ghz, clock = (float(m.group(1)) / 1e3, "/proc/cpuinfo 'cpu MHz'") if m else (2.0, "assumed 2.0 GHz")
    units = peak_model(flags, ghz)
    model = re.search(r"Model name:\s*(.*)", text)
    return {"cpu": model.group(1).strip() if model else platform.processor(), "cores": os.cpu_count(),
            "ghz": ghz, **units,
            "assumption": f"peak = min(threads, cores) x {ghz:.2f} GHz ({clock}) x FLOPs/cycle/core of the widest "
                          "unit in lscpu's flags, per precision: "
                          + "; ".join(f"{k} {units['flops_per_cycle_per_core'][k]} ({units['units'][k]})"
                                      for k in ("fp32", "bf16", "int8"))
                          + "; a backend's quantised nodes count at the int8 peak, the rest at its fp32 / bf16 "
                            "one; effective FLOPs (direct-convolution count); the fraction is capped at 1"}


def peak_fraction(flops_by_precision: dict[str, float], seconds: float, peak_gflops_per_core: dict[str, float],
                  threads: int, float_precision: str = "fp32", cores: int | None = None) -> dict:
    """How close ``seconds`` per frame comes to the modelled peak: the fastest the frame's
    FLOPs could run, each part at its own unit's peak (``by_precision``: "int8" at the int8
    peak, "float" at ``float_precision``'s), over the measured time.

    ``fraction_of_peak`` is capped at 1 by construction; ``fraction_of_peak_raw`` is the
    uncapped ratio and ``peak_exceeded`` says when the cap was hit (the model is then wrong
    for this CPU or kernel: a Winograd convolution does fewer multiplies than the direct
    count, or the core runs above the clock read). ``peak_gflops`` is the blended peak of
    this mix of precisions; ``effective_gflops`` the measured effective rate."""
    n = max(1, min(int(threads), int(cores or threads)))
    parts = {"int8": float(flops_by_precision.get("int8", 0)), "float": float(flops_by_precision.get("float", 0))}
    total = sum(parts.values())
    best_s = (parts["int8"] / (peak_gflops_per_core["int8"] * 1e9 * n)
              + parts["float"] / (peak_gflops_per_core[float_precision] * 1e9 * n))
    if total <= 0 or seconds <= 0 or best_s <= 0:
        return {"peak_gflops": None, "effective_gflops": None, "fraction_of_peak": None,
                "fraction_of_peak_raw": None, "peak_exceeded": False}
    raw = best_s / seconds
    return {"peak_gflops": total / best_s / 1e9, "effective_gflops": total / seconds / 1e9,
            "fraction_of_peak": min(1.0, raw), "fraction_of_peak_raw": raw, "peak_exceeded": raw > 1.0}


def _kernels_name() -> str:
    """Which path built the preprocessing's indices: "numba <version>" (runtime.kernels) or "numpy"."""
    from superfusion.runtime import kernels

    if not kernels.available():
        return "numpy"
    from importlib.metadata import version

    return f"numba {version('numba')}"


def skipped_lines(skipped: dict[str, str]) -> list[str]:
    """One line per reason: the backends skipped for it (a missing extra)."""
    by_reason: dict[str, list[str]] = {}
    for n, why in skipped.items():
        by_reason.setdefault(why, []).append(n)
    return [f"skipped {', '.join(ns)}: {why}" for why, ns in by_reason.items()]


def table(r: dict) -> str:
    """The readable summary printed by ``superfusion bench``."""
    fl = r["flops_per_frame"]
    lines = [f"superfusion bench: {r['model']} on {r['dataroot']} ({r['frames']} frames, {r['threads']} thread(s), "
             f"median {r['points_per_frame_median']:.0f} points in the network's view)",
             f"CPU: {r['cpu']['cpu']}, {r['cpu']['cores']} cores; load average {r['load_avg_before'][0]:.1f} -> "
             f"{r['load_avg_after'][0]:.1f}; preprocessing kernels: {r.get('preprocess_kernels', '?')}",
             *skipped_lines(r.get("skipped_backends", {})),
             "", "| stage | median ms | p95 ms | CPU ms |", "|---|---:|---:|---:|"]
    cpu_ms = r.get("stages_cpu_ms", {})
    for s, v in r["stages_ms"].items():
        lines.append(f"| {s}{' (ort)' if s == 'inference' else ''} | {v:.1f} | "
                     f"{r['stages_p95_ms'][s]:.1f} | {f'{cpu_ms[s]:.1f}' if s in cpu_ms else '-'} |")
    lines += ["", "| backend | median ms | p95 ms | CPU ms | vs ort | max abs err vs ort | argmax agreement "
              "| % of peak | pooling |", "|---|---:|---:|---:|---:|---:|---:|---:|---|"]
    for n, b in r["backends"].items():
        frac = f"{100 * b['fraction_of_peak']:.1f} % of {b['peak_gflops']:.0f}" if b["fraction_of_peak"] else "-"
        if b.get("peak_exceeded"):
            frac += f" (capped; {100 * b['fraction_of_peak_raw']:.0f} % uncapped)"
        lines.append(f"| {n} | {b['median_ms']:.1f} | {b['p95_ms']:.1f} | {b['median_cpu_ms']:.1f} | "
                     f"x{b['speedup_vs_reference']:.2f} | "
                     f"{b['max_abs_err_vs_ort_fp32']:.2g} | {100 * b['argmax_agreement']:.2f} % | {frac} | "
                     f"{b['pooling']} |")
    lines.append("")
    if fl:
        lines.append(f"FLOPs per frame: {fl['flops'] / 1e9:.2f} G, of which {fl['by_precision']['int8'] / 1e9:.2f} G "
                     f"in int8 nodes and {fl['winograd_eligible'] / 1e9:.2f} G in 3x3 stride-1 convolutions "
                     f"({fl['how']})")
    lines.append(f"peak: {r['cpu']['assumption']}")
    capped = [n for n, b in r["backends"].items() if b.get("peak_exceeded")]
    if capped:
        lines.append(f"% of peak capped at 100 % for {', '.join(capped)}: measured faster than the peak model allows "
                     "(a Winograd convolution does fewer multiplies than the direct count, or the core runs above "
                     "the clock read)")
    extra = (f", x{r['speedup_default_vs_torch_eager']:.2f} vs torch eager"
             if r.get("speedup_default_vs_torch_eager") else "")
    if r.get("speedup_default_vs_ort_fp32") is not None:
        vs = f"x{r['speedup_default_vs_ort_fp32']:.2f} vs ort fp32 ({r['ort_fp32_baseline_note']})"
    else:
        vs = (f"speedup vs ort fp32 {r['ort_fp32_baseline_note']}; x{r['speedup_default_vs_reference']:.2f} vs ort "
              "on the int8 --model")
    lines.append(f"default backend ({r['default_rule']}): {r['default_backend']}, {vs}{extra}")
    share = r["preprocess_share_of_default_inference"]
    lines.append(f"preprocess / default inference: {100 * share['wall']:.0f} % of the wall time, "
                 f"{100 * share['cpu']:.0f} % of the CPU time")
    if r.get("openvino_int8_vs_ort_int8_agreement") is not None:
        lines.append(f"OpenVINO int8 vs onnxruntime int8 argmax agreement: "
                     f"{100 * r['openvino_int8_vs_ort_int8_agreement']:.2f} % (auto needs "
                     f"{100 * r['auto_min_agreement_int8']:.0f} %)")
    return "\n".join(lines)
