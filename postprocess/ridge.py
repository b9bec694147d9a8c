"""Class masks and their one-pixel ridges (thinning), on the BEV grid's pixels.

Everything here works in pixel units of the raster it is given: rows along y, columns
along x (DESIGN.md). Thinning runs on the list of mask pixels only (gathers from a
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
    are removed later, on the ridge (``trace.large_pieces``), which is much cheaper than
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


_TABLES = _zhang_suen_tables()


def thin(label_image: np.ndarray, max_iter: int = 50) -> np.ndarray:
    """Zhang-Suen thinning of every class region of ``label_image`` at once.

    label_image: (H, W) uint8, 0 = background, > 0 = class id; regions of different
    classes are thinned independently (a neighbour counts only if it has the same id).
    Returns (H, W) uint8 of the same ids on the one-pixel (8-connected) ridge.
    Works on the list of region pixels (gathers + a 256-entry look-up table per
    sub-iteration); only pixels next to a deletion are re-examined.
    """
    H, W = label_image.shape
    pad = np.zeros((H + 2, W + 2), np.uint8)
    pad[1:-1, 1:-1] = label_image
    flat = pad.reshape(-1)
    Wp = W + 2
    offs = np.array([dr * Wp + dc for dr, dc in _NEIGHBOURS], np.int64)
    active = np.flatnonzero(flat)
    for _ in range(max_iter):
        deleted_any = []
        for table in _TABLES:
            if active.size == 0:
                break
            cls = flat[active]
            nb = flat[active[:, None] + offs[None, :]] == cls[:, None]
            kill = table[np.packbits(nb, axis=1, bitorder="little")[:, 0]]
            if kill.any():
                gone = active[kill]
                flat[gone] = 0
                deleted_any.append(gone)
                active = active[~kill]
        if not deleted_any:
            break
        # next pass: only still-on pixels next to something deleted in this pass
        gone = np.concatenate(deleted_any)
        mark = np.zeros(flat.size, bool)
        mark[(gone[:, None] + offs[None, :]).ravel()] = True
        mark &= flat > 0
        active = np.flatnonzero(mark)
    return pad[1:-1, 1:-1].copy()


def centre_offsets(label_image: np.ndarray, rows: np.ndarray, cols: np.ndarray, radius_px: int) -> np.ndarray:
    """Offset (N, 2) [du, dv] in pixels from each ridge pixel to the centroid of the
    pixels of ITS class in the (2 radius + 1)^2 box around it (gathered for the ridge
    pixels only). Thinning leaves the ridge up to half a pixel off the line's centre;
    the component of this offset across the line corrects that."""
    H, W = label_image.shape
    n = len(rows)
    if n == 0:
        return np.zeros((0, 2))
    k = int(radius_px)
    pad = np.zeros((H + 2 * k, W + 2 * k), np.uint8)
    pad[k:-k or None, k:-k or None] = label_image
    flat = pad.reshape(-1)
    dr, dc = np.mgrid[-k:k + 1, -k:k + 1]
    offs = (dr * (W + 2 * k) + dc).ravel()
    idx = (rows + k) * (W + 2 * k) + (cols + k)
    same = (flat[idx[:, None] + offs[None, :]] == flat[idx][:, None]).astype(np.float64)
    cnt = np.maximum(same.sum(axis=1), 1.0)
    return np.stack([same @ dc.ravel().astype(np.float64), same @ dr.ravel().astype(np.float64)], axis=1) / cnt[:, None]
