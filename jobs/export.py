"""The export job of ``superfusion export`` (``cli/export.py`` parses its flags and calls
``export_model``): a checkpoint (or a random-init preset) -> one ONNX graph, checked.

Steps: rebuild the network (``load_model``), export it with ``export.onnx_export.export_onnx``
(onnx.checker and the reducing-scatter guard run there) with provenance metadata; then the
parity check torch vs onnxruntime on toy frames (``toy_feeds``) and, with a calibration
dataset, simulated frames (``_parity``, judged against torch's own spread between thread
counts for the public network: ``_judge``); with ``quantize="int8"`` the int8 model and its
report (``_int8``). Each step prints its lines through ``log`` and fills its part of the
report dict that ``export_model`` returns.

The export package (torch) is imported only inside the functions, so importing this module
loads no torch (tests/test_layers.py).
"""
from __future__ import annotations

import time
from pathlib import Path

from superfusion.evaluation.quantized import compare_int8, iou_table, sim_feeds, split_tokens
from superfusion.runtime.errors import ConfigError


# ---- model ---------------------------------------------------------------------------
def load_model(checkpoint: str | None = None, preset: str | None = None, variant: str = "superfusion",
               random_init: bool = False, seed: int = 0):
    """(model in eval mode, checkpoint dict or None) from ``checkpoint`` or, with
    ``random_init``, ``preset`` / ``variant`` with torch seeded by ``seed``."""
    import torch

    from superfusion.export.model import build_model
    from superfusion.export.train import trained_model
    from superfusion.runtime.config import preset as preset_config

    if checkpoint:
        return trained_model(checkpoint)
    if not random_init:
        raise ConfigError("--preset: only with --random-init (a trained model comes with --checkpoint)")
    if preset is None:
        raise ConfigError("export: expected a checkpoint or a preset, got neither")
    torch.manual_seed(seed)
    return build_model(preset_config(preset, variant)).eval(), None


# ---- frames --------------------------------------------------------------------------
def toy_feeds(cfg, cache=None) -> tuple[list[dict], list[str]]:
    """Network inputs of toy frames: three jittered rigs with 20k points, one with none."""
    from superfusion.export.toy import toy_sample
    from superfusion.runtime.inputs import network_inputs

    feeds, names = [], []
    for seed, n in ((1, 20000), (2, 20000), (3, 20000), (1, 0)):
        s = toy_sample(cfg, seed)
        feeds.append(network_inputs([(s.image, s.K, s.cam_to_ego, s.points[:n])], cfg, cache))
        names.append(f"toy-{seed}/{n}pts")
    return feeds, names


# ---- steps ---------------------------------------------------------------------------
def _export(model, ck, checkpoint: str | None, out: Path, pooling: str, log) -> dict:
    """Write the ONNX graph (stale external weights removed) and start the report."""
    from superfusion.export.metadata import export_metadata
    from superfusion.export.onnx_export import drop_stale_external_data, export_onnx

    cfg = model.cfg
    t0 = time.perf_counter()
    export_onnx(model, out, metadata=export_metadata(ck, checkpoint), pooling=pooling)
    drop_stale_external_data(out)
    size = out.stat().st_size
    guard = ("no reducing scatter" if pooling == "segment-sum"
             else "pooling: ScatterElements(reduction=add), no reducing ScatterND")
    log(f"exported {cfg.preset}/{cfg.variant} -> {out} ({size / 2 ** 20:.1f} MiB, "
        f"{time.perf_counter() - t0:.0f} s); onnx.checker passed; {guard}")
    return {"model": str(out), "bytes": size, "preset": cfg.preset, "variant": cfg.variant, "pooling": pooling}


def _split_unjudged(model, out: Path, feeds: list[dict], names: list[str],
                    threads: tuple[int, ...]) -> tuple[list[dict], list[str], dict]:
    """The public network with no LiDAR point: its whole LiDAR BEV is constant, so every
    max-unpooling window of the prediction block is a tie that float rounding breaks (their
    own code too, on another CPU). Such frames are taken out of the judged ones; their argmax
    agreement is reported, not judged (docs/public-model.md)."""
    from superfusion.export.onnx_export import parity

    empty = [i for i, f in enumerate(feeds) if not float(f["point_features"][:, -1].sum())]
    if not empty or len(empty) >= len(feeds):
        return feeds, names, {}
    unjudged = {names[i]: parity(model, out, [feeds[i]], threads=threads, repeats=1)["argmax_agreement"]
                for i in empty}
    feeds = [f for i, f in enumerate(feeds) if i not in empty]
    names = [n for i, n in enumerate(names) if i not in empty]
    return feeds, names, unjudged


def _parity(model, out: Path, reader, tokens: list[str], sim_parity_frames: int, threads_max: int,
            tol: float, log) -> dict:
    """Torch vs onnxruntime at 1 and ``threads_max`` threads on the toy frames and the first
    ``sim_parity_frames`` simulated ones; the report's "parity" part (its "pass": the verdict)."""
    from superfusion.export.onnx_export import parity, torch_envelope
    from superfusion.export.parity import ENVELOPE_MARGIN, PARITY_AGREEMENT, envelope_line, parity_line, parity_ok
    from superfusion.runtime.engine import Engine

    cfg = model.cfg
    threads = tuple(sorted({1, threads_max}))
    engine = Engine(out, threads=1)
    feeds, names = toy_feeds(cfg, engine.frustums)
    if reader is not None:
        sim = tokens[:max(0, sim_parity_frames)]
        feeds += sim_feeds(engine, reader, sim)
        names += [f"sim-{t[:8]}" for t in sim]
    unjudged: dict = {}
    if cfg.architecture == "public":
        feeds, names, unjudged = _split_unjudged(model, out, feeds, names, threads)
    rep = parity(model, out, feeds, threads=threads)
    envelope = None
    if (cfg.architecture == "public" and max(threads) > 1) or not parity_ok(rep, tol):
        # the public network: its max-unpooling makes the outputs jump where torch's own
        # rounding moves a near-tied window. Any network past the plain bound (an ImageNet
        # trunk's deep depthwise stack reached 1.2e-4 on sim-v4's superfusion arm): judged
        # against how far torch moves under other threads and kernels
        envelope = torch_envelope(model, feeds, threads=max(threads))
        log(envelope_line(envelope))
    ok = parity_ok(rep, tol, envelope)
    log(parity_line(rep, threads, len(feeds)))
    for n, agree in unjudged.items():
        log(f"parity, not judged: {n} (no LiDAR point: the public network's max-unpooling ties), "
            f"argmax agreement {100 * agree:.3f} %")
    rule = (f"max abs err <= {tol:g}, argmax >= {100 * PARITY_AGREEMENT:.1f} %" if envelope is None else
            f"max abs err <= max({tol:g}, 2x torch's own), argmax >= min({100 * PARITY_AGREEMENT:.1f} %, "
            f"torch's own - {100 * ENVELOPE_MARGIN:g} points)")
    log(f"parity: {'PASS' if ok else 'FAIL'} ({rule}, bit-identical repeats)")
    return {**rep, "frames": names, "threads": list(threads), "pass": ok,
            "not_judged": unjudged, "torch_envelope": envelope}


def _int8_frames(reader, tokens: list[str], calib_frames: int, calib_scenes, eval_scenes,
                 eval_frames: int) -> tuple[list[str], list[str], str]:
    """(calibration tokens, held-out tokens, note): the calibration frames spread over
    ``calib_scenes`` (default: the first frames), the held-out ones after them or spread
    over ``eval_scenes``; with none left, the calibration frames (the note says so)."""
    cal_pool = reader.sample_tokens(scenes=calib_scenes) if calib_scenes else tokens
    if calib_scenes:  # spread the calibration frames over the scenes
        step = max(1, len(cal_pool) // max(1, calib_frames))
        cal_pool = cal_pool[::step]
    cal, held = split_tokens(cal_pool, calib_frames, eval_frames)
    if eval_scenes:
        held = reader.sample_tokens(scenes=eval_scenes)
        held = held[::max(1, len(held) // max(1, eval_frames))][:eval_frames]
    note = ""
    if not held:
        held, note = cal, " (no held-out frames left: evaluated on the calibration frames)"
    return cal, held, note


def _int8(out: Path, reader, tokens: list[str], calib_frames: int, calib_scenes, eval_scenes, eval_frames: int,
          threads: int, activations: str, log) -> dict:
    """Write ``<out stem>.int8.onnx`` calibrated on simulated frames and compare it with the
    fp32 model on held-out frames; the report's "int8" part."""
    from superfusion.export.quantize import quantize_int8
    from superfusion.runtime.engine import Engine

    cal, held, note = _int8_frames(reader, tokens, calib_frames, calib_scenes, eval_scenes, eval_frames)
    int8_path = out.with_name(out.stem + ".int8.onnx")
    engine = Engine(out, threads=threads)
    summary = quantize_int8(out, int8_path, sim_feeds(engine, reader, cal), activations=activations)
    log(f"int8 -> {int8_path} ({summary['int8_bytes'] / 2 ** 20:.1f} MiB, fp32 "
        f"{summary['fp32_bytes'] / 2 ** 20:.1f} MiB); quantised "
        f"{summary['quantizable_nodes'] - summary['fp32_kept_nodes']}"
        f" of {summary['quantizable_nodes']} Conv/MatMul/Gemm; fp32 ops {summary['fp32_ops']}; "
        f"{activations} activations, calibrated on {len(cal)} frames")
    cmp = compare_int8(out, int8_path, reader, held, threads=threads)
    log(f"int8 vs fp32 on {len(held)} held-out frames{note}:")
    log(iou_table(cmp))
    log(f"argmax agreement int8 vs fp32: mean {100 * cmp['argmax_agreement_mean']:.2f} %, "
        f"min {100 * cmp['argmax_agreement_min']:.2f} %; semantic logits: correlation >= "
        f"{cmp['semantic_logit_corr_min']:.5f}, max abs diff {100 * cmp['semantic_max_rel_err']:.2f} % "
        f"of their range; median latency fp32 {cmp['median_ms_fp32']:.1f} ms, "
        f"int8 {cmp['median_ms_int8']:.1f} ms at {threads} threads: speedup x{cmp['speedup']:.2f}")
    return {"path": str(int8_path), **summary, **cmp, "note": note.strip(" ()")}


def _fp16_weights(out: Path, reader, tokens: list[str], calib_frames: int, calib_scenes, eval_scenes,
                  eval_frames: int, threads: int, log) -> dict:
    """Write ``<out stem>.fp16w.onnx`` (``export.quantize.half_weights``) and, with a dataset,
    compare it with the fp32 model on the held-out frames the int8 report would use; the
    report's "fp16_weights" part."""
    from superfusion.export.quantize import half_weights

    path = out.with_name(out.stem + ".fp16w.onnx")
    summary = half_weights(out, path)
    log(f"fp16 weights -> {path} ({summary['fp16_bytes'] / 2 ** 20:.1f} MiB, fp32 "
        f"{summary['fp32_bytes'] / 2 ** 20:.1f} MiB); {summary['tensors_fp16']} weight tensors stored in float16, "
        f"{summary['tensors_fp32']} small ones kept; float32 arithmetic")
    if reader is None:
        return {"path": str(path), **summary}
    _, held, note = _int8_frames(reader, tokens, calib_frames, calib_scenes, eval_scenes, eval_frames)
    cmp = compare_int8(out, path, reader, held, threads=threads)
    log(f"fp16 weights vs fp32 on {len(held)} held-out frames{note}: argmax agreement mean "
        f"{100 * cmp['argmax_agreement_mean']:.2f} %, min {100 * cmp['argmax_agreement_min']:.2f} %; mean IoU change "
        + ", ".join(f"{k} {100 * v:+.2f}" for k, v in cmp["iou_delta"]["mean"].items()) + " points")
    return {"path": str(path), **summary, **cmp, "note": note.strip(" ()")}


def export_model(out: str | Path, checkpoint: str | None = None, preset: str | None = None,
                 variant: str = "superfusion", random_init: bool = False, seed: int = 0,
                 pooling: str = "segment-sum", quantize: str = "none", int8_activations: str = "int8",
                 calib_dataroot: str | None = None, calib_version: str = "v1.0-mini", calib_frames: int = 8,
                 calib_scenes: list[str] | None = None, eval_scenes: list[str] | None = None,
                 eval_frames: int = 16, sim_parity_frames: int = 3, threads: int = 2, tol: float | None = None,
                 check_parity: bool = True, log=print) -> dict:
    """Export the model to ``out``, check it and (``quantize="int8"``) quantise it; returns
    the report: the model file, its size, preset, variant and pooling, and with
    ``check_parity`` a "parity" part (its "pass" is the verdict), with int8 an "int8" part, with
    fp16-weights an "fp16_weights" part.
    ``tol`` (None: ``export.parity.PARITY_TOL``) is the max abs error allowed on any output."""
    if quantize == "int8" and not calib_dataroot:
        raise ConfigError("--quantize int8: needs --calib-dataroot (calibration on simulated frames)")
    if threads < 1:
        raise ConfigError(f"--threads: expected >= 1, got {threads}")
    if tol is None:
        from superfusion.export.parity import PARITY_TOL

        tol = PARITY_TOL
    out = Path(out)
    out.parent.mkdir(parents=True, exist_ok=True)
    model, ck = load_model(checkpoint, preset, variant, random_init, seed)
    report = _export(model, ck, checkpoint, out, pooling, log)
    reader = None
    tokens: list[str] = []
    if calib_dataroot:
        from superfusion.datasets.nuscenes import NuScenesReader

        reader = NuScenesReader(calib_dataroot, calib_version)
        tokens = reader.sample_tokens()
    if check_parity:
        report["parity"] = _parity(model, out, reader, tokens, sim_parity_frames, threads, tol, log)
    if quantize == "int8":
        assert reader is not None  # checked above: int8 needs --calib-dataroot
        report["int8"] = _int8(out, reader, tokens, calib_frames, calib_scenes, eval_scenes, eval_frames,
                               threads, int8_activations, log)
    elif quantize == "fp16-weights":
        report["fp16_weights"] = _fp16_weights(out, reader, tokens, calib_frames, calib_scenes, eval_scenes,
                                               eval_frames, threads, log)
    elif quantize != "none":
        raise ConfigError(f"--quantize: expected none, int8 or fp16-weights, got {quantize!r}")
    return report
