"""``superfusion evaluate``: score a predictions file against a nuScenes-format dataset.

Prints paper-style Markdown tables (IoU and AP of three protocols per distance interval,
planning success), writes results.json, report.md and iou_vs_distance.png to ``--out``.
Definitions of every number: docs/metrics.md.
"""
from __future__ import annotations

import argparse
from pathlib import Path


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
    evaluate_predictions(args.pred, args.dataroot, version=args.version, out=args.out, resolution=args.resolution,
                         planning=not args.no_planning, goals=args.goals, seed=args.seed, limit=args.limit,
                         model=args.model, threads=args.threads)
    return 0


def evaluate_predictions(pred: str | Path, dataroot: str | Path, version: str = "v1.0-mini",
                         out: str | Path | None = None, resolution: float = 0.15, planning: bool = True,
                         goals: int = 5, seed: int = 0, limit: int | None = None, model: str | Path | None = None,
                         threads: int = 1, log=print, progress: bool = True) -> dict:
    """Score a predictions.json (submission layout) against a dataset's map: IoU, AP (three
    protocols), planning, and with ``model`` the modality check; writes results.json,
    report.md and iou_vs_distance.png to ``out`` (default: <pred folder>/eval) and returns
    the results."""
    from superfusion.datasets.nuscenes import NuScenesReader
    from superfusion.evaluation.report import evaluate_split, markdown_tables, write_report
    from superfusion.postprocess.formats import from_submission, read_json
    from superfusion.runtime.errors import InputError
    from superfusion.runtime.grid import BEVGrid

    pred_path = Path(pred)
    if not pred_path.is_file():
        raise InputError("--pred", "an existing predictions.json", str(pred_path))
    if resolution <= 0 or resolution > 1.5:
        raise InputError("--resolution", "a cell size in (0, 1.5] metres", str(resolution))
    submission = read_json(pred_path)
    preds = from_submission(submission)
    if limit is not None:
        preds = preds[:limit]
    reader = NuScenesReader(dataroot, version)
    results = evaluate_split(preds, reader.map_elements, BEVGrid(resolution), planning=planning, n_goals=goals,
                             seed=seed, progress=progress,
                             public_gt_of=getattr(reader, "map_elements_public", None))
    results.update(pred=str(pred_path), dataroot=str(dataroot), version=version)
    meta = submission.get("meta", {})
    if meta.get("ablate"):
        results["ablate"] = meta["ablate"]
        log(f"note: these predictions were made without the {meta['ablate']} (predict --ablate)")
    if model:
        from superfusion.evaluation import modality
        from superfusion.runtime.engine import Engine

        engine = Engine(model, threads=threads)
        res = modality.modality_check(engine, reader, [p.token for p in preds], progress=progress)
        res["verdict"] = modality.verdict(res, engine.config.use_camera, engine.config.use_lidar)
        results["modality"] = res
    out_dir = Path(out) if out else pred_path.parent / "eval"
    paths = write_report(results, out_dir)
    log(markdown_tables(results))
    log(f"wrote {paths['json']}, {paths['markdown']}, {paths['plot']}")
    return results
