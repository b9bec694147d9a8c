"""Small shape helpers shared by the world builder and the ground rasters (no simulator
imports, so that ``world`` and ``ground`` both sit above it)."""
from __future__ import annotations

import numpy as np
from shapely.geometry import MultiPolygon, Polygon


def as_polygons(geom) -> list[Polygon]:
    """The polygons of a (Multi)Polygon / GeometryCollection."""
    if geom.is_empty:
        return []
    if isinstance(geom, Polygon):
        return [geom]
    if isinstance(geom, MultiPolygon):
        return list(geom.geoms)
    return [g for g in getattr(geom, "geoms", []) if isinstance(g, Polygon)]


def building_corners(b: np.ndarray) -> np.ndarray:
    """Footprint corners (B, 4, 2) of boxes [cx, cy, yaw, length, width, ...]."""
    c, s = np.cos(b[:, 2]), np.sin(b[:, 2])
    hl, hw = b[:, 3] / 2, b[:, 4] / 2
    lx = np.stack([hl, -hl, -hl, hl], 1)
    ly = np.stack([hw, hw, -hw, -hw], 1)
    x = b[:, 0:1] + lx * c[:, None] - ly * s[:, None]
    y = b[:, 1:2] + lx * s[:, None] + ly * c[:, None]
    return np.stack([x, y], -1)
