"""An evaluation run: a predictions file scored against a nuScenes-format dataset's map
(``superfusion evaluate`` and the demo and benchmark jobs call it).

Writes results.json, report.md and iou_vs_distance.png (``evaluation.report``); the
definitions of every number: docs/metrics.md.
"""
from __future__ import annotations

import json
from pathlib import Path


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


def evaluate_unlabelled(model: str | Path, dataroot: str | Path, version: str = "v1.0-mini",
                        out: str | Path | None = None, limit: int | None = None, threads: int = 1,
                        sheet_frames: int = 4, log=print, progress: bool = True,
                        crosswalks: str | Path | None = None) -> dict:
    """What a model draws on a dataset that has no ground-truth map (a real drive without a
    map expansion): ``evaluation.unlabelled``'s counts per class and interval, the
    crossings per frame and the share of the output kept without each sensor. Writes
    unlabelled.json, unlabelled.md and unlabelled.png (a contact sheet of ``sheet_frames``
    frames spread over the drive) to ``out`` (default: ./<dataroot name>-unlabelled) and
    returns the report. ``crosswalks``: a file of per-frame judgements of whether a painted
    crosswalk is in view (``evaluation.unlabelled.load_crosswalk_views``), to tell the false
    crossings from the ones drawn where a crosswalk is."""
    from superfusion.datasets.nuscenes import NuScenesReader
    from superfusion.evaluation.unlabelled import contact_sheet, load_crosswalk_views, markdown, unlabelled_report
    from superfusion.postprocess.pipeline import MapPipeline
    from superfusion.postprocess.render import encode_png
    from superfusion.runtime.engine import Engine
    from superfusion.runtime.errors import InputError
    from superfusion.runtime.files import write_atomic
    from superfusion.runtime.jsonable import jsonable

    if limit is not None and limit < 1:
        raise InputError("--limit", "a frame count >= 1", str(limit))
    if sheet_frames < 0:
        raise InputError("--sheet-frames", "a frame count >= 0", str(sheet_frames))
    reader = NuScenesReader(dataroot, version)
    every = reader.sample_tokens()
    tokens = every[:limit]
    views = load_crosswalk_views(crosswalks, tokens, every) if crosswalks else None  # before the model runs
    pipeline = MapPipeline(Engine(model, threads=threads))
    report = unlabelled_report(pipeline, reader, tokens, progress=progress, crosswalks=views)
    report.update(model=str(model), dataroot=str(dataroot), version=version)
    out_dir = Path(out) if out else Path(f"{Path(dataroot).resolve().name}-unlabelled")
    out_dir.mkdir(parents=True, exist_ok=True)
    write_atomic(out_dir / "unlabelled.json", json.dumps(jsonable(report), indent=1))
    md = markdown(report["summary"], f"{Path(model).name} on {Path(dataroot).name} (no ground-truth map)")
    write_atomic(out_dir / "unlabelled.md", md)
    written = [out_dir / "unlabelled.json", out_dir / "unlabelled.md"]
    if sheet_frames and tokens:
        k = min(sheet_frames, len(tokens))
        picks = [tokens[round(i * (len(tokens) - 1) / max(k - 1, 1))] for i in range(k)]
        write_atomic(out_dir / "unlabelled.png", encode_png(contact_sheet(pipeline, reader, picks)))
        written.append(out_dir / "unlabelled.png")
    log(md)
    log("wrote " + ", ".join(map(str, written)))
    return report
