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
   by different frames come out as one polyline. The raster is kept as tiles of a fixed
   global lattice and traced tile by tile on windows that overlap their neighbours, the
   pieces joined across the seams (``drive_map.DriveMap``, which the online drive API
   uses too: the same frames give the same map, frame by frame or all at once).

Elements come back in global metres with ``confidence`` = the mean vote share along
the line. Deterministic: no random state; votes are sums, so the frames' order does not
matter (``tokens`` and ``poses`` keep the order given, for the ego path).
"""
from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from superfusion.runtime.errors import InputError
from superfusion.runtime.grid import BEVGrid
from superfusion.runtime.types import MapElement, MapPrediction

# (footprint and DEFAULT_RESOLUTION_M are re-exported: this module has always had them)
from .drive_map import DEFAULT_RESOLUTION_M, DriveMap, check_pose, footprint  # noqa: F401
from .formats import coordinate_writer, yaw_deg

#: (on the noisy-drive test, ped crossings F1 90 % at 0.5 m, 99-100 % at 0.3-0.15 m:
#: why the merged raster defaults to DEFAULT_RESOLUTION_M when the model's grid is coarser)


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
                                         "yaw_deg": yaw_deg(T), **tag}})
        return {"type": "FeatureCollection", "features": feats}


def stitch(preds: list[MapPrediction], grid: BEVGrid, resolution: float | None = None, width_m: float = 0.75,
           min_share: float = 0.3, min_votes: int = 2, max_cells: int = 30_000_000,
           **vectorize_params) -> StitchedMap:
    """Merge the frames ``preds`` (ego-frame elements, each with its ``ego_pose``) seen on
    ``grid`` into one map in global metres. ``vectorize_params`` override the frame
    vectoriser's defaults for the merged raster.

    The work is ``drive_map.DriveMap``'s, the same code the online drive API adds its
    frames with: the votes on a tiled raster, each tile traced on its window and the
    pieces joined across the seams; here every frame is added first and each tile traced
    once."""
    if not preds:
        raise InputError("preds", "at least one frame", "none")
    for p in preds:
        check_pose(p)
    res = float(resolution if resolution is not None else min(grid.resolution, DEFAULT_RESOLUTION_M))
    if not res > 0:
        raise InputError("resolution", "a cell size > 0 m", str(resolution))
    allxy = np.concatenate([footprint(p.ego_pose, grid) for p in preds])
    H, W = (np.ceil(allxy.max(axis=0) / res) - np.floor(allxy.min(axis=0) / res) + 4).astype(np.int64)[::-1]
    if H * W > max_cells:
        raise InputError("resolution", f"a cell size giving at most {max_cells} cells for this scene",
                         f"{res} m -> {H} x {W} cells over {W * res:.0f} x {H * res:.0f} m")
    m = DriveMap(grid, resolution=res, width_m=width_m, min_share=min_share, min_votes=min_votes,
                 **vectorize_params)
    for p in preds:
        m.add(p)
    m.refresh()
    return stitched_map(m)


def stitched_map(m: DriveMap) -> StitchedMap:
    """A drive map as a ``StitchedMap``: its elements, and its rasters over the box of the
    frames' footprints plus 2 cells (frames in the order they were added)."""
    origin, g, observed, votes = m.raster(margin_cells=2)
    return StitchedMap(m.elements(), origin, g, observed, votes, [f.token for f in m.frames],
                       [f.pose for f in m.frames])
