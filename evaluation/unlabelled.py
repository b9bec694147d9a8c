"""What a model draws on frames that have no ground-truth map (a real drive without a map
expansion, such as the nuScenes extract in tests): counts, not scores.

Per frame, the model runs three times (both sensors, no camera, no LiDAR:
``runtime.preprocess.ablate``) and the report counts

- the vector elements of the full run per class and distance interval (an element counts in
  every interval one of its points lies in, so the intervals can add up to more than the
  total), pedestrian crossings separately, as they are the clearest symptom of a model that
  learned the simulator (a crossing predicted where none is painted);
- how much of the network's raster output survives without each sensor per interval: the
  share of the full run's non-background cells (argmax on the model's grid) that keep their
  class with the sensor removed. A model whose 60-90 m output is unchanged without its
  camera does not draw the far road from the image.

With a crosswalk file (``load_crosswalk_views``: per frame, whether a painted crosswalk is
in view within the map - "yes", "no" or "unsure" - as a person judged it from the camera
image), ``crosswalk_split`` tells the crossings drawn where none is painted (the frames marked
"no") from those drawn where one is ("yes"). A drive with crosswalks in most frames should
draw crossings; only the first kind is false for certain.

``markdown`` renders the summary; ``contact_sheet`` draws chosen frames (camera view with
the map, the BEV with both sensors, the BEV without the camera) for people to look at.
"""
from __future__ import annotations

import numpy as np

from superfusion.runtime.grid import INTERVALS_M
from superfusion.runtime.preprocess import ablate
from superfusion.runtime.types import CLASSES, LINE_CLASSES

from .iou import interval_names
from .modality import MODES  # the runs per frame: mode -> the sensor ``ablate`` removes

__all__ = ["CROSSWALK_VIEWS", "MODES", "contact_sheet", "crosswalk_split", "load_crosswalk_views", "markdown",
           "unlabelled_report"]

#: what a crosswalk file may say of a frame
CROSSWALK_VIEWS = ("yes", "no", "unsure")


def load_crosswalk_views(path, tokens: list[str], dataset_tokens: list[str] | None = None) -> dict[str, str]:
    """{token: "yes" | "no" | "unsure"} for ``tokens`` from a JSON file ``{"frames": {token:
    view}, ...}`` (other keys: notes): every one of ``tokens`` must be judged, and the file may
    name no token outside ``dataset_tokens`` (default: ``tokens``), so a file made for another
    drive is refused."""
    import json
    from pathlib import Path

    from superfusion.runtime.errors import InputError

    try:
        data = json.loads(Path(path).read_text())
    except (OSError, ValueError) as e:
        raise InputError("--crosswalks", "a readable JSON file", f"{path} ({e})") from e
    frames = data.get("frames") if isinstance(data, dict) else None
    if not isinstance(frames, dict):
        raise InputError("--crosswalks", 'a JSON object with "frames": {sample token: "yes" | "no" | "unsure"}',
                         str(path))
    bad = sorted({str(v) for v in frames.values()} - set(CROSSWALK_VIEWS))
    if bad:
        raise InputError("--crosswalks", f"frame views among {CROSSWALK_VIEWS}", ", ".join(bad))
    missing = [t for t in tokens if t not in frames]
    extra = sorted(set(frames) - set(dataset_tokens if dataset_tokens is not None else tokens))
    if missing or extra:
        raise InputError("--crosswalks", "a view for every frame evaluated and no other",
                         f"{len(missing)} frames missing, {len(extra)} tokens not in the dataset")
    return {t: frames[t] for t in tokens}


def crosswalk_split(records: list[dict], views: dict[str, str]) -> dict:
    """Per view ("yes" / "no" / "unsure"): frames, predicted crossings per frame and frames with
    at least one, over the ``records`` of ``unlabelled_report``."""
    out = {}
    for view in CROSSWALK_VIEWS:
        c = [r["crossings"] for r in records if views.get(r["token"]) == view]
        out[view] = {"frames": len(c), "crossings_per_frame": float(np.mean(c)) if c else None,
                     "frames_with_crossings": int(sum(x > 0 for x in c))}
    return out


def _intervals_of(points: np.ndarray, edges) -> list[int]:
    """Indices of the distance intervals (``edges`` along x) that a polyline has a point in."""
    x = points[:, 0]
    return [k for k, (a, b) in enumerate(zip(edges[:-1], edges[1:])) if np.any((x >= a) & (x < b))]


def frame_record(token: str, pred, sem: dict[str, np.ndarray], slices: list[slice], edges) -> dict:
    """One frame's counts: ``pred`` the full run's vector map, ``sem`` {mode: argmax raster}."""
    names = interval_names(edges)[:-1]
    counts = {CLASSES[c]: dict.fromkeys([*names, "all"], 0) for c in LINE_CLASSES}
    for el in pred.elements:
        row = counts[CLASSES[el.cls]]
        row["all"] += 1
        for k in _intervals_of(el.points, edges):
            row[names[k]] += 1
    full = sem["both"]
    kept = {}
    for mode in MODES:
        if mode == "both":
            continue
        kept[mode] = {}
        for name, sl in zip(names, slices):
            a, b = full[:, sl], sem[mode][:, sl]
            drawn = a > 0
            n = int(drawn.sum())
            kept[mode][name] = {"cells": n, "kept": int((drawn & (a == b)).sum())}
    return {"token": token, "elements": counts, "crossings": counts["ped_crossing"]["all"], "kept": kept}


def summarise(records: list[dict], edges) -> dict:
    """Means per frame of the counts, and the kept shares pooled over the frames (cells kept
    / cells drawn, None where the full run drew nothing in an interval)."""
    n = max(len(records), 1)
    names = interval_names(edges)[:-1]
    per_frame = {CLASSES[c]: {k: sum(r["elements"][CLASSES[c]][k] for r in records) / n
                              for k in [*names, "all"]} for c in LINE_CLASSES}
    kept = {}
    for mode in (m for m in MODES if m != "both"):
        kept[mode] = {}
        for name in names:
            cells = sum(r["kept"][mode][name]["cells"] for r in records)
            same = sum(r["kept"][mode][name]["kept"] for r in records)
            kept[mode][name] = same / cells if cells else None
    crossings = [r["crossings"] for r in records]
    return {"frames": len(records), "elements_per_frame": per_frame,
            "crossings_per_frame": float(np.mean(crossings)) if crossings else 0.0,
            "frames_with_crossings": int(sum(c > 0 for c in crossings)),
            "kept_share": kept, "intervals": names}


def unlabelled_report(pipeline, reader, tokens: list[str], progress: bool = False,
                      crosswalks: dict[str, str] | None = None) -> dict:
    """{"summary": summarise(...), "frames": [frame_record, ...]} over ``tokens`` of
    ``reader``; ``pipeline`` a ``postprocess.pipeline.MapPipeline`` (its engine runs the
    ablations); ``crosswalks`` ({token: view}): the summary also splits the crossings by it
    (``crosswalk_split``)."""
    from tqdm import tqdm

    engine = pipeline.engine
    grid = engine.grid
    edges = INTERVALS_M
    slices = grid.interval_slices(edges)
    records = []
    for tok in tqdm(tokens, desc="unlabelled frames", unit="frame", disable=not progress):
        frame = reader.frame(tok, sweeps=engine.sweeps, skip_missing_sweeps=True,
                             **getattr(engine, "frame_options", {}))
        pred, outputs = pipeline.predict_with_rasters(frame)
        sem = {"both": outputs["semantic"].argmax(0)}
        for mode, sensor in MODES.items():
            if sensor is not None:
                out, _ = engine.infer(ablate(frame, sensor))
                sem[mode] = out["semantic"].argmax(0)
        records.append(frame_record(tok, pred, sem, slices, edges))
    summary = summarise(records, edges)
    if crosswalks is not None:
        summary["crossings_by_crosswalk_view"] = crosswalk_split(records, crosswalks)
    return {"summary": summary, "frames": records}


def _pct(v) -> str:
    return "-" if v is None else f"{100 * v:.0f} %"


def markdown(summary: dict, title: str = "Frames without a ground-truth map") -> str:
    """The summary as markdown tables."""
    names = summary["intervals"]
    lines = [f"### {title}", "", f"{summary['frames']} frames; predicted pedestrian crossings: "
             f"{summary['crossings_per_frame']:.2f} per frame, in {summary['frames_with_crossings']} "
             "of the frames.", ""]
    split = summary.get("crossings_by_crosswalk_view")
    if split:
        lines += ["Predicted crossings by whether a painted crosswalk is in view (judged by a person):", "",
                  "| crosswalk in view | frames | crossings per frame | frames with a crossing |", "|---|---:|---:|---:|"]
        for view, row in split.items():
            if row["frames"]:
                lines.append(f"| {view} | {row['frames']} | {row['crossings_per_frame']:.2f} | "
                             f"{row['frames_with_crossings']} |")
        lines.append("")
    lines += ["Elements per frame (an element counts in each interval it reaches):", "",
             "| class | " + " | ".join(f"{n} m" for n in names) + " | all |",
             "|---|" + "---:|" * (len(names) + 1)]
    for cls, row in summary["elements_per_frame"].items():
        lines.append(f"| {cls} | " + " | ".join(f"{row[n]:.2f}" for n in [*names, "all"]) + " |")
    lines += ["", "Share of the drawn cells (argmax, both sensors) that keep their class with a sensor removed:",
              "", "| without | " + " | ".join(f"{n} m" for n in names) + " |", "|---|" + "---:|" * len(names)]
    for mode, row in summary["kept_share"].items():
        lines.append(f"| {mode.removeprefix('no_')} | " + " | ".join(_pct(row[n]) for n in names) + " |")
    return "\n".join(lines) + "\n"


def contact_sheet(pipeline, reader, tokens: list[str], width: int = 480) -> np.ndarray:
    """BGR picture, one row per token: the camera view with the predicted map, the BEV map
    with both sensors, the BEV map without the camera (its vector map)."""
    import cv2

    from superfusion.postprocess.render import render_bev, render_camera

    engine = pipeline.engine
    rows = []
    for tok in tokens:
        frame = reader.frame(tok, sweeps=engine.sweeps, skip_missing_sweeps=True,
                             **getattr(engine, "frame_options", {}))
        both = pipeline.predict(frame)
        nocam = pipeline.predict(ablate(frame, "camera"))
        cam = render_camera(frame, both.elements, width=width)
        tiles = [cam]
        for p, label in ((both, "fused"), (nocam, "no cam")):
            bev = render_bev(p.elements, engine.grid, scale=2)
            h = cam.shape[0]
            bev = cv2.resize(bev, (max(1, round(bev.shape[1] * h / bev.shape[0])), h),
                             interpolation=cv2.INTER_NEAREST)
            cv2.putText(bev, label, (4, 12), cv2.FONT_HERSHEY_SIMPLEX, 0.35, (255, 255, 255), 1, cv2.LINE_AA)
            tiles.append(bev)
        rows.append(np.concatenate(tiles, axis=1))
    w = max(r.shape[1] for r in rows)
    rows = [np.pad(r, ((0, 0), (0, w - r.shape[1]), (0, 0))) for r in rows]
    return np.concatenate(rows, axis=0)
