"""Map elements -> BEV rasters (ground truth for training, and AP rasters for evaluation).

Class priority where lines overlap: boundary > ped_crossing > divider (drawn last wins).
Directions (docs/design.md): angle = atan2(dy, dx) in the ego frame, label
(round(deg / 10) mod 36) + 1, 0 = background; both directions of a line are labelled.
"""
from __future__ import annotations

from dataclasses import dataclass
from functools import lru_cache

import cv2
import numpy as np

from superfusion.runtime.grid import DEFAULT_LINE_WIDTH_M, BEVGrid, line_width_px  # noqa: F401 - re-exported
from superfusion.runtime.types import CLASSES, LINE_CLASSES, NUM_DIRECTIONS, MapElement

#: HDMapNet draws 5 px at 0.15 m.
_SHIFT = 4  # fractional bits for sub-pixel OpenCV drawing
_DRAW_ORDER = LINE_CLASSES  # divider, ped_crossing, boundary: later wins


@dataclass
class GTRasters:
    """semantic (H, W) uint8 class ids; instance (H, W) int32 (0 = none, ids from 1 in
    element order); direction (2, H, W) uint8 labels of the two directions (0 = none)."""

    semantic: np.ndarray
    instance: np.ndarray
    direction: np.ndarray

    def one_hot(self) -> np.ndarray:
        """(4, H, W) float32 one-hot of ``semantic``."""
        return np.eye(len(CLASSES), dtype=np.float32)[self.semantic].transpose(2, 0, 1).copy()

    def direction_two_hot(self) -> np.ndarray:
        """(37, H, W) float32: 0.5 on each of the two direction bins of line pixels,
        1 on channel 0 elsewhere."""
        return direction_two_hot(self.direction)


def direction_two_hot(direction: np.ndarray) -> np.ndarray:
    """(2, H, W) direction labels -> (37, H, W) float32 two-hot target."""
    H, W = direction.shape[1:]
    out = np.zeros((NUM_DIRECTIONS + 1, H, W), dtype=np.float32)
    rows, cols = np.indices((H, W))
    for k in range(2):
        np.add.at(out, (direction[k], rows, cols), 0.5)
    return out


@lru_cache(maxsize=None)
def cv_thickness(width_px: int) -> int:
    """The OpenCV ``thickness`` argument that draws lines ``width_px`` wide.

    OpenCV versions disagree on what ``thickness`` means (5.x draws thickness 5 as 7 px),
    so measure it once instead of trusting it. OpenCV draws odd widths only; an even
    ``width_px`` gets the next wider line (2 px -> 3 px), so thin lines on coarse grids
    stay learnable rather than shrinking to 1 px."""
    best, best_err = 1, None
    for t in range(1, 2 * width_px + 2):
        c = np.zeros((3 * width_px + 8, 16), np.uint8)
        y = c.shape[0] // 2
        cv2.line(c, (0, y), (15, y), 1, t, cv2.LINE_8)
        drawn = int(c[:, 8].sum())
        err = (abs(drawn - width_px), drawn < width_px)  # on a tie, prefer the wider line
        if best_err is None or err < best_err:
            best, best_err = t, err
    return best


def direction_labels(dx: np.ndarray, dy: np.ndarray) -> np.ndarray:
    """Direction label (1..36) of vectors (dx, dy) in the ego frame."""
    deg = np.degrees(np.arctan2(dy, dx)) % 360.0
    return (np.floor(deg / 10.0 + 0.5).astype(np.int64) % NUM_DIRECTIONS) + 1


def _fixed(grid: BEVGrid, pts: np.ndarray) -> np.ndarray:
    uv = grid.ego_to_pixel(pts)
    return np.round(uv * (1 << _SHIFT)).astype(np.int32)


def draw_polylines(canvas: np.ndarray, grid: BEVGrid, polylines, values, thickness: int) -> None:
    """Draw ego-metre polylines onto ``canvas`` (H, W), each with its own value, in order.
    ``thickness`` is OpenCV's argument (see ``cv_thickness``)."""
    for pts, val in zip(polylines, values):
        if len(pts) < 2:
            continue
        cv2.polylines(canvas, [_fixed(grid, pts)], False, int(val), thickness, cv2.LINE_8, _SHIFT)


def rasterize(elements: list[MapElement], grid: BEVGrid, width_m: float = DEFAULT_LINE_WIDTH_M) -> GTRasters:
    """Rasterise vector elements (ego metres) onto ``grid``."""
    H, W = grid.shape
    t = cv_thickness(line_width_px(grid, width_m))
    semantic = np.zeros((H, W), np.uint8)
    instance = np.zeros((H, W), np.int32)
    direction = np.zeros((2, H, W), np.uint8)
    ids = {id(e): i + 1 for i, e in enumerate(elements)}
    for cls in _DRAW_ORDER:
        els = [e for e in elements if e.cls == cls and len(e.points) >= 2]
        if not els:
            continue
        draw_polylines(semantic, grid, [e.points for e in els], [cls] * len(els), t)
        draw_polylines(instance, grid, [e.points for e in els], [ids[id(e)] for e in els], t)
        # direction: every segment drawn with its own label, forward and backward
        for k, sign in enumerate((1.0, -1.0)):
            for e in els:
                p = e.points
                d = np.diff(p, axis=0) * sign
                keep = np.hypot(d[:, 0], d[:, 1]) > 1e-9
                labels = direction_labels(d[keep, 0], d[keep, 1])
                a, b = _fixed(grid, p[:-1][keep]), _fixed(grid, p[1:][keep])
                pairs = np.stack([a, b], axis=1)  # (segments, 2 points, xy)
                for lab in np.unique(labels):
                    segs = list(pairs[labels == lab])
                    cv2.polylines(direction[k], segs, False, int(lab), t, cv2.LINE_8, _SHIFT)
    return GTRasters(semantic, instance, direction)
