"""Scene stitching: the vector maps of a drive's frames -> ONE map in global coordinates.

Each frame sees 90 m ahead, so a point of the road is seen by many frames, near and
far. Stitching lets the frames vote instead of laying their polylines on top of each
other:

1. a raster in global metres (``resolution`` m cells, default the model grid's but at
   most ``DEFAULT_RESOLUTION_M``) covers
   the union of the frames' BEV footprints (``grid`` moved by each ego pose);
2. per cell, ``observed`` counts the frames whose footprint holds it, and per class the
   frames that drew an element of that class through it (lines ``width_m`` wide; a
   frame votes at most once per cell and class);
3. a cell holds a class if at least ``min_share`` of the frames that saw it drew that
   class there, and at least ``min_votes`` frames did (one frame's false positive does
   not make the map); classes are decided separately, since a ped crossing's edge runs
   over the divider and ends on the boundary;
4. each class's raster goes through the frame vectoriser (``vectorize``: closing,
   thinning, tracing, gap linking, smoothing) as one instance, so pieces of a line seen
   by different frames come out as one polyline.

Elements come back in global metres with ``confidence`` = the mean vote share along
the line. Deterministic: no random state; votes are sums, so the frames' order does not
matter (``tokens`` and ``poses`` keep the order given, for the ego path).
"""
from __future__ import annotations

from dataclasses import dataclass, field

import cv2
import numpy as np

from superfusion.runtime.errors import InputError
from superfusion.runtime.geometry import ego_xy_to_global
from superfusion.runtime.grid import BEVGrid
from superfusion.runtime.types import CLASSES, LINE_CLASSES, MapElement, MapPrediction

from .formats import coordinate_writer
from .vectorize import DEFAULTS as VECTORIZE_DEFAULTS
from .vectorize import vectorize

_SHIFT = 4  # cv2 fixed-point bits (sub-pixel polylines)
#: Default cell size of the merged raster when the model's grid is coarser: at 0.5 m a
#: 0.75 m line is 2 cells wide and thinning breaks diagonal lines into hooked pieces (on
#: the noisy-drive test, ped crossings F1 90 % at 0.5 m, 99-100 % at 0.3-0.15 m).
DEFAULT_RESOLUTION_M = 0.25


@dataclass
class StitchedMap:
    """One scene's merged map. ``elements`` are in global metres; the rasters are on
    ``grid``, whose metres are global metres minus ``origin``."""

    elements: list[MapElement]
    origin: np.ndarray  # (2,) global x, y of the raster's (xmin, ymin) corner
    grid: BEVGrid
    observed: np.ndarray  # (H, W) uint16: frames whose footprint holds the cell
    votes: np.ndarray  # (3, H, W) uint16: frames that drew class 1..3 through the cell
    tokens: list[str] = field(default_factory=list)
    poses: list[np.ndarray] = field(default_factory=list)

    def to_geojson(self, name: str = "", location: str | None = None, crs: str = "wgs84") -> dict:
        """The merged map plus the ego trajectory as a GeoJSON FeatureCollection: one
        LineString per map element, one LineString ``ego_path`` through the frames' ego
        positions (``sample_tokens`` in frame order), one Point per frame. WGS84 longitude /
        latitude when ``location`` is known and ``crs`` is "wgs84", else global metres (each
        feature's ``crs`` property says which)."""
        pts, tag = coordinate_writer(location, crs)
        feats = [{
            "type": "Feature",
            "geometry": {"type": "LineString", "coordinates": pts(e.points)},
            "properties": {"class": e.class_name, "class_id": e.cls, "confidence": round(float(e.confidence), 4),
                           "frame": "global", "scene": name, **tag},
        } for e in self.elements]
        xy = np.array([np.asarray(T, float)[:2, 3] for T in self.poses]).reshape(-1, 2)
        if len(xy) >= 2:
            feats.append({"type": "Feature",
                          "geometry": {"type": "LineString", "coordinates": pts(xy)},
                          "properties": {"kind": "ego_path", "scene": name, "sample_tokens": list(self.tokens), **tag}})
        for tok, T in zip(self.tokens, self.poses):
            T = np.asarray(T, float)
            feats.append({"type": "Feature",
                          "geometry": {"type": "Point", "coordinates": pts(T[:2, 3])[0]},
                          "properties": {"kind": "ego_pose", "scene": name, "sample_token": tok,
                                         "yaw_deg": round(float(np.degrees(np.arctan2(T[1, 0], T[0, 0]))), 3), **tag}})
        return {"type": "FeatureCollection", "features": feats}


def footprint(ego_pose, grid: BEVGrid) -> np.ndarray:
    """The frame's BEV patch as a (4, 2) polygon in global metres."""
    corners = np.array([[grid.xmin, grid.ymin], [grid.xmax, grid.ymin], [grid.xmax, grid.ymax], [grid.xmin, grid.ymax]])
    return ego_xy_to_global(ego_pose, corners)


def _fixed(g: BEVGrid, xy: np.ndarray) -> np.ndarray:
    return np.round(g.ego_to_pixel(xy) * (1 << _SHIFT)).astype(np.int32)


def stitch(preds: list[MapPrediction], grid: BEVGrid, resolution: float | None = None, width_m: float = 0.75,
           min_share: float = 0.3, min_votes: int = 2, max_cells: int = 30_000_000,
           **vectorize_params) -> StitchedMap:
    """Merge the frames ``preds`` (ego-frame elements, each with its ``ego_pose``) seen on
    ``grid`` into one map in global metres. ``vectorize_params`` override the frame
    vectoriser's defaults for the merged raster."""
    if not preds:
        raise InputError("preds", "at least one frame", "none")
    for p in preds:
        T = None if p.ego_pose is None else np.asarray(p.ego_pose, float)
        if T is None or T.shape != (4, 4) or not np.isfinite(T).all():
            raise InputError("ego_pose", f"a finite 4x4 ego -> global pose for every frame (frame {p.token!r})",
                             "None" if T is None else f"shape {T.shape}")
    res = float(resolution if resolution is not None else min(grid.resolution, DEFAULT_RESOLUTION_M))
    if not res > 0:
        raise InputError("resolution", "a cell size > 0 m", str(resolution))
    if not 0 < min_share <= 1:
        raise InputError("min_share", "a share in (0, 1]", str(min_share))
    if min_votes < 1:
        raise InputError("min_votes", "an integer >= 1", str(min_votes))
    unknown = set(vectorize_params) - set(VECTORIZE_DEFAULTS)
    if unknown:
        raise InputError("vectorize params", f"names among {sorted(VECTORIZE_DEFAULTS)}", ", ".join(sorted(unknown)))
    polys = [footprint(p.ego_pose, grid) for p in preds]
    allxy = np.concatenate(polys)
    origin = np.floor(allxy.min(axis=0) / res) * res - 2 * res
    top = np.ceil(allxy.max(axis=0) / res) * res + 2 * res
    g = BEVGrid(resolution=res, xmin=0.0, xmax=float(top[0] - origin[0]), ymin=0.0, ymax=float(top[1] - origin[1]))
    H, W = g.shape
    if H * W > max_cells:
        raise InputError("resolution", f"a cell size giving at most {max_cells} cells for this scene",
                         f"{res} m -> {H} x {W} cells over {g.xmax:.0f} x {g.ymax:.0f} m")
    observed = np.zeros((H, W), np.uint16)
    votes = np.zeros((3, H, W), np.uint16)
    thick = max(1, int(round(width_m / res)))
    for p, poly in zip(preds, polys):
        uv = g.ego_to_pixel(poly - origin)
        c0, r0 = np.maximum(np.floor(uv.min(axis=0)).astype(int) - thick - 1, 0)
        c1, r1 = np.minimum(np.ceil(uv.max(axis=0)).astype(int) + thick + 2, [W, H])
        sub = BEVGrid(res, xmin=c0 * res, xmax=c1 * res, ymin=r0 * res, ymax=r1 * res)
        tmp = np.zeros((r1 - r0, c1 - c0), np.uint8)
        cv2.fillConvexPoly(tmp, _fixed(sub, poly - origin), 1, cv2.LINE_8, _SHIFT)
        observed[r0:r1, c0:c1] += tmp
        T = np.asarray(p.ego_pose, float)
        for c in LINE_CLASSES:
            lines = [_fixed(sub, ego_xy_to_global(T, e.points) - origin) for e in p.elements
                     if e.cls == c and len(e.points) >= 2]
            if not lines:
                continue
            tmp[:] = 0
            cv2.polylines(tmp, lines, False, 1, thick, cv2.LINE_8, _SHIFT)
            votes[c - 1, r0:r1, c0:c1] += tmp
    share = votes / np.maximum(observed, 1)[None].astype(np.float32)
    share[votes < min_votes] = 0.0
    # one class at a time: a cell may hold two classes (a ped crossing's edge runs over
    # the divider and ends on the boundaries), which one argmax over classes would cut
    logits = np.zeros((len(CLASSES), H, W), np.float32)
    logits[0] = min_share - 1e-6  # background unless the class reaches min_share
    embedding = np.zeros((1, H, W), np.float32)  # one instance per class: linking decides
    found: list[MapElement] = []
    for c in LINE_CLASSES:
        logits[c] = share[c - 1]
        found += vectorize(logits, embedding, None, g, **vectorize_params).elements
        logits[c] = 0.0
    elements = []
    for e in found:
        row, col = g.cell_index(e.points)
        ok = row >= 0
        conf = float(share[e.cls - 1, row[ok], col[ok]].mean()) if ok.any() else 0.0
        elements.append(MapElement(e.cls, e.points + origin, conf, len(elements) + 1))
    return StitchedMap(elements, origin, g, observed, votes, [p.token for p in preds],
                       [np.asarray(p.ego_pose, float) for p in preds])
