"""Instance average precision per class per distance interval, two protocols.

Both accumulate over a split (``add`` one frame at a time, then ``result``) and match
predictions in DESCENDING confidence over the whole split (the public SuperFusion code
sorts ascending - a bug not repeated here). Intervals: x in [0, 30), [30, 60),
[60, 90) m and "all". A class / interval without any ground-truth instance in the
split has AP NaN. Full definitions: docs/metrics.md.

SuperFusion protocol (``protocol="superfusion"``, thresholds 0.2 / 0.5 / 1.0 m):
  every predicted and GT instance is rasterised on its own with the GT line width
  (0.75 m = 5 px at 0.15 m) and cut to the interval's columns (instances with no pixel
  there are left out of that interval); its points are its pixel centres (metres).
  Chamfer distance CD(p, g) = mean over p's pixels of the distance to g's nearest
  pixel (one-way, pred -> GT; with ``bidirectional=True`` the mean of both one-way
  values). A prediction is a true positive iff, among the not yet matched GT instances
  of its frame with pixel IoU(p, g) >= 0.1, the one with the smallest CD has
  CD < threshold (that GT is then matched). AP = mean over recall levels
  0.1, 0.2, ..., 1.0 of the interpolated precision (the highest precision at any
  recall >= the level; 0 when the level is never reached).

MapTR protocol (``protocol="maptr"``, thresholds 0.5 / 1.0 / 1.5 m):
  every polyline is clipped to the interval's box and resampled to 100 points evenly
  spaced along its length (over all pieces of a clipped line). CD(p, g) = (mean over
  p's points of the distance to g's nearest point + the same from g to p) / 2. In
  descending confidence, a prediction is matched to the GT instance of its frame with
  the smallest CD; it is a true positive iff that CD < threshold and that GT is not
  matched yet (VOC style), else a false positive. AP = area under the precision-recall
  curve with the precision envelope (VOC "area" mode).
SuperFusion public-code protocol (``protocol="superfusion-public"``, thresholds 0.2 / 0.5 /
1.0 m): exactly what the authors' released evaluation code computes, rule for rule
(``evaluation.public_ap``, where every rule is listed): their canvas (the 180 m patch
centred on the ego, cut to its front half after drawing, truncated coordinates,
``thickness=5`` = 7 px, a later instance overwriting an earlier one), AP PER FRAME over
the frames with a prediction OR a GT instance of the class in the interval, greedy
smallest-Chamfer matching in which a failed IoU gate still consumes both, predictions
ranked by confidence ASCENDING (``ascending=False`` ranks descending instead), float32
recall levels, and as "all" the count-weighted mean of the three intervals. Its GT
elements must come from their patch (``NuScenesReader.map_elements_public``). On the
same predictions it reads up to 2x higher than the split-wide protocols.
The mean AP of an interval is the mean over classes and thresholds.
"""
from __future__ import annotations

import cv2
import numpy as np
from scipy.spatial.distance import cdist
from shapely.geometry import LineString, box

from superfusion.datasets.rasterize import DEFAULT_LINE_WIDTH_M, cv_thickness, draw_polylines, line_width_px
from superfusion.runtime.errors import ConfigError
from superfusion.runtime.grid import INTERVALS_M, BEVGrid
from superfusion.runtime.types import CLASSES, MapElement

from .iou import LINE_CLASSES, interval_names
from .public_ap import PublicAP

THRESHOLDS = {"superfusion": (0.2, 0.5, 1.0), "superfusion-public": (0.2, 0.5, 1.0), "maptr": (0.5, 1.0, 1.5)}
#: protocols on the per-instance rasters (the others sample points along the polylines)
_RASTER = ("superfusion", "superfusion-public")
RECALL_LEVELS = np.linspace(0.1, 1.0, 10)


def chamfer(a: np.ndarray, b: np.ndarray, bidirectional: bool = True) -> float:
    """Chamfer distance between point sets a (N, 2) and b (M, 2) (same units):
    mean over a of the distance to the nearest point of b, or, ``bidirectional``, the
    mean of that and the same from b to a. inf when either set is empty."""
    a = np.asarray(a, float).reshape(-1, 2)
    b = np.asarray(b, float).reshape(-1, 2)
    if len(a) == 0 or len(b) == 0:
        return float("inf")
    d = cdist(a, b)
    ab = d.min(axis=1).mean()
    return float((ab + d.min(axis=0).mean()) / 2) if bidirectional else float(ab)


def ap_interpolated(tp: np.ndarray, n_gt: int, levels=RECALL_LEVELS) -> float:
    """Mean interpolated precision at the recall ``levels`` of a ranked TP (1) / FP (0)
    sequence (already in descending confidence) with ``n_gt`` GT instances."""
    if n_gt == 0:
        return float("nan")
    tp = np.asarray(tp, float)
    if tp.size == 0:
        return 0.0
    ctp = np.cumsum(tp)
    recall = ctp / n_gt
    precision = ctp / np.arange(1, len(tp) + 1)
    out = []
    for r in levels:
        ok = recall >= r - 1e-9
        out.append(precision[ok].max() if ok.any() else 0.0)
    return float(np.mean(out))


def ap_area(tp: np.ndarray, n_gt: int) -> float:
    """Area under the precision-recall curve with the precision envelope (VOC area)."""
    if n_gt == 0:
        return float("nan")
    tp = np.asarray(tp, float)
    if tp.size == 0:
        return 0.0
    ctp = np.cumsum(tp)
    recall = np.r_[0.0, ctp / n_gt, 1.0]
    precision = np.r_[0.0, ctp / np.arange(1, len(tp) + 1), 0.0]
    precision = np.maximum.accumulate(precision[::-1])[::-1]
    i = np.flatnonzero(recall[1:] != recall[:-1])
    return float(((recall[i + 1] - recall[i]) * precision[i + 1]).sum())


def _sample_line(geom, num: int) -> np.ndarray:
    """``num`` points evenly spaced along all pieces of a (Multi)LineString."""
    parts = [np.asarray(g.coords)[:, :2] for g in getattr(geom, "geoms", [geom]) if g.length > 0]
    if not parts:
        return np.zeros((0, 2))
    lens = [np.r_[0.0, np.cumsum(np.hypot(*np.diff(p, axis=0).T))] for p in parts]
    total = sum(l[-1] for l in lens)
    t = np.linspace(0.0, total, num)
    out = np.zeros((num, 2))
    start = 0.0
    for k, (p, l) in enumerate(zip(parts, lens)):
        end = start + l[-1]
        m = (t >= start) & ((t <= end) if k == len(parts) - 1 else (t < end))
        s = t[m] - start
        out[m, 0] = np.interp(s, l, p[:, 0])
        out[m, 1] = np.interp(s, l, p[:, 1])
        start = end
    return out


class APAccumulator:
    """Instance AP of one protocol over a split; see the module docstring.

    grid: the raster of the SuperFusion protocol (0.15 m in the paper) and the extent
    of the intervals; thresholds (metres) default to the protocol's; ``bidirectional``
    switches the SuperFusion protocol's Chamfer to both ways; ``width_m`` its line width.
    """

    def __init__(self, protocol: str = "superfusion", grid: BEVGrid | None = None, thresholds=None,
                 bidirectional: bool = False, iou_gate: float = 0.1, width_m: float = DEFAULT_LINE_WIDTH_M,
                 num_points: int = 100, edges=INTERVALS_M, ascending: bool = True):
        if protocol not in THRESHOLDS:
            raise ConfigError(f"AP protocol: expected one of {sorted(THRESHOLDS)}, got {protocol!r}")
        self.protocol = protocol
        self.ascending = bool(ascending)  # superfusion-public only: the public code's rank order
        self.grid = grid or BEVGrid(0.15)
        self.thresholds = tuple(thresholds or THRESHOLDS[protocol])
        self.bidirectional = bidirectional
        self.iou_gate = iou_gate
        self.width_m = width_m
        self.num_points = num_points
        self.edges = tuple(edges)
        self.names = interval_names(edges)
        # per (class, interval): lists of (frame, confidences (P,), CD (P, G), IoU (P, G) or None, G)
        self.records: dict[tuple[int, str], list] = {(c, n): [] for c in LINE_CLASSES for n in self.names}
        self.frames = 0
        self.public: PublicAP | None = None
        if protocol == "superfusion-public":
            if self.edges != tuple(INTERVALS_M):
                raise ConfigError(f"AP protocol superfusion-public: its intervals are fixed at {INTERVALS_M} m, "
                                  f"got edges {self.edges}")
            self.public = PublicAP(self.thresholds, self.grid.resolution, bidirectional, iou_gate, ascending)

    # -- per-frame geometry ------------------------------------------------------------
    def _interval_boxes(self):
        g = self.grid
        # half-open [a, b): a line lying exactly on x = b belongs to the next interval
        boxes = [box(a, g.ymin, b - 1e-9, g.ymax) for a, b in zip(self.edges[:-1], self.edges[1:])]
        return boxes + [box(g.xmin, g.ymin, g.xmax, g.ymax)]

    def _raster_sets(self, elements: list[MapElement]):
        """Per element: per interval, (flat pixel indices in the interval's crop,
        crop mask); None where the element has no pixel there."""
        g = self.grid
        H, W = g.shape
        t = cv_thickness(line_width_px(g, self.width_m))
        slices = g.interval_slices(self.edges) + [slice(0, W)]
        out = []
        for e in elements:
            canvas = np.zeros((H, W), np.uint8)
            if len(e.points) >= 2:
                draw_polylines(canvas, g, [e.points], [1], t)
            elif len(e.points) == 1:
                r, c = g.cell_index(e.points)
                if r[0] >= 0:
                    canvas[r[0], c[0]] = 1
            per = []
            for sl in slices:
                crop = np.ascontiguousarray(canvas[:, sl])
                per.append(crop if crop.any() else None)
            out.append(per)
        return out

    def _point_sets(self, elements: list[MapElement]):
        boxes = self._interval_boxes()
        out = []
        for e in elements:
            per = []
            if len(e.points) >= 2:
                line = LineString(e.points)
                for b in boxes:
                    clipped = line.intersection(b)
                    pts = _sample_line(clipped, self.num_points) if not clipped.is_empty else np.zeros((0, 2))
                    per.append(pts if len(pts) else None)
            else:
                per = [None] * len(boxes)
            out.append(per)
        return out

    def pair_matrices(self, pred_elements: list[MapElement], gt_elements: list[MapElement],
                      interval: str = "all"):
        """(CD (P, G) metres, IoU (P, G) or None for MapTR) of one frame's instances of
        one class in ``interval``, rows / columns for the instances present there."""
        j = self.names.index(interval)
        if self.protocol in _RASTER:
            ps, gs = self._raster_sets(pred_elements), self._raster_sets(gt_elements)
            return self._raster_matrices([p[j] for p in ps if p[j] is not None], [g[j] for g in gs if g[j] is not None])
        ps, gs = self._point_sets(pred_elements), self._point_sets(gt_elements)
        P, G = [p[j] for p in ps if p[j] is not None], [g[j] for g in gs if g[j] is not None]
        return np.array([[chamfer(a, b, True) for b in G] for a in P]).reshape(len(P), len(G)), None

    def add(self, pred_elements: list[MapElement], gt_elements: list[MapElement]) -> None:
        """Add one frame's predicted and GT elements (ego metres; for superfusion-public
        the GT of the authors' centred patch, ``NuScenesReader.map_elements_public``)."""
        frame = self.frames
        self.frames += 1
        if self.public is not None:
            self.public.add(pred_elements, gt_elements)
            return
        for c in LINE_CLASSES:
            preds = [e for e in pred_elements if e.cls == c]
            gts = [e for e in gt_elements if e.cls == c]
            if self.protocol in _RASTER:
                ps, gs = self._raster_sets(preds), self._raster_sets(gts)
            else:
                ps, gs = self._point_sets(preds), self._point_sets(gts)
            for j, name in enumerate(self.names):
                pi = [i for i in range(len(preds)) if ps[i][j] is not None]
                gi = [k for k in range(len(gts)) if gs[k][j] is not None]
                conf = np.array([preds[i].confidence for i in pi], float)
                if self.protocol in _RASTER:
                    cd, iou = self._raster_matrices([ps[i][j] for i in pi], [gs[k][j] for k in gi],
                                                    prune=self.iou_gate > 0)
                else:
                    cd = np.array([[chamfer(ps[i][j], gs[k][j], True) for k in gi] for i in pi]).reshape(len(pi), len(gi))
                    iou = None
                self.records[(c, name)].append((frame, conf, cd, iou, len(gi)))

    def _raster_matrices(self, pmasks, gmasks, prune: bool = False):
        """CD (P, G) in metres and pixel IoU (P, G) of instance masks. With ``prune``,
        pairs that cannot pass the IoU gate get CD inf without computing it, and each
        distance transform covers only the boxes of the GT and its candidates."""
        r = self.grid.resolution
        P, G = len(pmasks), len(gmasks)
        cd = np.full((P, G), np.inf)
        iou = np.zeros((P, G))
        if P == 0 or G == 0:
            return cd, iou
        pon = [m.astype(bool) for m in pmasks]
        gon = [m.astype(bool) for m in gmasks]
        pbox = [cv2.boundingRect(m) for m in pmasks]
        gbox = [cv2.boundingRect(m) for m in gmasks]
        n_p, n_g = [int(m.sum()) for m in pon], [int(m.sum()) for m in gon]
        H, W = pmasks[0].shape
        for k in range(G):
            xb, yb, wb, hb = gbox[k]
            cand = []
            for i in range(P):
                xa, ya, wa, ha = pbox[i]
                if xa < xb + wb and xb < xa + wa and ya < yb + hb and yb < ya + ha:
                    inter = np.count_nonzero(pon[i] & gon[k])
                    iou[i, k] = inter / (n_p[i] + n_g[k] - inter)
                if not prune or (iou[i, k] > 0 and iou[i, k] >= self.iou_gate):
                    cand.append(i)
            if not cand:
                continue
            if prune:  # exact within the union of the boxes: every candidate pixel is inside
                x0 = min([xb] + [pbox[i][0] for i in cand])
                y0 = min([yb] + [pbox[i][1] for i in cand])
                x1 = max([xb + wb] + [pbox[i][0] + pbox[i][2] for i in cand])
                y1 = max([yb + hb] + [pbox[i][1] + pbox[i][3] for i in cand])
            else:
                x0, y0, x1, y1 = 0, 0, W, H
            win = (slice(y0, y1), slice(x0, x1))
            gdt = cv2.distanceTransform((1 - gmasks[k][win]).astype(np.uint8), cv2.DIST_L2, cv2.DIST_MASK_PRECISE)
            for i in cand:
                d = gdt[pon[i][win]].mean()
                if self.bidirectional:
                    pdt = cv2.distanceTransform((1 - pmasks[i][win]).astype(np.uint8), cv2.DIST_L2, cv2.DIST_MASK_PRECISE)
                    d = 0.5 * (d + pdt[gon[k][win]].mean())
                cd[i, k] = d * r
        return cd, iou

    # -- matching ------------------------------------------------------------------------
    def _tp_sequence(self, recs, thr: float):
        items = []  # (-confidence, frame, index)
        for frame, conf, _, _, _ in recs:
            items += [(-conf[i], frame, i) for i in range(len(conf))]
        items.sort()
        by_frame = {frame: (cd, iou, G) for frame, _, cd, iou, G in recs}
        matched = {frame: np.zeros(G, bool) for frame, (_, _, G) in by_frame.items()}
        tp = np.zeros(len(items))
        for n, (_, frame, i) in enumerate(items):
            cd, iou, G = by_frame[frame]
            if G == 0:
                continue
            used = matched[frame]
            if self.protocol == "superfusion":
                ok = (~used) & (iou[i] >= self.iou_gate)
                if ok.any():
                    k = int(np.flatnonzero(ok)[np.argmin(cd[i][ok])])
                    if cd[i, k] < thr:
                        tp[n] = 1
                        used[k] = True
            else:
                k = int(np.argmin(cd[i]))
                if cd[i, k] < thr and not used[k]:
                    tp[n] = 1
                    used[k] = True
        return tp

    def _public_result(self) -> dict:
        assert self.public is not None
        cells = self.public.cells()
        out: dict = {}
        n_gt: dict = {}
        for ci, c in enumerate(LINE_CLASSES):
            cname = CLASSES[c]
            out[cname], n_gt[cname] = {}, {}
            for k, name in enumerate(self.names):
                aps = {f"{thr:g}": float(cells[name][ci, t]) for t, thr in enumerate(self.thresholds)}
                vals = np.array(list(aps.values()))
                aps["mean"] = float(vals.mean()) if np.all(np.isfinite(vals)) else float("nan")
                out[cname][name] = aps
                n_gt[cname][name] = int(self.public.n_gt[k, ci])  # row 3 ("all"): instances in 0-90 m
        return self._with_class_means(out, n_gt)

    def _with_class_means(self, out: dict, n_gt: dict) -> dict:
        """``out`` with "mean" (per interval, over the classes that have a finite AP) and "n_gt"."""
        out["mean"] = {}
        for name in self.names:
            vals = [out[CLASSES[c]][name]["mean"] for c in LINE_CLASSES]
            vals = [v for v in vals if np.isfinite(v)]
            out["mean"][name] = float(np.mean(vals)) if vals else float("nan")
        out["n_gt"] = n_gt
        return out

    def result(self) -> dict:
        """{class name: {interval: {"<thr>": AP, ..., "mean": mean over thresholds}},
        "mean": {interval: mean over classes and thresholds}, "n_gt": {class: {interval: n}}}."""
        if self.public is not None:
            return self._public_result()
        out: dict = {}
        n_gt: dict = {}
        for c in LINE_CLASSES:
            cname = CLASSES[c]
            out[cname], n_gt[cname] = {}, {}
            for name in self.names:
                recs = self.records[(c, name)]
                G = int(sum(r[4] for r in recs))
                n_gt[cname][name] = G
                aps = {}
                for thr in self.thresholds:
                    tp = self._tp_sequence(recs, thr)
                    aps[f"{thr:g}"] = ap_interpolated(tp, G) if self.protocol == "superfusion" else ap_area(tp, G)
                vals = np.array(list(aps.values()))
                aps["mean"] = float(vals.mean()) if np.all(np.isfinite(vals)) else float("nan")
                out[cname][name] = aps
        return self._with_class_means(out, n_gt)
