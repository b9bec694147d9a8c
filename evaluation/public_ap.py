"""The authors' released AP evaluation, rule for rule (``protocol="superfusion-public"``).

haomo-ai/SuperFusion's ``evaluate_json_split.py`` (HDMapNet's evaluation, split into three
intervals) computes, as measured by running it (``scripts/public_ap_reference.py``,
tests/test_public_ap.py):

- canvas: the 180 x 30 m patch CENTRED on the ego (x in [-90, 90], y in [-15, 15]) at
  0.15 m, 1200 x 200 cells; a point (x, y) lands on column int((x + 90) * 1200 / 180)
  and row int((y + 15) * 200 / 30) (truncated);
- drawing: one uint8 canvas per class (divider, ped_crossing, boundary); the elements of
  the class in order, each clipped to the patch, drawn with OpenCV ``polylines``
  ``thickness=5`` (7 px wide on OpenCV 4.5 - 5.x) in its instance id; ids count 1, 2, ...
  over all classes in the order divider, ped_crossing, boundary (one per drawn line
  piece); a later instance overwrites an earlier one, ids above 255 saturate at 255;
- a prediction's confidence is the ``confidence_level`` of the id's position in the list
  built per element (so an element the patch cuts into pieces shifts the later ones,
  as in their code), stored as float32;
- the canvas is cut to its front half (x >= 0) AFTER drawing, then into thirds
  (columns 0-199, 200-399, 400-599 = 0-30, 30-60, 60-90 m); an instance of an interval is
  an id with pixels in that third; its points are (row, column) x 0.15 m;
- per frame, class and interval with a prediction OR a GT instance: Chamfer distance
  CD(p, g) = min(mean over p's pixels of the distance to g's nearest pixel, threshold)
  (``bidirectional``: the mean of both one-way means) and pixel IoU(p, g) =
  |p & g| / (|p | g| + 1e-7); repeatedly the pair with the smallest CD (first in row-major
  order on a tie) is taken while CD < threshold: a true positive if IoU >= 0.1, and
  either way that prediction and that GT leave the matrix (a failed IoU gate consumes
  both); the frame's predictions, in a stable sort by ASCENDING confidence (matched ones
  in matching order before unmatched ones in id order), give precision TP / (TP + FP) and
  recall TP / n_GT (float32); the frame's AP = the sum over the float32 recall levels
  ``torch.linspace(0.1, 1, 10)`` of the highest precision at a recall >= the level, / 10
  (0 without GT);
- a cell (class, interval, threshold) is the mean of the per-frame APs over the frames
  counted; the overall "AP" of a class is the count-weighted mean of its three
  intervals' per-frame APs (reported as the interval "all"), not an evaluation on 0-90 m.

Their ground truth (``datasets.map_expansion.MapExpansion.elements_public``) comes from
the same centred patch; pass it as the GT elements. Differences from their run: their
Chamfer distances are float32 ``torch.cdist`` by matrix products (a distance of 0 reads
up to 0.016 m, measured on CPU); here distances are exact (an exact tie goes to the first pair in row-major order).
"""
from __future__ import annotations

import cv2
import numpy as np
import shapely
from shapely.geometry import LineString, box

from superfusion.runtime.errors import ConfigError
from superfusion.runtime.grid import INTERVALS_M, X_RANGE, Y_RANGE
from superfusion.runtime.types import LINE_CLASSES, MapElement

from .iou import interval_names

#: their patch (metres): x from -90 to 90, y from -15 to 15, centred on the ego -- derived
#: from the BEV extent (their xbound is [-x_max, x_max], of which the front half is scored)
XBOUND, YBOUND = (-X_RANGE[1], X_RANGE[1]), Y_RANGE
#: their OpenCV ``thickness`` argument (7 px lines on OpenCV 4.5 - 5.x)
THICKNESS = 5
#: ``torch.linspace(0.1, 1, 10)`` in float32, as their code builds its recall levels
#: (tests/test_public_ap.py checks these against torch)
RECALL_LEVELS_F32 = np.array([0.1, 0.19999999, 0.29999998, 0.39999998, 0.49999997, 0.6, 0.70000005, 0.8,
                              0.9, 1.0], dtype=np.float32)
#: "0-30", "30-60", "60-90": equal parts of the canvas' front half, as their code cuts it
INTERVALS = tuple(interval_names(INTERVALS_M)[:-1])
_PAD = 300  # their confidence list is padded with -1 to this length


def public_canvases(elements: list[MapElement], resolution: float = 0.15):
    """(canvases (3, H, W_front) uint8 of instance ids per class, confidence per id
    (float32, index = id)) of one frame's elements drawn as their code draws them."""
    patch_w, patch_h = XBOUND[1] - XBOUND[0], YBOUND[1] - YBOUND[0]
    W, H = int(patch_w / resolution), int(patch_h / resolution)
    sx, sy = W / patch_w, H / patch_h
    patch = box(XBOUND[0], YBOUND[0], XBOUND[1], YBOUND[1])
    conf = [-1.0]
    idx = 1
    out = []
    for c in LINE_CLASSES:
        canvas = np.zeros((H, W), np.uint8)
        for e in elements:
            if e.cls != c or len(e.points) < 2:
                continue
            geom = LineString(np.asarray(e.points, float)[:, :2]).intersection(patch)
            if geom.is_empty:
                continue
            conf.append(float(e.confidence))
            for piece in (list(shapely.get_parts(geom)) if geom.geom_type == "MultiLineString" else [geom]):
                if piece.geom_type != "LineString":
                    continue
                xy = np.asarray(piece.coords, float)[:, :2]
                pts = np.stack([(xy[:, 0] - XBOUND[0]) * sx, (xy[:, 1] - YBOUND[0]) * sy], 1).astype(np.int32)
                if len(pts) < 2:
                    continue
                cv2.polylines(canvas, [pts.reshape(-1, 1, 2)], False, color=idx, thickness=THICKNESS)
                idx += 1
        out.append(canvas[:, W // 2:])
    conf += [-1.0] * max(0, _PAD - len(conf))
    return np.stack(out), np.asarray(conf, np.float32)


def _instances(crop: np.ndarray):
    """{id: boolean mask} of the ids present in a crop (ascending ids)."""
    return {int(i): crop == i for i in np.unique(crop) if i != 0}


def _frame_ap(P: dict, G: dict, conf: np.ndarray, thresholds, resolution: float, bidirectional: bool,
              iou_gate: float, ascending: bool) -> np.ndarray:
    """Per threshold, one frame's AP of one class in one interval (float32 arithmetic)."""
    pk, gk = list(P), list(G)
    n_p, n_g = len(pk), len(gk)
    cd = np.zeros((n_p, n_g))
    iou = np.zeros((n_p, n_g), np.float32)
    if n_p and n_g:
        gdt = [cv2.distanceTransform((~G[k]).astype(np.uint8), cv2.DIST_L2, cv2.DIST_MASK_PRECISE) for k in gk]
        pdt = [cv2.distanceTransform((~P[k]).astype(np.uint8), cv2.DIST_L2, cv2.DIST_MASK_PRECISE)
               for k in pk] if bidirectional else None
        for i, a in enumerate(pk):
            for j, b in enumerate(gk):
                d = float(gdt[j][P[a]].astype(np.float64).mean())
                if pdt is not None:
                    d = 0.5 * (d + float(pdt[i][G[b]].astype(np.float64).mean()))
                cd[i, j] = d * resolution
                inter = np.float32(np.count_nonzero(P[a] & G[b]))
                union = np.float32(np.count_nonzero(P[a] | G[b]))
                iou[i, j] = inter / (union + np.float32(1e-7))
    out = np.zeros(len(thresholds), np.float32)
    for t, thr in enumerate(thresholds):
        m = np.minimum(cd, thr)
        taken_p = np.zeros(n_p, bool)
        matched = []  # prediction rows, in matching order
        if n_p and n_g:
            while True:
                flat = int(np.argmin(m))
                i, j = divmod(flat, n_g)
                if m[i, j] >= thr:
                    break
                if iou[i, j] >= np.float32(iou_gate):
                    matched.append(i)
                    taken_p[i] = True
                m[i, :] = thr
                m[:, j] = thr
        items = [(conf[pk[i]], 1) for i in matched] + [(conf[pk[i]], 0) for i in range(n_p) if not taken_p[i]]
        items.sort(key=(lambda x: x[0]) if ascending else (lambda x: -x[0]))  # stable, as Python's sorted
        tp = np.cumsum([x[1] for x in items]).astype(np.float32)
        n = np.arange(1, len(items) + 1, dtype=np.float32)
        if n_g == 0 or not items:
            continue  # no GT: recall undefined, never reaches a level; no prediction: 0
        precision = tp / n
        recall = tp / np.float32(n_g)
        acc = np.float32(0.0)
        for r in RECALL_LEVELS_F32:
            ok = recall >= r
            if ok.any():
                acc = np.float32(acc + precision[ok].max())
        out[t] = acc / np.float32(len(RECALL_LEVELS_F32))
    return out


class PublicAP:
    """Accumulates the authors' per-frame AP (see the module docstring) over a split."""

    def __init__(self, thresholds=(0.2, 0.5, 1.0), resolution: float = 0.15, bidirectional: bool = False,
                 iou_gate: float = 0.1, ascending: bool = True):
        if resolution <= 0:
            raise ConfigError(f"resolution: expected a positive cell size in metres, got {resolution}")
        self.thresholds = tuple(float(t) for t in thresholds)
        self.resolution = float(resolution)
        self.bidirectional = bool(bidirectional)
        self.iou_gate = float(iou_gate)
        self.ascending = bool(ascending)
        T = len(self.thresholds)
        C = len(LINE_CLASSES)
        self.sums = np.zeros((len(INTERVALS), C, T), np.float32)
        self.counts = np.zeros((len(INTERVALS), C), np.float32)
        #: GT instances per interval, and (last row) per front half (an instance in several intervals once)
        self.n_gt = np.zeros((len(INTERVALS) + 1, C), np.int64)
        #: per added frame: {interval: {"ap": (C, T) list, "count": (C,) list}}
        self.per_frame: list[dict] = []

    def add(self, pred_elements: list[MapElement], gt_elements: list[MapElement]) -> None:
        """One frame: predicted elements (ego metres, x ahead) and GT elements from the
        authors' centred patch (``MapExpansion.elements_public``)."""
        pmap, conf = public_canvases(pred_elements, self.resolution)
        gmap, _ = public_canvases(gt_elements, self.resolution)
        n = len(INTERVALS)
        split = pmap.shape[2] // n
        frame = {}
        for k, name in enumerate(INTERVALS):
            cols = slice(k * split, (k + 1) * split if k < n - 1 else pmap.shape[2])
            aps = np.zeros((len(LINE_CLASSES), len(self.thresholds)), np.float32)
            cnt = np.zeros(len(LINE_CLASSES), np.float32)
            for c in range(len(LINE_CLASSES)):
                P, G = _instances(pmap[c][:, cols]), _instances(gmap[c][:, cols])
                if not P and not G:
                    continue
                aps[c] = _frame_ap(P, G, conf, self.thresholds, self.resolution, self.bidirectional,
                                   self.iou_gate, self.ascending)
                cnt[c] = 1
                self.n_gt[k, c] += len(G)
            self.sums[k] += aps
            self.counts[k] += cnt
            frame[name] = {"ap": aps.tolist(), "count": cnt.tolist()}
        for c in range(len(LINE_CLASSES)):
            self.n_gt[-1, c] += len(np.unique(gmap[c][gmap[c] > 0]))
        self.per_frame.append(frame)

    def cells(self) -> dict:
        """{interval or "all": (C, T) float32 array}: their ``Average_precision_*`` and
        ``AP`` matrices (NaN where no frame counts)."""
        with np.errstate(invalid="ignore", divide="ignore"):
            out = {name: self.sums[k] / self.counts[k][:, None] for k, name in enumerate(INTERVALS)}
            out["all"] = self.sums.sum(0) / self.counts.sum(0)[:, None]
        return out


__all__ = ["PublicAP", "public_canvases", "RECALL_LEVELS_F32", "THICKNESS", "XBOUND", "YBOUND"]
