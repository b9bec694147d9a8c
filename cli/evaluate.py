"""``superfusion evaluate``: score a predictions file against a nuScenes-format dataset.

Prints paper-style Markdown tables (IoU and AP of both protocols per distance interval,
planning success), writes results.json, report.md and iou_vs_distance.png to ``--out``.
Definitions of every number: docs/metrics.md.
"""
from __future__ import annotations

import argparse


def add_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument("--pred", required=True, help="predictions.json in the submission layout")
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


def run(args) -> int:
    from pathlib import Path

    from superfusion.datasets.nuscenes import NuScenesReader
    from superfusion.evaluation.report import evaluate_split, markdown_tables, write_report
    from superfusion.postprocess.formats import from_submission, read_json
    from superfusion.runtime.errors import InputError
    from superfusion.runtime.grid import BEVGrid

    pred_path = Path(args.pred)
    if not pred_path.is_file():
        raise InputError("--pred", "an existing predictions.json", str(pred_path))
    if args.resolution <= 0 or args.resolution > 1.5:
        raise InputError("--resolution", "a cell size in (0, 1.5] metres", str(args.resolution))
    preds = from_submission(read_json(pred_path))
    if args.limit is not None:
        preds = preds[: args.limit]
    reader = NuScenesReader(args.dataroot, args.version)
    results = evaluate_split(preds, reader.map_elements, BEVGrid(args.resolution),
                             planning=not args.no_planning, n_goals=args.goals, seed=args.seed)
    results["pred"] = str(pred_path)
    results["dataroot"] = str(args.dataroot)
    results["version"] = args.version
    meta = read_json(pred_path).get("meta", {})
    if meta.get("ablate"):
        results["ablate"] = meta["ablate"]
        print(f"note: these predictions were made without the {meta['ablate']} (predict --ablate)")
    if args.model:
        from superfusion.evaluation import modality
        from superfusion.runtime.engine import Engine

        engine = Engine(args.model, threads=args.threads)
        res = modality.modality_check(engine, reader, [p.token for p in preds], progress=True)
        res["verdict"] = modality.verdict(res, engine.config.use_camera, engine.config.use_lidar)
        results["modality"] = res
    out = Path(args.out) if args.out else pred_path.parent / "eval"
    paths = write_report(results, out)
    print(markdown_tables(results))
    print(f"wrote {paths['json']}, {paths['markdown']}, {paths['plot']}")
    return 0
