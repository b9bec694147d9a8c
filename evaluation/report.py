"""Score a split of predictions and report it: paper-style Markdown tables, JSON, a plot.

``evaluate_split`` runs every metric of this package over (prediction, ground truth)
pairs: IoU per class per interval (on the predicted VECTORS rasterised with the GT line
width, since a submission file holds vectors only), instance AP with the SuperFusion
and the MapTR protocol, and planning success. ``write_report`` writes
``results.json``, ``report.md`` and ``iou_vs_distance.png`` (drawn with OpenCV).
"""
from __future__ import annotations

import math
from pathlib import Path
from typing import Callable

import cv2
import numpy as np

from superfusion.datasets.rasterize import rasterize
from superfusion.postprocess.formats import write_json
from superfusion.runtime.files import write_atomic
from superfusion.runtime.grid import X_RANGE, BEVGrid
from superfusion.runtime.jsonable import jsonable
from superfusion.runtime.types import CLASS_LABELS, CLASSES, LINE_CLASSES, MapElement, MapPrediction, class_colour_bgr

from .ap import APAccumulator
from .iou import ALL_NOTE, IoUAccumulator
from .planning import combine, planning_success

NAMES = {CLASSES[c]: CLASS_LABELS[c] for c in LINE_CLASSES}
#: AP protocols reported (evaluation.ap); the split-wide "superfusion" one is the project's headline
PROTOCOLS = ("superfusion", "superfusion-public", "maptr")
_PROTOCOL_LABELS = {"superfusion": "SuperFusion protocol", "maptr": "MapTR protocol",
                    "superfusion-public": "SuperFusion public-code protocol (the authors' evaluation code, "
                                          "as the paper's numbers)"}


def evaluate_split(preds: list[MapPrediction], gt_of: Callable[[str], list[MapElement]],
                   grid: BEVGrid | None = None, planning: bool = True, n_goals: int = 5, seed: int = 0,
                   progress: bool = True,
                   public_gt_of: Callable[[str], list[MapElement]] | None = None) -> dict:
    """All metrics over a split. ``gt_of(token)`` returns the GT elements (ego metres)
    of a sample; ``public_gt_of(token)`` the GT of the authors' centred patch that the
    superfusion-public protocol scores against (``NuScenesReader.map_elements_public``;
    without it that protocol gets ``gt_of``'s elements, and its numbers are then not the
    authors' code's). Returns {"frames", "grid", "iou", "ap": {protocol: ...} for
    ``PROTOCOLS``, "planning" (when asked)}."""
    from tqdm import tqdm

    grid = grid or BEVGrid(0.15)
    iou = IoUAccumulator(grid)
    aps = {p: APAccumulator(p, grid) for p in PROTOCOLS}
    plans = []
    for k, pred in enumerate(tqdm(preds, desc="evaluate", unit="frame", disable=not progress)):
        gt = gt_of(pred.token)
        iou.add(rasterize(pred.elements, grid).semantic, rasterize(gt, grid).semantic)
        for name, acc in aps.items():
            acc.add(pred.elements, public_gt_of(pred.token) if name == "superfusion-public" and public_gt_of else gt)
        if planning:
            plans.append(planning_success(pred.elements, gt, n_goals=n_goals, seed=seed + k))
    out = {"frames": len(preds), "grid": {"resolution": grid.resolution, "shape": list(grid.shape)},
           "iou": iou.result(), "ap": {p: a.result() for p, a in aps.items()},
           "ap_thresholds": {p: list(a.thresholds) for p, a in aps.items()}}
    if planning:
        out["planning"] = combine(plans)
    return out


def _pct(v) -> str:
    return "-" if v is None or (isinstance(v, float) and math.isnan(v)) else f"{100 * v:.1f}"


def _pct_sign(v) -> str:
    p = _pct(v)
    return p if p == "-" else f"{p} %"


def _class_table(title: str, per_class: dict, intervals: list[str], key=None) -> list[str]:
    get = (lambda d: d) if key is None else (lambda d: d[key])
    lines = [f"### {title}", "", "| Range | Divider | Ped crossing | Boundary | Mean |", "|---|---|---|---|---|"]
    for iv in intervals:
        label = "0-90 m (all)" if iv == "all" else f"{iv} m"
        cells = [_pct(get(per_class[CLASSES[c]][iv])) for c in LINE_CLASSES]
        lines.append(f"| {label} | " + " | ".join(cells) + f" | {_pct(per_class['mean'][iv])} |")
    return lines + [""]


def markdown_tables(results: dict) -> str:
    """Paper-style Markdown tables (values in %) of ``evaluate_split``'s results."""
    iv = list(results["iou"]["mean"])
    parts = [f"## Evaluation ({results['frames']} frames, {results['grid']['resolution']} m grid)", ""]
    if results.get("ablate"):
        parts += [f"Predictions made WITHOUT the {results['ablate']} (`predict --ablate {results['ablate']}`).", ""]
    parts += _class_table("IoU (rasterised vectors)", results["iou"], iv)
    if "all" in iv:
        parts[-1:] = [ALL_NOTE, ""]  # under the table: what its 0-90 m (all) row is
    for p, label in _PROTOCOL_LABELS.items():
        if p not in results["ap"]:
            continue
        thr = " / ".join(f"{t:g}" for t in results["ap_thresholds"][p])
        parts += _class_table(f"AP, {label} (mean over Chamfer thresholds {thr} m)", results["ap"][p], iv, "mean")
    if "modality" in results:
        from .modality import markdown as modality_markdown

        m = results["modality"]
        parts += [f"### Modality check (network raster IoU on its own grid, {m['frames']} frames)", "",
                  modality_markdown(m), ""] + [f"- {v}" for v in m.get("verdict", [])] + [""]
    if "planning" in results:
        pl = results["planning"]
        o = pl["outcomes"]
        parts += ["### Planning success (DWA)", "",
                  "| Goals | Success | Crossed a GT boundary | No path | Timeout | Map-dependent goals | Success on those |",
                  "|---|---|---|---|---|---|---|",
                  f"| {pl['n_goals']} | {_pct_sign(pl['success_rate'])} | {o['crossed']} | {o['no_path']} | {o['timeout']} "
                  f"| {pl.get('n_map_dependent', 0)} | {_pct_sign(pl.get('success_rate_map_dependent', float('nan')))} |", "",
                  "Map-dependent goals: those that planning on an empty map fails (driving straight at the goal "
                  "crosses a GT boundary); success on them is what ranks maps.", ""]
    return "\n".join(parts)


def iou_plot(iou: dict, size=(640, 420)) -> np.ndarray:
    """BGR picture: IoU (%) against distance (interval centres), one line per class."""
    W, H = size
    img = np.full((H, W, 3), 255, np.uint8)
    x0, x1, y0, y1 = 70, W - 160, 30, H - 60
    ivs = [k for k in iou["mean"] if k != "all"]
    cx = [np.mean([float(v) for v in k.split("-")]) for k in ivs]
    xmax = max(float(ivs[-1].split("-")[1]), 1.0) if ivs else X_RANGE[1]
    px = lambda d: int(round(x0 + (x1 - x0) * d / xmax))
    py = lambda v: int(round(y1 - (y1 - y0) * v))
    grey, black = (200, 200, 200), (0, 0, 0)
    for v in np.linspace(0, 1, 6):
        cv2.line(img, (x0, py(v)), (x1, py(v)), grey, 1)
        cv2.putText(img, f"{100 * v:.0f}", (x0 - 40, py(v) + 5), cv2.FONT_HERSHEY_SIMPLEX, 0.45, black, 1, cv2.LINE_AA)
    for k in ivs:
        for e in k.split("-"):
            cv2.line(img, (px(float(e)), y1), (px(float(e)), y1 + 5), black, 1)
            cv2.putText(img, e, (px(float(e)) - 8, y1 + 22), cv2.FONT_HERSHEY_SIMPLEX, 0.45, black, 1, cv2.LINE_AA)
    cv2.rectangle(img, (x0, y0), (x1, y1), black, 1)
    cv2.putText(img, "distance ahead (m)", ((x0 + x1) // 2 - 70, H - 12), cv2.FONT_HERSHEY_SIMPLEX, 0.5, black, 1, cv2.LINE_AA)
    cv2.putText(img, "IoU (%)", (8, y0 - 10), cv2.FONT_HERSHEY_SIMPLEX, 0.5, black, 1, cv2.LINE_AA)
    colours = {**{CLASSES[c]: class_colour_bgr(c) for c in LINE_CLASSES}, "mean": (0, 0, 0)}
    for n, (name, col) in enumerate(colours.items()):
        vals = [iou[name][k] for k in ivs]
        pts = [(px(d), py(v)) for d, v in zip(cx, vals) if np.isfinite(v)]
        for a, b in zip(pts[:-1], pts[1:]):
            cv2.line(img, a, b, col, 2, cv2.LINE_AA)
        for p in pts:
            cv2.circle(img, p, 4, col, -1, cv2.LINE_AA)
        ly = y0 + 20 + 24 * n
        cv2.line(img, (x1 + 15, ly - 5), (x1 + 40, ly - 5), col, 2, cv2.LINE_AA)
        cv2.putText(img, NAMES.get(name, "Mean"), (x1 + 46, ly), cv2.FONT_HERSHEY_SIMPLEX, 0.45, black, 1, cv2.LINE_AA)
    return img


def write_report(results: dict, out_dir) -> dict[str, Path]:
    """Write results.json (NaN -> null), report.md and iou_vs_distance.png into ``out_dir``."""
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    paths = {"json": write_json(out / "results.json", jsonable(results))}
    paths["markdown"] = write_atomic(out / "report.md", markdown_tables(results) + "\n", fsync=False)
    ok, buf = cv2.imencode(".png", iou_plot(results["iou"]))
    paths["plot"] = write_atomic(out / "iou_vs_distance.png", buf.tobytes(), fsync=False)
    return paths
