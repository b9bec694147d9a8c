"""Small synthetic map layouts and "perfect" head outputs, for tests and benchmarks.

Layouts are lists of ``MapElement`` in ego metres on the default 90 m x 30 m patch: a
straight road, a left curve, a T intersection with a road branching left, and an L-shaped corner. Road
boundaries are the exterior rings of the union of the road strips, clipped to the
patch; dividers are the centre lines; a ped crossing is the two long edges of a stripe.
"""
from __future__ import annotations

from collections.abc import Sequence

import numpy as np
from shapely.geometry import LineString, MultiLineString, box
from shapely.ops import linemerge, unary_union

from superfusion.datasets.rasterize import direction_two_hot, rasterize
from superfusion.runtime.grid import X_RANGE, Y_RANGE, BEVGrid
from superfusion.runtime.polyline import length, resample
from superfusion.runtime.types import EMBEDDING_DIM, MapElement

_PATCH = box(X_RANGE[0], Y_RANGE[0], X_RANGE[1], Y_RANGE[1])
# HDMapNet clips to the patch shrunk by 0.2 m
_INNER = box(X_RANGE[0] + 0.2, Y_RANGE[0] + 0.2, X_RANGE[1] - 0.2, Y_RANGE[1] - 0.2)


def _lines(geom) -> list[np.ndarray]:
    if geom.is_empty:
        return []
    if isinstance(geom, LineString):
        return [np.asarray(geom.coords)[:, :2]]
    if isinstance(geom, MultiLineString):
        return [np.asarray(g.coords)[:, :2] for g in geom.geoms]
    return [p for g in getattr(geom, "geoms", []) for p in _lines(g)]


def _resample(line: np.ndarray, step: float = 1.0) -> np.ndarray:
    return resample(line, max(2, int(np.ceil(length(line) / step)) + 1))


def road_map(centrelines: list[np.ndarray], half_width: float = 5.0, dividers: bool = True,
             crossings: Sequence[tuple[float, float, float]] = ()) -> list[MapElement]:
    """Elements of roads along ``centrelines`` (each (K, 2) metres, may extend past the
    patch). ``crossings``: (x, y_min, y_max) stripes 3 m deep across the road."""
    roads = unary_union([LineString(c).buffer(half_width, cap_style="flat", join_style="round") for c in centrelines])
    polys = getattr(roads, "geoms", [roads])
    out: list[MapElement] = []
    for poly in polys:
        for ring in [poly.exterior, *poly.interiors]:
            clipped = LineString(ring.coords).intersection(_INNER)
            if isinstance(clipped, MultiLineString):
                clipped = linemerge(clipped)  # rejoin the two pieces meeting at the ring's start
            for ln in _lines(clipped):
                out.append(MapElement(3, _resample(ln)))
    if dividers:
        for c in centrelines:
            for ln in _lines(LineString(c).intersection(_INNER)):
                out.append(MapElement(1, _resample(ln)))
    for x, y0, y1 in crossings:
        for xe in (x, x + 3.0):
            out.append(MapElement(2, _resample(np.array([[xe, y0], [xe, y1]]))))
    return out


def straight_road() -> list[MapElement]:
    """A straight road along x, 10 m wide, centre divider, a ped crossing at 40 m."""
    return road_map([np.array([[-5.0, 0.0], [95.0, 0.0]])], crossings=[(40.0, -4.5, 4.5)])


def curve_road(radius: float = 90.0) -> list[MapElement]:
    """A road straight for 20 m, then turning left with ``radius`` metres."""
    t = np.linspace(0, np.pi / 2, 60)
    arc = np.stack([20 + radius * np.sin(t), radius - radius * np.cos(t)], axis=1)
    c = np.vstack([[[-5.0, 0.0]], arc])
    return road_map([c])


def intersection() -> list[MapElement]:
    """A straight road along x and a road branching left at x = 50 m (T junction)."""
    main = np.array([[-5.0, 0.0], [95.0, 0.0]])
    side = np.array([[50.0, 0.0], [50.0, 20.0]])
    return road_map([main, side], dividers=True)


def corner() -> list[MapElement]:
    """A road along x that turns 90 degrees left at x = 60 m (an L-shaped corner)."""
    return road_map([np.array([[-5.0, 0.0], [60.0, 0.0], [60.0, 20.0]])])


LAYOUTS = {"straight": straight_road, "curve": curve_road, "intersection": intersection, "corner": corner}


def perfect_outputs(elements: list[MapElement], grid: BEVGrid, seed: int = 0):
    """"Perfect" head outputs of ``elements``: semantic logits (4, H, W) one-hot times 10,
    embeddings (16, H, W) constant per instance (random unit vectors times 5, so
    instances are far apart for DBSCAN's eps 1.5), direction logits (37, H, W) the log
    of the two-hot target (background channel 1 off the lines)."""
    gt = rasterize(elements, grid)
    sem = gt.one_hot() * 10.0
    rng = np.random.default_rng(seed)
    n = int(gt.instance.max()) + 1
    centres = rng.normal(size=(n, EMBEDDING_DIM))
    centres /= np.linalg.norm(centres, axis=1, keepdims=True)
    centres *= 5.0
    centres[0] = 0.0
    emb = centres[gt.instance].transpose(2, 0, 1).astype(np.float32)
    direction = np.log(direction_two_hot(gt.direction) + 1e-4).astype(np.float32)
    return sem.astype(np.float32), emb, direction


def busy_road() -> list[MapElement]:
    """A "typical" frame: a 4-lane road (14 m wide, three dividers), a ped crossing at
    32 m and a road branching left at 60 m."""
    main = np.array([[-5.0, 0.0], [95.0, 0.0]])
    side = np.array([[60.0, 0.0], [60.0, 20.0]])
    els = road_map([main, side], half_width=7.0, dividers=False, crossings=[(32.0, -6.5, 6.5)])
    for y in (-3.5, 0.0, 3.5):
        for a, b in ((0.2, 52.0), (68.0, 89.8)):
            els.append(MapElement(1, _resample(np.array([[a, y], [b, y]]))))
    return els


LAYOUTS["busy"] = busy_road


def noisy_outputs(elements: list[MapElement], grid: BEVGrid, seed: int = 0, noise: float = 1.0):
    """Head outputs that look like a trained network's: ``perfect_outputs`` with logits
    scaled to 3 and blurred Gaussian noise of std ``noise`` added (speckle and ragged
    edges), embeddings with N(0, 0.2) noise, direction logits with N(0, 0.5) noise."""
    import cv2

    sem, emb, direction = perfect_outputs(elements, grid, seed)
    rng = np.random.default_rng(seed + 1)
    sem = sem * 0.3
    for c in range(sem.shape[0]):
        n = rng.normal(0.0, noise * 2.0, sem.shape[1:]).astype(np.float32)
        sem[c] += cv2.GaussianBlur(n, (0, 0), 1.0)
    emb = emb + rng.normal(0.0, 0.2, emb.shape).astype(np.float32)
    direction = direction + rng.normal(0.0, 0.5, direction.shape).astype(np.float32)
    return sem, emb, direction
