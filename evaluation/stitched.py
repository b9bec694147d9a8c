"""How well a stitched scene map (``postprocess.stitch``) matches the GT map.

Both maps are sampled every ``step_m`` along their polylines, in global metres, and
only the samples at least ``edge_m`` inside the area the frames saw
(``StitchedMap.observed`` > 0) count.
Per class:
- precision: share of predicted samples within ``tol_m`` of a GT sample of the class;
- recall: share of GT samples within ``tol_m`` of a predicted sample of the class;
- F1, the mean distance of matched predicted samples to the GT (metres), and the
  number of polylines on each side (a map that breaks one line into pieces shows as
  many more predicted polylines than GT ones).
"""
from __future__ import annotations

from typing import Any

import cv2
import numpy as np
from scipy.spatial import cKDTree  # pyright: ignore[reportAttributeAccessIssue] - exported at runtime, missing from scipy's stubs

from superfusion.postprocess.polyline import length, resample
from superfusion.postprocess.stitch import StitchedMap
from superfusion.runtime.types import CLASSES, LINE_CLASSES, MapElement


def _samples(elements: list[MapElement], cls: int, step_m: float) -> tuple[np.ndarray, np.ndarray]:
    """Samples (N, 2) every ``step_m`` along the class's polylines, and the index of the
    polyline each sample is on."""
    out, ids = [], []
    for i, e in enumerate(x for x in elements if x.cls == cls and len(x.points) >= 2):
        out.append(resample(e.points, max(2, int(np.ceil(length(e.points) / step_m)) + 1)))
        ids.append(np.full(len(out[-1]), i))
    if not out:
        return np.zeros((0, 2)), np.zeros(0, np.int64)
    return np.concatenate(out), np.concatenate(ids)


def seen_area(m: StitchedMap, edge_m: float = 1.0) -> np.ndarray:
    """(H, W) bool: cells at least ``edge_m`` inside the area the frames saw (a line just
    at a patch's side is cut by every frame's clipping, in the GT as in a prediction)."""
    seen = (m.observed > 0).astype(np.uint8)
    k = 2 * int(np.ceil(edge_m / m.grid.resolution)) + 1
    return cv2.erode(seen, np.ones((k, k), np.uint8), borderValue=0) > 0 if edge_m > 0 else seen > 0


def _inside(m: StitchedMap, seen: np.ndarray, xy: np.ndarray) -> np.ndarray:
    row, col = m.grid.cell_index(xy - m.origin)
    ok = row >= 0
    ok[ok] = seen[row[ok], col[ok]]
    return ok


def map_agreement(m: StitchedMap, gt: list[MapElement], tol_m: float = 1.0, step_m: float = 0.5,
                  edge_m: float = 1.0) -> dict:
    """{class name: {precision, recall, f1, mean_error_m, pred_lines, gt_lines}} plus
    "mean" (precision / recall / f1 averaged over the classes present in the GT)."""
    out: dict = {}
    seen = seen_area(m, edge_m)
    for cls in LINE_CLASSES:
        P, ip = _samples(m.elements, cls, step_m)
        G, ig = _samples(gt, cls, step_m)
        kp, kg = _inside(m, seen, P), _inside(m, seen, G)
        P, G = P[kp], G[kg]
        # polylines with at least one sample in the area the frames saw
        r: dict[str, Any] = {"pred_lines": len(np.unique(ip[kp])), "gt_lines": len(np.unique(ig[kg])),
             "pred_samples": len(P), "gt_samples": len(G)}
        if len(P) and len(G):
            dp, _ = cKDTree(G).query(P)
            dg, _ = cKDTree(P).query(G)
            prec, rec = float((dp <= tol_m).mean()), float((dg <= tol_m).mean())
            r.update(precision=prec, recall=rec, f1=2 * prec * rec / (prec + rec) if prec + rec else 0.0,
                     mean_error_m=float(dp[dp <= tol_m].mean()) if (dp <= tol_m).any() else None)
        else:
            r.update(precision=None if not len(P) else 0.0, recall=None if not len(G) else 0.0,
                     f1=None if not len(G) else 0.0, mean_error_m=None)
        out[CLASSES[cls]] = r
    present = [out[CLASSES[c]] for c in LINE_CLASSES if out[CLASSES[c]]["gt_samples"]]
    out["mean"] = {k: float(np.mean([r[k] or 0.0 for r in present])) if present else None
                   for k in ("precision", "recall", "f1")}
    return out


def agreement_table(res: dict, tol_m: float = 1.0) -> str:
    """Markdown table of ``map_agreement``'s result (percentages)."""
    pct = lambda v: "-" if v is None else f"{100 * v:.1f}"
    rows = [f"| class | precision @{tol_m:g} m | recall @{tol_m:g} m | F1 | mean error (m) | lines (pred / GT) |",
            "|---|---|---|---|---|---|"]
    for c in LINE_CLASSES:
        r = res[CLASSES[c]]
        err = "-" if r["mean_error_m"] is None else f"{r['mean_error_m']:.2f}"
        rows.append(f"| {CLASSES[c]} | {pct(r['precision'])} | {pct(r['recall'])} | {pct(r['f1'])} | {err} "
                    f"| {r['pred_lines']} / {r['gt_lines']} |")
    m = res["mean"]
    rows.append(f"| mean | {pct(m['precision'])} | {pct(m['recall'])} | {pct(m['f1'])} | | |")
    return "\n".join(rows)
