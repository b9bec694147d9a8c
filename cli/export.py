"""``superfusion export``: a checkpoint (or a random-init preset) -> one ONNX graph, checked.

Examples::

    superfusion export --checkpoint runs/small-v1/best.pt --out models/superfusion-small.onnx
    superfusion export --checkpoint C --out m.onnx --quantize int8 --calib-dataroot data/sim
    superfusion export --preset paper --random-init --out /tmp/paper.onnx --no-parity

Steps: rebuild the network from the config stored in the checkpoint, export it with
``export.onnx_export.export_onnx`` (onnx.checker + the reducing-scatter guard run
there) with provenance metadata (``export.metadata``), then a parity check torch vs
onnxruntime at 1 and ``--threads`` intra-op threads on toy frames (three rigs, 0 and
20k points) and, with ``--calib-dataroot``, on simulated frames through the engine's
preprocessing. It prints the max abs error per output, the semantic argmax agreement
and whether repeated runs were bit-identical, and exits 1 when parity fails
(error > ``--tol``, agreement < 99.9 % or non-identical repeats).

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

import numpy as np

PARITY_TOL = 1e-4
PARITY_AGREEMENT = 0.999


def add_arguments(p: argparse.ArgumentParser) -> None:
    src = p.add_mutually_exclusive_group(required=True)
    src.add_argument("--checkpoint", help="checkpoint written by `superfusion train` (config inside)")
    src.add_argument("--preset", choices=("tiny", "small", "paper"), help="export a preset (with --random-init)")
    p.add_argument("--random-init", action="store_true", help="with --preset: seeded random weights (benchmarks)")
    p.add_argument("--variant", default="superfusion", help="with --preset: baseline / ablation switch set")
    p.add_argument("--seed", type=int, default=0, help="with --random-init: torch seed")
    p.add_argument("--out", required=True, help="output .onnx path")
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


def split_tokens(tokens: list[str], calib: int, held_out: int) -> tuple[list[str], list[str]]:
    """First ``calib`` tokens calibrate; up to ``held_out`` of the rest evaluate (all of
    them again when nothing is left over, which the report then says)."""
    cal = tokens[:max(1, calib)]
    rest = tokens[len(cal):][:held_out]
    return cal, rest


def sim_feeds(engine, reader, tokens) -> list[dict]:
    return [engine.prepare(reader.frame(t, sweeps=engine.sweeps)) for t in tokens]


# ---- reports -------------------------------------------------------------------------
def parity_line(rep: dict, threads, n_frames: int) -> str:
    errs = ", ".join(f"{k} {v:.2e}" for k, v in rep["max_abs_err"].items())
    return (f"parity torch vs onnxruntime ({n_frames} frames, threads {','.join(map(str, threads))}): "
            f"max abs err {errs}; argmax agreement {100 * rep['argmax_agreement']:.3f} %; "
            f"bit-identical repeats: {'yes' if rep['bit_identical'] else 'NO'}")


def parity_ok(rep: dict, tol: float) -> bool:
    return (rep["bit_identical"] and max(rep["max_abs_err"].values()) <= tol
            and rep["argmax_agreement"] >= PARITY_AGREEMENT)


def gt_semantic(reader, token: str, grid) -> np.ndarray:
    """The (H, W) GT class raster of a sample on ``grid`` (as training rasterises it)."""
    from superfusion.datasets.rasterize import rasterize

    els = reader.map_elements(token, patch=(grid.xmin, grid.xmax, grid.ymin, grid.ymax))
    return rasterize(els, grid).semantic


def compare_int8(fp32_path, int8_path, reader, tokens: list[str], threads: int = 2, repeats: int = 3) -> dict:
    """fp32 vs int8 on the same frames: semantic IoU per class / interval of each vs the
    GT, their difference (int8 - fp32, IoU points in [0, 1]), the argmax agreement, the
    worst correlation and max abs difference (relative to max |fp32 logit|) of the
    semantic logits, and
    the median inference latency (ms, ``Engine.run`` only, runs interleaved)."""
    from superfusion.evaluation.iou import IoUAccumulator
    from superfusion.runtime.engine import Engine

    e32, e8 = Engine(fp32_path, threads=threads), Engine(int8_path, threads=threads)
    grid = e32.config.grid
    acc = {"fp32": IoUAccumulator(grid), "int8": IoUAccumulator(grid)}
    feeds = sim_feeds(e32, reader, tokens)
    agree, corr, err, t32, t8 = [], [], [], [], []
    for tok, feed in zip(tokens, feeds):
        la, lb = e32.run(feed)["semantic"][0], e8.run(feed)["semantic"][0]
        corr.append(float(np.corrcoef(la.ravel(), lb.ravel())[0, 1]))
        err.append(float(np.abs(la - lb).max() / max(float(np.abs(la).max()), 1e-12)))
        a, b = la.argmax(0), lb.argmax(0)
        g = gt_semantic(reader, tok, grid)
        acc["fp32"].add(a, g)
        acc["int8"].add(b, g)
        agree.append(float((a == b).mean()))
    for _ in range(repeats):
        for feed in feeds:
            t0 = time.perf_counter()
            e32.run(feed)
            t1 = time.perf_counter()
            e8.run(feed)
            t2 = time.perf_counter()
            t32.append((t1 - t0) * 1e3)
            t8.append((t2 - t1) * 1e3)
    res = {k: v.result() for k, v in acc.items()}
    delta = {c: {i: res["int8"][c][i] - res["fp32"][c][i] for i in res["fp32"][c]} for c in res["fp32"]}
    m32, m8 = float(np.median(t32)), float(np.median(t8))
    return {"frames": len(tokens), "threads": threads, "iou_fp32": res["fp32"], "iou_int8": res["int8"],
            "iou_delta": delta, "argmax_agreement_mean": float(np.mean(agree)),
            "argmax_agreement_min": float(np.min(agree)), "semantic_logit_corr_min": float(np.min(corr)),
            "semantic_max_rel_err": float(np.max(err)), "median_ms_fp32": m32, "median_ms_int8": m8,
            "speedup": m32 / m8 if m8 > 0 else float("nan")}


def iou_table(rep: dict) -> str:
    """Mean IoU per interval: fp32, int8 and the change, in percent (Markdown)."""
    names = list(rep["iou_fp32"]["mean"])
    rows = ["| model | " + " | ".join(f"{n} m" if n != "all" else "all" for n in names) + " |",
            "|---|" + "---:|" * len(names)]

    def cells(d):
        return " | ".join("n/a" if not np.isfinite(d[n]) else f"{100 * d[n]:+.2f}" if d is rep["iou_delta"]["mean"]
                          else f"{100 * d[n]:.2f}" for n in names)
    rows.append("| fp32 mean IoU | " + cells(rep["iou_fp32"]["mean"]) + " |")
    rows.append("| int8 mean IoU | " + cells(rep["iou_int8"]["mean"]) + " |")
    rows.append("| change (points) | " + cells(rep["iou_delta"]["mean"]) + " |")
    return "\n".join(rows)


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
    from superfusion.export.onnx_export import export_onnx, parity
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
    export_onnx(model, out, metadata=export_metadata(ck, args.checkpoint))
    _drop_stale_external_data(out)
    size = out.stat().st_size
    print(f"exported {cfg.preset}/{cfg.variant} -> {out} ({size / 2 ** 20:.1f} MiB, "
          f"{time.perf_counter() - t0:.0f} s); onnx.checker passed; no reducing scatter")
    report: dict = {"model": str(out), "bytes": size, "preset": cfg.preset, "variant": cfg.variant}

    reader = tokens = None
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
        rep = parity(model, out, feeds, threads=threads)
        ok = parity_ok(rep, args.tol)
        print(parity_line(rep, threads, len(feeds)))
        print(f"parity: {'PASS' if ok else 'FAIL'} (max abs err <= {args.tol:g}, argmax >= "
              f"{100 * PARITY_AGREEMENT:.1f} %, bit-identical repeats)")
        report["parity"] = {**rep, "frames": names, "threads": list(threads), "pass": ok}

    if args.quantize == "int8":
        from superfusion.export.quantize import quantize_int8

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
              f"{summary['fp32_bytes'] / 2 ** 20:.1f} MiB); quantised {summary['quantizable_nodes'] - summary['fp32_kept_nodes']}"
              f" of {summary['quantizable_nodes']} Conv/MatMul/Gemm; fp32 ops {summary['fp32_ops']}; "
              f"{args.int8_activations} activations, calibrated on {len(cal)} frames")
        cmp = compare_int8(out, int8_path, reader, held, threads=args.threads)
        print(f"int8 vs fp32 on {len(held)} held-out frames{note}:")
        print(iou_table(cmp))
        print(f"argmax agreement int8 vs fp32: mean {100 * cmp['argmax_agreement_mean']:.2f} %, "
              f"min {100 * cmp['argmax_agreement_min']:.2f} %; semantic logits: correlation >= "
              f"{cmp['semantic_logit_corr_min']:.5f}, max abs diff {100 * cmp['semantic_max_rel_err']:.2f} % of their range; median latency fp32 {cmp['median_ms_fp32']:.1f} ms, "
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
