"""The BEV grid (conventions: docs/design.md), and the one source of the BEV extent.

By default x forward in [0, 90) m, y left in [-15, 15) m (``X_RANGE``, ``Y_RANGE``), square
cells of ``resolution`` metres; the distance intervals (``INTERVALS_M``) cut x into 30 m
ranges. Every default extent of the project (the grid, ModelConfig, the GT patch, the
evaluation's intervals and bands, the authors' centred AP patch) is read from here.
Rasters are (C, H, W): row i covers y = ymin + (i + 0.5) r, column j covers
x = xmin + (j + 0.5) r. "Pixel coordinates" (u, v) are continuous with pixel (j, i)'s
centre at (u, v) = (j, i) -- the convention OpenCV drawing functions use.
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np

#: The BEV extent (ego metres): x forward, y left -- the paper's 90 m x 30 m patch ahead.
X_RANGE = (0.0, 90.0)
Y_RANGE = (-15.0, 15.0)
#: the same extent as the (xmin, xmax, ymin, ymax) patch the map readers take
PATCH = (X_RANGE[0], X_RANGE[1], Y_RANGE[0], Y_RANGE[1])
#: length of one distance interval along x (metres): the paper reports 0-30, 30-60, 60-90 m
INTERVAL_STEP_M = 30.0


def interval_edges(x_range: tuple[float, float] = X_RANGE, step: float = INTERVAL_STEP_M) -> tuple[float, ...]:
    """Edges along x of the distance intervals: ``x_range`` cut every ``step`` metres
    (the last interval ends at the far edge, shorter where ``step`` does not divide it)."""
    lo, hi = float(x_range[0]), float(x_range[1])
    if not (hi > lo and step > 0):
        raise ValueError(f"x_range / step: expected hi > lo and step > 0, got {x_range} / {step}")
    n = max(1, int(np.ceil((hi - lo) / step - 1e-9)))
    return tuple(min(lo + k * step, hi) for k in range(n)) + (hi,)


#: Distance interval edges along x (metres): [0, 30), [30, 60), [60, 90).
INTERVALS_M = interval_edges()
#: ``INTERVALS_M`` as (start, end) pairs
INTERVAL_PAIRS_M = tuple(zip(INTERVALS_M[:-1], INTERVALS_M[1:]))


@dataclass(frozen=True)
class BEVGrid:
    resolution: float = 0.15
    xmin: float = X_RANGE[0]
    xmax: float = X_RANGE[1]
    ymin: float = Y_RANGE[0]
    ymax: float = Y_RANGE[1]

    @property
    def W(self) -> int:
        """Number of columns (along x)."""
        return int(round((self.xmax - self.xmin) / self.resolution))

    @property
    def H(self) -> int:
        """Number of rows (along y)."""
        return int(round((self.ymax - self.ymin) / self.resolution))

    @property
    def shape(self) -> tuple[int, int]:
        return (self.H, self.W)

    def ego_to_pixel(self, xy) -> np.ndarray:
        """Ego metres (N, 2) [x, y] -> continuous pixel coords (N, 2) [u=col, v=row]."""
        xy = np.asarray(xy, dtype=np.float64)
        u = (xy[..., 0] - self.xmin) / self.resolution - 0.5
        v = (xy[..., 1] - self.ymin) / self.resolution - 0.5
        return np.stack([u, v], axis=-1)

    def pixel_to_ego(self, uv) -> np.ndarray:
        """Continuous pixel coords (N, 2) [u=col, v=row] -> ego metres (N, 2) [x, y]."""
        uv = np.asarray(uv, dtype=np.float64)
        x = self.xmin + (uv[..., 0] + 0.5) * self.resolution
        y = self.ymin + (uv[..., 1] + 0.5) * self.resolution
        return np.stack([x, y], axis=-1)

    @property
    def cell_dtype(self) -> type:
        """The narrowest signed integer type holding every flat cell id (row * W + col): a
        stable argsort of 16-bit ids is numpy's radix sort, several times faster than on
        int64 ids and in the same order."""
        n = self.H * self.W
        return np.int16 if n < 2 ** 15 else np.int32 if n < 2 ** 31 else np.int64

    def cell_index(self, xy) -> tuple[np.ndarray, np.ndarray]:
        """Integer (row, col) of the cells holding ego points (N, 2); -1 where outside."""
        xy = np.asarray(xy, dtype=np.float64)
        col = np.floor((xy[..., 0] - self.xmin) / self.resolution).astype(np.int64)
        row = np.floor((xy[..., 1] - self.ymin) / self.resolution).astype(np.int64)
        bad = (col < 0) | (col >= self.W) | (row < 0) | (row >= self.H)
        col[bad] = -1
        row[bad] = -1
        return row, col

    def interval_slices(self, edges=INTERVALS_M) -> list[slice]:
        """Column slices of the distance intervals (default ``INTERVALS_M``)."""
        cols = [int(round((e - self.xmin) / self.resolution)) for e in edges]
        return [slice(a, b) for a, b in zip(cols[:-1], cols[1:])]

    def pixels(self, metres: float) -> float:
        """A length in metres expressed in pixels."""
        return metres / self.resolution


#: width of the lines the GT rasters draw (HDMapNet: 5 px at 0.15 m)
DEFAULT_LINE_WIDTH_M = 0.75


def line_width_px(grid: BEVGrid, width_m: float = DEFAULT_LINE_WIDTH_M) -> int:
    """Line width in whole pixels on ``grid`` (at least 1), before OpenCV's odd widths."""
    return max(1, int(round(width_m / grid.resolution)))


def drawn_line_width_px(grid: BEVGrid, width_m: float = DEFAULT_LINE_WIDTH_M) -> int:
    """The width in pixels the rasteriser actually draws: OpenCV draws odd widths only,
    so an even width becomes the next odd one (0.75 m: 5 px at 0.15 m, 3 px = 1.5 m at
    0.5 m)."""
    w = line_width_px(grid, width_m)
    return w if w % 2 == 1 else w + 1


def to_picture(raster: np.ndarray) -> np.ndarray:
    """A (H, W[, C]) BEV raster turned for people: forward (x) up, left (y) to the left."""
    r = np.asarray(raster)
    return np.ascontiguousarray(np.swapaxes(r, 0, 1)[::-1, ::-1])
