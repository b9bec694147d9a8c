"""Class masks and their one-pixel ridges (thinning), on the BEV grid's pixels.

Everything here works in pixel units of the raster it is given: rows along y, columns
along x (docs/design.md). Thinning runs on the list of mask pixels only (gathers from a
padded label image), never on the whole raster pixel by pixel.
"""
from __future__ import annotations

import cv2
import numpy as np

# 8 neighbours in Zhang-Suen order p2..p9: N, NE, E, SE, S, SW, W, NW as (drow, dcol)
_NEIGHBOURS = ((-1, 0), (-1, 1), (0, 1), (1, 1), (1, 0), (1, -1), (0, -1), (-1, -1))


def odd_kernel(px: float) -> int:
    """The odd kernel size (>= 1) nearest to ``px`` pixels."""
    k = max(1, int(round(px)))
    return k if k % 2 == 1 else k + 1


def class_masks(labels: np.ndarray, classes, close_px: int = 5) -> np.ndarray:
    """Per-class closed masks as one label image.

    labels: (H, W) integer class ids (argmax of the semantic head).
    close_px: morphological closing kernel (pixels, odd; 1 = none), per class.
    Returns (H, W) uint8: the class id where a class's closed mask is on, else 0 (where
    two classes' closings overlap, the later class in ``classes`` wins). Small pieces
    are removed later, on the ridge (in ``vectorize``), which is much cheaper than
    labelling the components of every mask.
    """
    out = np.zeros(labels.shape, np.uint8)
    kernel = np.ones((close_px, close_px), np.uint8) if close_px > 1 else None
    for c in classes:
        m = (labels == c).view(np.uint8)
        if kernel is not None:
            m = cv2.morphologyEx(m, cv2.MORPH_CLOSE, kernel)
        np.copyto(out, np.uint8(c), where=m.view(bool))
    return out


def _zhang_suen_tables() -> tuple[np.ndarray, np.ndarray]:
    """Deletion look-up tables (256,) bool of the two Zhang-Suen sub-iterations, indexed
    by the 8-bit code of the neighbours p2..p9 (bit k = neighbour k)."""
    codes = np.arange(256)
    nb = ((codes[:, None] >> np.arange(8)[None, :]) & 1).astype(bool)
    B = nb.sum(axis=1)
    A = (~nb & np.roll(nb, -1, axis=1)).sum(axis=1)  # 0 -> 1 transitions p2..p9,p2
    p2, p4, p6, p8 = nb[:, 0], nb[:, 2], nb[:, 4], nb[:, 6]
    base = (B >= 2) & (B <= 6) & (A == 1)
    first = base & ~(p2 & p4 & p6) & ~(p4 & p6 & p8)
    second = base & ~(p2 & p4 & p8) & ~(p2 & p6 & p8)
    return first, second


_TABLES = tuple(t.astype(np.uint8) for t in _zhang_suen_tables())
# correlation kernel giving each pixel the 8-bit code of its neighbours (bit k = p(k+2))
_CODE_KERNEL = np.zeros((3, 3), np.float32)
for _k, (_dr, _dc) in enumerate(_NEIGHBOURS):
    _CODE_KERNEL[_dr + 1, _dc + 1] = 2 ** _k


def class_seams(label_image: np.ndarray) -> np.ndarray:
    """(H, W) bool: line pixels with an 8-neighbour of a HIGHER class id (the class
    that won the overlap: boundary > ped_crossing > divider). Dropping them leaves the
    higher class whole and separates the lower one from it by a pixel."""
    hi = cv2.dilate(label_image, np.ones((3, 3), np.uint8))
    return (label_image > 0) & (hi > label_image)


def thin(label_image: np.ndarray, max_iter: int = 100) -> np.ndarray:
    """Zhang-Suen thinning of every class region of ``label_image``.

    label_image: (H, W) uint8, 0 = background, > 0 = class id. Regions of different
    classes are kept apart by dropping the lower class's pixels where they touch
    (``class_seams``), so one class's ridge never runs into another's. Returns (H, W) uint8 with the class
    ids on the one-pixel (8-connected) ridge. Each sub-iteration is one OpenCV
    correlation (the neighbour code of every pixel) and one 256-entry look-up table.
    """
    m = ((label_image > 0) & ~class_seams(label_image)).astype(np.uint8)
    for _ in range(max_iter):
        changed = False
        for table in _TABLES:
            code = cv2.filter2D(m, cv2.CV_8U, _CODE_KERNEL, borderType=cv2.BORDER_CONSTANT)
            kill = np.bitwise_and(cv2.LUT(code, table), m)
            if cv2.countNonZero(kill):
                m ^= kill
                changed = True
        if not changed:
            break
    return np.where(m > 0, label_image, 0).astype(np.uint8)
