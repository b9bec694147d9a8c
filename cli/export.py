"""``superfusion export``: a checkpoint (or a random-init preset) -> one ONNX graph, checked.

Examples::

    superfusion export --checkpoint runs/small-v1/best.pt --out models/superfusion-long.onnx
    superfusion export --checkpoint C --out m.onnx --quantize int8 --calib-dataroot data/sim
    superfusion export --preset paper --random-init --out /tmp/paper.onnx --no-parity
    superfusion export --checkpoint C --out m-scatter.onnx --pooling scatter-add

Steps: rebuild the network from the config stored in the checkpoint, export it with
``export.onnx_export.export_onnx`` (onnx.checker + the reducing-scatter guard run
there) with provenance metadata (``export.metadata``), then a parity check torch vs
onnxruntime at 1 and ``--threads`` intra-op threads on toy frames (three rigs, 0 and
20k points) and, with ``--calib-dataroot``, on simulated frames through the engine's
preprocessing. It prints the max abs error per output, the semantic argmax agreement
and whether repeated runs were bit-identical, and exits 1 when parity fails
(error > ``--tol``, agreement < 99.9 % or non-identical repeats).

``--pooling scatter-add`` exports the BEV pooling as ``ScatterElements(reduction=add)``
(float32) instead of the default race-free float64 prefix segment sums, for runtimes
that fuse scatters (OpenVINO, TensorRT); the same inputs, the same parity check
(``export.pooling``).

``--quantize int8`` also writes ``<out stem>.int8.onnx`` (``export.quantize``),
calibrated on the first ``--calib-frames`` frames of the dataset, and reports, on the
held-out frames after them, the semantic IoU per distance interval of fp32 and int8
against the GT rasters, the argmax agreement, and the median latency of both models
run side by side at the same thread count.
"""
from __future__ import annotations

import argparse
import json
import sys
import time
from pathlib import Path

from superfusion.evaluation.quantized import compare_int8, iou_table, sim_feeds, split_tokens
from superfusion.export.parity import ENVELOPE_MARGIN, PARITY_AGREEMENT, PARITY_TOL, envelope_line, parity_line, parity_ok
from superfusion.runtime.config import PRESETS


def add_arguments(p: argparse.ArgumentParser) -> None:
    src = p.add_mutually_exclusive_group(required=True)
    src.add_argument("--checkpoint", help="checkpoint written by `superfusion train` (config inside)")
    src.add_argument("--preset", choices=PRESETS, help="export a preset (with --random-init)")
    p.add_argument("--random-init", action="store_true", help="with --preset: seeded random weights (benchmarks)")
    p.add_argument("--variant", default="superfusion", help="with --preset: baseline / ablation switch set")
    p.add_argument("--seed", type=int, default=0, help="with --random-init: torch seed")
    p.add_argument("--out", required=True, help="output .onnx path")
    p.add_argument("--pooling", choices=("segment-sum", "scatter-add"), default="segment-sum",
                   help="BEV pooling in the graph: race-free float64 prefix segment sums (default) or "
                        "ScatterElements(reduction=add), float32, for runtimes that fuse scatters")
    p.add_argument("--quantize", choices=("none", "int8"), default="none",
                   help="int8: also write <out stem>.int8.onnx (static QDQ S8S8, needs --calib-dataroot)")
    p.add_argument("--int8-activations", choices=("int8", "uint8"), default="int8",
                   help="activation type of the int8 model: int8 (S8S8) or uint8 (U8S8, faster on VNNI CPUs)")
    p.add_argument("--calib-dataroot", default=None, help="nuScenes-format (e.g. simulated) dataset for "
                   "calibration, simulated-frame parity and the int8 IoU report")
    p.add_argument("--calib-version", default="v1.0-mini")
    p.add_argument("--calib-frames", type=int, default=8, help="frames to calibrate int8 on")
    p.add_argument("--calib-scenes", nargs="+", default=None, help="scenes to take calibration frames from "
                   "(default: all, in order)")
    p.add_argument("--eval-scenes", nargs="+", default=None, help="held-out scenes for the int8 report "
                   "(default: the frames after the calibration ones)")
    p.add_argument("--eval-frames", type=int, default=16, help="held-out frames for the int8 IoU / speed report")
    p.add_argument("--sim-parity-frames", type=int, default=3, help="simulated frames in the parity check")
    p.add_argument("--threads", type=int, default=2, help="parity at 1 and this many intra-op threads; int8 timing")
    p.add_argument("--tol", type=float, default=PARITY_TOL, help="max abs error allowed on any output")
    p.add_argument("--no-parity", action="store_true", help="skip the parity check (e.g. the big paper preset)")
    p.add_argument("--report", default=None, help="write the parity / int8 report as JSON here")


# ---- model ---------------------------------------------------------------------------
def load_model(args):
    """(model in eval mode, checkpoint dict or None) from --checkpoint or --preset."""
    import torch

    from superfusion.export.model import build_model
    from superfusion.export.train import load_checkpoint
    from superfusion.runtime.config import ModelConfig, preset
    from superfusion.runtime.errors import ConfigError, ModelError

    if args.checkpoint:
        ck = load_checkpoint(args.checkpoint)
        if "config" not in ck or "model" not in ck:
            raise ModelError(f"checkpoint {args.checkpoint}: expected 'config' and 'model' entries, "
                             f"found {sorted(ck)}")
        model = build_model(ModelConfig.from_json(ck["config"]))
        model.load_state_dict(ck["model"])
        return model.eval(), ck
    if not args.random_init:
        raise ConfigError("--preset: only with --random-init (a trained model comes with --checkpoint)")
    torch.manual_seed(args.seed)
    return build_model(preset(args.preset, args.variant)).eval(), None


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


def _drop_stale_external_data(path: Path) -> None:
    """torch's exporter writes weights to ``<out>.data``; ``export_onnx`` re-saves the
    model self-contained, so that file is a stale copy (291 MiB for `paper`): delete it
    when the saved graph references no external data."""
    import onnx
    from onnx.external_data_helper import uses_external_data

    side = path.with_name(path.name + ".data")
    if side.is_file():
        proto = onnx.load(str(path), load_external_data=False)
        if not any(uses_external_data(t) for t in proto.graph.initializer):
            side.unlink()


def run(args) -> int:
    from superfusion.export.metadata import export_metadata
    from superfusion.export.onnx_export import export_onnx, parity, torch_envelope
    from superfusion.runtime.engine import Engine
    from superfusion.runtime.errors import ConfigError

    if args.quantize == "int8" and not args.calib_dataroot:
        raise ConfigError("--quantize int8: needs --calib-dataroot (calibration on simulated frames)")
    if args.threads < 1:
        raise ConfigError(f"--threads: expected >= 1, got {args.threads}")
    out = Path(args.out)
    out.parent.mkdir(parents=True, exist_ok=True)
    model, ck = load_model(args)
    cfg = model.cfg
    t0 = time.perf_counter()
    export_onnx(model, out, metadata=export_metadata(ck, args.checkpoint), pooling=args.pooling)
    _drop_stale_external_data(out)
    size = out.stat().st_size
    guard = ("no reducing scatter" if args.pooling == "segment-sum"
             else "pooling: ScatterElements(reduction=add), no reducing ScatterND")
    print(f"exported {cfg.preset}/{cfg.variant} -> {out} ({size / 2 ** 20:.1f} MiB, "
          f"{time.perf_counter() - t0:.0f} s); onnx.checker passed; {guard}")
    report: dict = {"model": str(out), "bytes": size, "preset": cfg.preset, "variant": cfg.variant,
                    "pooling": args.pooling}

    reader = None
    tokens: list[str] = []
    if args.calib_dataroot:
        from superfusion.datasets.nuscenes import NuScenesReader

        reader = NuScenesReader(args.calib_dataroot, args.calib_version)
        tokens = reader.sample_tokens()
    ok = True
    if not args.no_parity:
        threads = tuple(sorted({1, args.threads}))
        engine = Engine(out, threads=1)
        feeds, names = toy_feeds(cfg, engine.frustums)
        if reader is not None:
            sim = tokens[:max(0, args.sim_parity_frames)]
            feeds += sim_feeds(engine, reader, sim)
            names += [f"sim-{t[:8]}" for t in sim]
        unjudged: dict = {}
        if cfg.architecture == "public":
            # the authors' network with no LiDAR point: its whole LiDAR BEV is constant, so every
            # max-unpooling window of the prediction block is a tie that float rounding breaks
            # (their own code too, on another CPU): reported, not judged (docs/public-model.md)
            empty = [i for i, f in enumerate(feeds) if not float(f["point_features"][:, -1].sum())]
            if empty and len(empty) < len(feeds):
                unjudged = {names[i]: parity(model, out, [feeds[i]], threads=threads, repeats=1)["argmax_agreement"]
                            for i in empty}
                feeds = [f for i, f in enumerate(feeds) if i not in empty]
                names = [n for i, n in enumerate(names) if i not in empty]
        rep = parity(model, out, feeds, threads=threads)
        envelope = None
        if cfg.architecture == "public" and max(threads) > 1:
            # its max-unpooling makes the outputs jump where torch's own rounding moves a
            # near-tied window: judged against how far torch moves between thread counts
            envelope = torch_envelope(model, feeds, threads=max(threads))
            print(envelope_line(envelope))
        ok = parity_ok(rep, args.tol, envelope)
        print(parity_line(rep, threads, len(feeds)))
        for n, agree in unjudged.items():
            print(f"parity, not judged: {n} (no LiDAR point: the public network's max-unpooling ties), "
                  f"argmax agreement {100 * agree:.3f} %")
        rule = (f"max abs err <= {args.tol:g}, argmax >= {100 * PARITY_AGREEMENT:.1f} %" if envelope is None else
                f"max abs err <= max({args.tol:g}, 2x torch's own), argmax >= min({100 * PARITY_AGREEMENT:.1f} %, "
                f"torch's own - {100 * ENVELOPE_MARGIN:g} points)")
        print(f"parity: {'PASS' if ok else 'FAIL'} ({rule}, bit-identical repeats)")
        report["parity"] = {**rep, "frames": names, "threads": list(threads), "pass": ok,
                            "not_judged": unjudged, "torch_envelope": envelope}

    if args.quantize == "int8":
        from superfusion.export.quantize import quantize_int8

        assert reader is not None  # checked above: int8 needs --calib-dataroot
        cal_pool = reader.sample_tokens(scenes=args.calib_scenes) if args.calib_scenes else tokens
        if args.calib_scenes:  # spread the calibration frames over the scenes
            step = max(1, len(cal_pool) // max(1, args.calib_frames))
            cal_pool = cal_pool[::step]
        cal, held = split_tokens(cal_pool, args.calib_frames, args.eval_frames)
        if args.eval_scenes:
            held = reader.sample_tokens(scenes=args.eval_scenes)
            held = held[::max(1, len(held) // max(1, args.eval_frames))][:args.eval_frames]
        note = ""
        if not held:
            held, note = cal, " (no held-out frames left: evaluated on the calibration frames)"
        int8_path = out.with_name(out.stem + ".int8.onnx")
        engine = Engine(out, threads=args.threads)
        summary = quantize_int8(out, int8_path, sim_feeds(engine, reader, cal), activations=args.int8_activations)
        print(f"int8 -> {int8_path} ({summary['int8_bytes'] / 2 ** 20:.1f} MiB, fp32 "
              f"{summary['fp32_bytes'] / 2 ** 20:.1f} MiB); quantised "
              f"{summary['quantizable_nodes'] - summary['fp32_kept_nodes']}"
              f" of {summary['quantizable_nodes']} Conv/MatMul/Gemm; fp32 ops {summary['fp32_ops']}; "
              f"{args.int8_activations} activations, calibrated on {len(cal)} frames")
        cmp = compare_int8(out, int8_path, reader, held, threads=args.threads)
        print(f"int8 vs fp32 on {len(held)} held-out frames{note}:")
        print(iou_table(cmp))
        print(f"argmax agreement int8 vs fp32: mean {100 * cmp['argmax_agreement_mean']:.2f} %, "
              f"min {100 * cmp['argmax_agreement_min']:.2f} %; semantic logits: correlation >= "
              f"{cmp['semantic_logit_corr_min']:.5f}, max abs diff {100 * cmp['semantic_max_rel_err']:.2f} % "
              f"of their range; median latency fp32 {cmp['median_ms_fp32']:.1f} ms, "
              f"int8 {cmp['median_ms_int8']:.1f} ms at {args.threads} threads: speedup x{cmp['speedup']:.2f}")
        report["int8"] = {"path": str(int8_path), **summary, **cmp, "note": note.strip(" ()")}
    if args.report:
        Path(args.report).parent.mkdir(parents=True, exist_ok=True)
        from superfusion.runtime.jsonable import jsonable

        Path(args.report).write_text(json.dumps(jsonable(report), indent=2, default=str))
    if not ok:
        print(f"superfusion export: parity check failed for {out}", file=sys.stderr)
        return 1
    return 0
