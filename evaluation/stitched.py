"""How well a stitched scene map (``postprocess.stitch``) matches the GT map.

Both maps are sampled every ``step_m`` along their polylines, in global metres, and
only the samples inside the area the frames saw (``StitchedMap.observed`` > 0) count.
Per class:
- precision: share of predicted samples within ``tol_m`` of a GT sample of the class;
- recall: share of GT samples within ``tol_m`` of a predicted sample of the class;
- F1, the mean distance of matched predicted samples to the GT (metres), and the
  number of polylines on each side (a map that breaks one line into pieces shows as
  many more predicted polylines than GT ones).
"""
from __future__ import annotations

import numpy as np
from scipy.spatial import cKDTree

from superfusion.postprocess.polyline import length
from superfusion.postprocess.stitch import StitchedMap
from superfusion.runtime.types import CLASSES, MapElement


def _samples(elements: list[MapElement], cls: int, step_m: float) -> tuple[np.ndarray, int]:
    out, n = [], 0
    for e in elements:
        if e.cls != cls or len(e.points) < 2:
            continue
        p = np.asarray(e.points, float)
        seg = np.hypot(*np.diff(p, axis=0).T)
        s = np.r_[0.0, np.cumsum(seg)]
        k = max(2, int(np.ceil(length(p) / step_m)) + 1)
        t = np.linspace(0.0, s[-1], k)
        out.append(np.stack([np.interp(t, s, p[:, 0]), np.interp(t, s, p[:, 1])], 1))
        n += 1
    return (np.concatenate(out) if out else np.zeros((0, 2))), n


def _inside(m: StitchedMap, xy: np.ndarray) -> np.ndarray:
    row, col = m.grid.cell_index(xy - m.origin)
    ok = row >= 0
    ok[ok] = m.observed[row[ok], col[ok]] > 0
    return ok


def map_agreement(m: StitchedMap, gt: list[MapElement], tol_m: float = 1.0, step_m: float = 0.5) -> dict:
    """{class name: {precision, recall, f1, mean_error_m, pred_lines, gt_lines}} plus
    "mean" (precision / recall / f1 averaged over the classes present in the GT)."""
    out: dict = {}
    for cls in (1, 2, 3):
        P, n_p = _samples(m.elements, cls, step_m)
        G, n_g = _samples(gt, cls, step_m)
        P, G = P[_inside(m, P)], G[_inside(m, G)]
        r = {"pred_lines": n_p, "gt_lines": n_g, "pred_samples": len(P), "gt_samples": len(G)}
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
    present = [out[CLASSES[c]] for c in (1, 2, 3) if out[CLASSES[c]]["gt_samples"]]
    out["mean"] = {k: float(np.mean([r[k] or 0.0 for r in present])) if present else None
                   for k in ("precision", "recall", "f1")}
    return out


def agreement_table(res: dict, tol_m: float = 1.0) -> str:
    """Markdown table of ``map_agreement``'s result (percentages)."""
    pct = lambda v: "-" if v is None else f"{100 * v:.1f}"
    rows = [f"| class | precision @{tol_m:g} m | recall @{tol_m:g} m | F1 | mean error (m) | lines (pred / GT) |",
            "|---|---|---|---|---|---|"]
    for c in (1, 2, 3):
        r = res[CLASSES[c]]
        err = "-" if r["mean_error_m"] is None else f"{r['mean_error_m']:.2f}"
        rows.append(f"| {CLASSES[c]} | {pct(r['precision'])} | {pct(r['recall'])} | {pct(r['f1'])} | {err} "
                    f"| {r['pred_lines']} / {r['gt_lines']} |")
    m = res["mean"]
    rows.append(f"| mean | {pct(m['precision'])} | {pct(m['recall'])} | {pct(m['f1'])} | | |")
    return "\n".join(rows)
