"""Top-down rasters of a simulated world's ground: material ids and paint coverage.

Shared by the camera (which warps these rasters through the ground-plane homography)
and the LiDAR (which looks up the material and height where a ray meets the ground).
A raster is defined by an affine map ``A`` (2, 3) from scene-local metres (x, y) to
pixel coordinates (u, v) (OpenCV convention: pixel (j, i) centred at (j, i)).
"""
from __future__ import annotations

import cv2
import numpy as np

from .shapes import as_polygons, building_corners
from .world import World

# material ids
GRASS, ASPHALT, SIDEWALK, MEDIAN, CURB, BUILDING = 0, 1, 2, 3, 4, 5
N_MATERIALS = 6
_SHIFT = 3
_SCALE = 1 << _SHIFT


def _px(A: np.ndarray, pts: np.ndarray) -> np.ndarray:
    """Fixed-point pixel coordinates (int32, ``_SHIFT`` fractional bits) of points (..., 2)."""
    uv = pts @ A[:, :2].T + A[:, 2]
    return np.round(uv * _SCALE).astype(np.int32)


def _rings(polys) -> tuple[list, list]:
    ext, holes = [], []
    for p in polys:
        ext.append(np.asarray(p.exterior.coords)[:-1])
        holes += [np.asarray(r.coords)[:-1] for r in p.interiors]
    return ext, holes


def _visible(polys, bbox) -> list:
    x0, y0, x1, y1 = bbox
    return [p for p in polys if not (p.bounds[0] > x1 or p.bounds[2] < x0 or p.bounds[1] > y1 or p.bounds[3] < y0)]


def raster_bbox(A: np.ndarray, shape: tuple[int, int]) -> tuple[float, float, float, float]:
    """Scene-local bounding box (xmin, ymin, xmax, ymax) covered by a raster."""
    H, W = shape
    A3 = np.vstack([A, [0, 0, 1]])
    inv = np.linalg.inv(A3)
    c = np.array([[0, 0, 1], [W, 0, 1], [0, H, 1], [W, H, 1]], float) @ inv.T
    return c[:, 0].min(), c[:, 1].min(), c[:, 0].max(), c[:, 1].max()


def draw_ground(world: World, A: np.ndarray, shape: tuple[int, int], buildings: bool = False,
                aa: bool = True) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Rasterise the ground of ``world`` with the world->pixel affine ``A`` (2, 3).

    Returns (material (H, W) uint8 ids, white paint (H, W) uint8 coverage 0-255, yellow
    paint (H, W) uint8 coverage). ``buildings`` also marks building footprints.
    """
    H, W = shape
    bbox = raster_bbox(A, shape)
    res = 1.0 / max(np.hypot(A[0, 0], A[0, 1]), np.hypot(A[1, 0], A[1, 1]), 1e-9)  # finest metres per pixel
    mat = np.full((H, W), GRASS, np.uint8)
    line = cv2.LINE_AA if aa else cv2.LINE_8

    def fill(polys, value, img=mat, lt=cv2.LINE_8):
        polys = _visible(polys, bbox)
        if not polys:
            return
        ext, holes = _rings(polys)
        cv2.fillPoly(img, [_px(A, e) for e in ext], value, lt, _SHIFT)
        return holes

    fill(_as_list(world.sidewalks), SIDEWALK)
    fill(list(world.lots), ASPHALT)  # open lots at road level (physics 12)
    holes = fill(_as_list(world.drivable), ASPHALT)
    if holes:
        cv2.fillPoly(mat, [_px(A, h) for h in holes], SIDEWALK, cv2.LINE_8, _SHIFT)
    fill(world.medians, MEDIAN)
    # curbs: a band along every drivable boundary ring
    polys = _visible(_as_list(world.drivable), bbox)
    ext, holes = _rings(polys)
    thick = max(int(round(0.22 / res)), 1)
    cv2.polylines(mat, [_px(A, r) for r in ext + holes], True, CURB, thick, cv2.LINE_8, _SHIFT)
    if buildings and len(world.buildings):
        cv2.fillPoly(mat, [_px(A, c) for c in building_corners(world.buildings)], BUILDING, cv2.LINE_8, _SHIFT)

    white = np.zeros((H, W), np.uint8)
    yellow = np.zeros((H, W), np.uint8)
    x0, y0, x1, y1 = bbox
    for quads, colour in world.paint:
        c = quads.mean(1)
        m = (c[:, 0] > x0 - 5) & (c[:, 0] < x1 + 5) & (c[:, 1] > y0 - 5) & (c[:, 1] < y1 + 5)
        if m.any():
            img = white if colour == 0 else yellow
            cv2.fillPoly(img, list(_px(A, quads[m])), 255, line, _SHIFT)
    return mat, white, yellow


def _as_list(geom) -> list:
    return as_polygons(geom)


class GroundMap:
    """A scene-wide top-down raster (``res`` m/px) for fast point look-ups by the LiDAR."""

    def __init__(self, world: World, res: float = 0.1, margin: float = 20.0):
        x0, y0, x1, y1 = world.bounds
        self.res = res
        self.x0, self.y1 = x0 - margin, y1 + margin
        W = int(np.ceil((x1 - x0 + 2 * margin) / res))
        H = int(np.ceil((y1 - y0 + 2 * margin) / res))
        # u = (x - x0) / res, v = (y1 - y) / res  (north up)
        self.A = np.array([[1 / res, 0, -self.x0 / res], [0, -1 / res, self.y1 / res]])
        self.material, self.white, self.yellow = draw_ground(world, self.A, (H, W), buildings=True, aa=False)
        self.shape = (H, W)

    def lookup(self, x: np.ndarray, y: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """(material ids, paint coverage 0-255 max of white/yellow) at scene-local points."""
        H, W = self.shape
        u = np.clip(((x - self.x0) / self.res).astype(np.int64), 0, W - 1)
        v = np.clip(((self.y1 - y) / self.res).astype(np.int64), 0, H - 1)
        return self.material[v, u], np.maximum(self.white[v, u], self.yellow[v, u])
