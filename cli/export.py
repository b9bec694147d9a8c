"""``superfusion export``: a checkpoint (or a random-init preset) -> one ONNX graph, checked.

Examples::

    superfusion export --checkpoint runs/small-v1/best.pt --out models/superfusion-long.onnx
    superfusion export --checkpoint C --out m.onnx --quantize int8 --calib-dataroot data/sim
    superfusion export --preset paper --random-init --out /tmp/paper.onnx --no-parity
    superfusion export --checkpoint C --out m-scatter.onnx --pooling scatter-add

The job itself is ``jobs.export.export_model``; this module parses the flags, writes
``--report`` and sets the exit code. Steps: rebuild the network from the config stored
in the checkpoint, export it with ``export.onnx_export.export_onnx`` (onnx.checker + the reducing-scatter guard run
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
from pathlib import Path

from superfusion.export.parity import PARITY_TOL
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
    p.add_argument("--quantize", choices=("none", "int8", "fp16-weights"), default="none",
                   help="int8: also write <out stem>.int8.onnx (static QDQ S8S8, needs --calib-dataroot); "
                        "fp16-weights: also write <out stem>.fp16w.onnx, the weights stored in float16 and "
                        "computed in float32 (half the file, fp32 speed; compared with fp32 on held-out "
                        "frames of --calib-dataroot when given)")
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


def run(args) -> int:
    from superfusion.jobs.export import export_model

    report = export_model(args.out, checkpoint=args.checkpoint, preset=args.preset, variant=args.variant,
                          random_init=args.random_init, seed=args.seed, pooling=args.pooling,
                          quantize=args.quantize, int8_activations=args.int8_activations,
                          calib_dataroot=args.calib_dataroot, calib_version=args.calib_version,
                          calib_frames=args.calib_frames, calib_scenes=args.calib_scenes,
                          eval_scenes=args.eval_scenes, eval_frames=args.eval_frames,
                          sim_parity_frames=args.sim_parity_frames, threads=args.threads, tol=args.tol,
                          check_parity=not args.no_parity)
    if args.report:
        Path(args.report).parent.mkdir(parents=True, exist_ok=True)
        from superfusion.runtime.jsonable import jsonable

        Path(args.report).write_text(json.dumps(jsonable(report), indent=2, default=str))
    if not report.get("parity", {}).get("pass", True):
        print(f"superfusion export: parity check failed for {Path(args.out)}", file=sys.stderr)
        return 1
    return 0
