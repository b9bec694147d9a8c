"""``superfusion bench``: where a frame's time goes, and the inference backends side by side.

This module parses the flags; the measuring is ``superfusion.jobs.bench`` (its docstring says
what is timed, how the default backend is chosen and how FLOPs and the peak are counted).
Not to be confused with ``superfusion benchmark`` (cli/benchmark.py): that one builds, trains
and scores the accuracy study defined in benchmarks/*.json; this one measures speed, as the
scripts under bench/ do for the parts it does not cover (bench/README.md).
"""
from __future__ import annotations

import argparse
import json
from pathlib import Path

from superfusion.jobs.bench import BACKEND_CHOICES, DEFAULT_BACKENDS

EPILOG = ("speed, not accuracy: `superfusion benchmark` is the accuracy study of benchmarks/*.json; "
          "the other speed measurements are the scripts under bench/ (bench/README.md)")


def add_arguments(p: argparse.ArgumentParser) -> None:
    p.epilog = EPILOG
    p.add_argument("--model", required=True, help="the .onnx model (its onnxruntime run is the reference)")
    p.add_argument("--dataroot", required=True, help="nuScenes-format dataset folder")
    p.add_argument("--version", default="v1.0-mini")
    p.add_argument("--frames", type=int, default=20, help="frames to time (the first N sample tokens)")
    p.add_argument("--threads", type=int, default=1, help="intra-op threads of every backend")
    p.add_argument("--backends", default=DEFAULT_BACKENDS,
                   help=f"comma-separated, from {', '.join(BACKEND_CHOICES)} (ort is always run: the reference; "
                        "one whose extra is not installed is skipped with a note)")
    p.add_argument("--int8-model", default=None, help="the int8 .onnx of the same network, for ort-int8 / openvino-int8")
    p.add_argument("--compare-model", action="append", default=None, metavar="ONNX",
                   help="another export of the same network (e.g. --pooling scatter-add; for an int8 --model "
                        "its fp32 export, the baseline of the fp32 speed-ups), run on every fp32 / bf16 backend "
                        "beside --model; repeatable")
    p.add_argument("--torch-checkpoint", default=None,
                   help="the training checkpoint of --model's network: adds torch eager (needs the train extra)")
    p.add_argument("--warmup", type=int, default=2, help="untimed runs of every backend on the first frame")
    p.add_argument("--json", default=None, help="write the results here")


def run(args) -> int:
    from superfusion.jobs.bench import bench, table

    result = bench(args.model, args.dataroot, version=args.version, frames=args.frames, threads=args.threads,
                   backends=args.backends, int8_model=args.int8_model, warmup=args.warmup,
                   compare_models=args.compare_model, torch_checkpoint=args.torch_checkpoint)
    print(table(result))
    if args.json:
        out = Path(args.json)
        out.parent.mkdir(parents=True, exist_ok=True)
        out.write_text(json.dumps(result, indent=2) + "\n")
        print(f"\nwrote {out}")
    return 0
