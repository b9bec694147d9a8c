"""``superfusion evaluate``: score a predictions file against a nuScenes-format dataset.

Prints paper-style Markdown tables (IoU and AP of three protocols per distance interval,
planning success), writes results.json, report.md and iou_vs_distance.png to ``--out``.
Definitions of every number: docs/metrics.md. The run itself is
``superfusion.jobs.evaluate.evaluate_predictions``.

With ``--unlabelled`` (a dataset without a ground-truth map, e.g. a real drive with no map
expansion) it scores nothing: it runs ``--model`` on the frames with both sensors, without
camera and without LiDAR and counts what it draws (``jobs.evaluate.evaluate_unlabelled``).
"""
from __future__ import annotations

import argparse


def add_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument("--pred", default=None, help="predictions.json in the submission layout (required unless --unlabelled)")
    p.add_argument("--dataroot", required=True, help="nuScenes-format dataset folder (ground truth)")
    p.add_argument("--version", default="v1.0-mini")
    p.add_argument("--out", default=None, help="output folder (default: <pred folder>/eval)")
    p.add_argument("--resolution", type=float, default=0.15, help="raster cell size in metres for IoU / AP")
    p.add_argument("--no-planning", action="store_true", help="skip the planning-success metric")
    p.add_argument("--goals", type=int, default=5, help="planning goals per frame")
    p.add_argument("--seed", type=int, default=0, help="seed of the planning goals")
    p.add_argument("--limit", type=int, default=None, help="at most this many frames")
    p.add_argument("--model", default=None,
                   help="also run this .onnx model's modality check on the same frames: network IoU with both "
                        "sensors, without camera, without LiDAR (evaluation.modality)")
    p.add_argument("--threads", type=int, default=1, help="onnxruntime threads for --model")
    p.add_argument("--unlabelled", action="store_true",
                   help="the dataset has no ground-truth map: count what --model draws per class and interval, the "
                        "predicted crossings per frame and the share of its output kept without each sensor, and "
                        "draw a contact sheet (no --pred; evaluation.unlabelled)")
    p.add_argument("--sheet-frames", type=int, default=4, help="with --unlabelled: frames in the contact sheet")
    p.add_argument("--crosswalks", default=None, metavar="FILE",
                   help="with --unlabelled: per-frame judgements of whether a painted crosswalk is in view "
                        "(JSON {\"frames\": {token: yes | no | unsure}}; docs/results/real_scene_crosswalks.json for "
                        "the real scene in shared/): the crossings are also counted by it")


def run(args) -> int:
    from superfusion.jobs.evaluate import evaluate_predictions, evaluate_unlabelled
    from superfusion.runtime.errors import InputError

    if args.unlabelled:
        if not args.model:
            raise InputError("--model", "the .onnx model to run on the unlabelled frames", "none")
        if args.pred:
            raise InputError("--pred", "no predictions file with --unlabelled (there is no map to score it against)",
                             args.pred)
        evaluate_unlabelled(args.model, args.dataroot, version=args.version, out=args.out, limit=args.limit,
                            threads=args.threads, sheet_frames=args.sheet_frames, crosswalks=args.crosswalks)
        return 0
    if not args.pred:
        raise InputError("--pred", "a predictions.json (or --unlabelled with --model)", "none")

    evaluate_predictions(args.pred, args.dataroot, version=args.version, out=args.out, resolution=args.resolution,
                         planning=not args.no_planning, goals=args.goals, seed=args.seed, limit=args.limit,
                         model=args.model, threads=args.threads)
    return 0
