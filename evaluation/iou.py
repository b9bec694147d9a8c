"""Semantic IoU per class per distance interval, accumulated over a split.

Protocol (SuperFusion / HDMapNet): per class c (divider, ped_crossing, boundary) and
per interval of x ([0, 30), [30, 60), [60, 90) m = thirds of the columns, and "all"),
IoU = sum over frames of |pred == c AND gt == c| / sum over frames of
|pred == c OR gt == c|. Intersections and unions are summed over the whole split
before dividing (not a mean of per-frame IoUs). A class that never occurs in either
raster of an interval has IoU NaN there ("no data", not 0 or 1).
"""
from __future__ import annotations

import numpy as np

from superfusion.runtime.errors import InputError
from superfusion.runtime.grid import INTERVALS_M, BEVGrid
from superfusion.runtime.types import CLASSES, LINE_CLASSES

__all__ = ["ALL_NOTE", "IoUAccumulator", "LINE_CLASSES", "gt_semantic", "interval_names"]

#: what an IoU table's "all" is (``IoUAccumulator.result``), printed under the tables: not
#: the mean of the three ranges, and it can lie below two of them
ALL_NOTE = ("'all' (0-90 m) pools the ranges: per class, intersections and unions are summed over all cells of "
            "0-90 m before dividing (the mean then averages the classes), not averaged over the three ranges, so a "
            "range counts by its union (cells predicted or labelled as the class there) and a class absent from a "
            "range (n/a) still counts: 'all' can lie below two of the three ranges.")


def gt_semantic(reader, token: str, grid: BEVGrid, line_width_m: float | None = None) -> np.ndarray:
    """The (H, W) GT class raster of a sample on ``grid``, as training rasterises it (the
    map elements of the grid's patch, lines ``line_width_m`` wide: a model's
    ``config.line_width_m``; None = the default width)."""
    from superfusion.datasets.rasterize import DEFAULT_LINE_WIDTH_M, rasterize

    els = reader.map_elements(token, patch=(grid.xmin, grid.xmax, grid.ymin, grid.ymax))
    return rasterize(els, grid, DEFAULT_LINE_WIDTH_M if line_width_m is None else line_width_m).semantic


def interval_names(edges=INTERVALS_M) -> list[str]:
    """Names of the distance intervals, e.g. "0-30", plus "all"."""
    return [f"{a:g}-{b:g}" for a, b in zip(edges[:-1], edges[1:])] + ["all"]


class IoUAccumulator:
    """``add`` (H, W) class-id rasters frame by frame, then ``result``."""

    def __init__(self, grid: BEVGrid, edges=INTERVALS_M):
        self.grid = grid
        self.slices = grid.interval_slices(edges)
        self.names = interval_names(edges)
        n = len(self.slices)
        self.inter = np.zeros((len(CLASSES), n), np.int64)
        self.union = np.zeros((len(CLASSES), n), np.int64)
        self.frames = 0

    def add(self, pred_semantic: np.ndarray, gt_semantic: np.ndarray) -> None:
        """Add one frame: ``pred_semantic`` and ``gt_semantic`` (H, W) class ids 0..3."""
        for name, a in (("pred_semantic", pred_semantic), ("gt_semantic", gt_semantic)):
            if np.shape(a) != self.grid.shape:
                raise InputError(name, f"a (H, W) = {self.grid.shape} class-id raster", f"shape {np.shape(a)}")
        p = np.asarray(pred_semantic).astype(np.int64)
        g = np.asarray(gt_semantic).astype(np.int64)
        k = len(CLASSES)
        for j, sl in enumerate(self.slices):
            # confusion counts of (gt, pred) pairs in the interval's columns
            conf = np.bincount((g[:, sl] * k + p[:, sl]).ravel(), minlength=k * k).reshape(k, k)
            tp = np.diag(conf)
            self.inter[:, j] += tp
            self.union[:, j] += conf.sum(0) + conf.sum(1) - tp
        self.frames += 1

    def merge(self, other: "IoUAccumulator") -> "IoUAccumulator":
        """Add the counts of ``other`` (frames accumulated elsewhere, e.g. by another
        data-parallel rank): the result is that of one accumulator that saw both sets of
        frames. Returns self."""
        if not isinstance(other, IoUAccumulator):
            raise InputError("other", "an IoUAccumulator", type(other).__name__)
        if other.grid.shape != self.grid.shape or other.names != self.names:
            raise InputError("other", f"an accumulator on a {self.grid.shape} grid with the intervals {self.names}",
                             f"{other.grid.shape} with {other.names}")
        self.inter += other.inter
        self.union += other.union
        self.frames += other.frames
        return self

    def result(self) -> dict:
        """{class name: {interval name: IoU}} for the line classes, plus "mean" (mean
        over the classes of each interval, NaN classes skipped)."""
        inter = np.c_[self.inter, self.inter.sum(1)]
        union = np.c_[self.union, self.union.sum(1)]
        with np.errstate(invalid="ignore", divide="ignore"):
            iou = np.where(union > 0, inter / np.maximum(union, 1), np.nan)
        out = {CLASSES[c]: {n: float(iou[c, j]) for j, n in enumerate(self.names)} for c in LINE_CLASSES}
        out["mean"] = {}
        for j, n in enumerate(self.names):
            vals = iou[list(LINE_CLASSES), j]
            vals = vals[np.isfinite(vals)]
            out["mean"][n] = float(vals.mean()) if vals.size else float("nan")
        return out
