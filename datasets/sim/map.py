"""nuScenes map expansion (``maps/expansion/<location>.json``, version 1.3) and basemap PNG
for simulated worlds.

Coordinates are the location's global map frame in metres (scene-local + ``World.origin``).
Every layer the devkit's ``NuScenesMap`` loads is written; the geometric layers (node,
line, polygon) carry the shapes and the others refer to them by token.
"""
from __future__ import annotations

import hashlib
import json
from pathlib import Path

import cv2
import numpy as np
import shapely
import shapely.errors
from shapely.affinity import translate
from shapely.geometry import Polygon

from .shapes import as_polygons
from .world import World

MAP_VERSION = "1.3"
BASEMAP_RES = 0.1  # metres per pixel of the basemap PNG (the devkit's default)
_MAX_BASEMAP_PX = 250_000_000


def make_token(*parts) -> str:
    """Deterministic 32-hex token of its parts."""
    return hashlib.md5("/".join(str(p) for p in parts).encode()).hexdigest()


class MapBuilder:
    """Accumulates the map expansion of one location over the scenes placed in it."""

    LIST_LAYERS = ("polygon", "line", "node", "drivable_area", "road_segment", "road_block", "lane",
                   "ped_crossing", "walkway", "stop_line", "carpark_area", "road_divider", "lane_divider",
                   "traffic_light", "lane_connector")

    def __init__(self, location: str):
        self.location = location
        self.layers: dict[str, list] = {k: [] for k in self.LIST_LAYERS}
        self.arcline_path_3: dict[str, list] = {}
        self.connectivity: dict[str, dict] = {}
        self._n = 0
        self.canvas = [0.0, 0.0]
        self.drivable_polys: list[np.ndarray] = []  # exterior rings + holes for the basemap

    def _tok(self, kind: str) -> str:
        self._n += 1
        return make_token(self.location, kind, self._n)

    def node(self, x: float, y: float) -> str:
        t = self._tok("node")
        self.layers["node"].append({"token": t, "x": round(float(x), 3), "y": round(float(y), 3)})
        return t

    def line(self, pts: np.ndarray) -> str:
        t = self._tok("line")
        self.layers["line"].append({"token": t, "node_tokens": [self.node(x, y) for x, y in pts]})
        return t

    def polygon(self, poly: Polygon, off: np.ndarray) -> str:
        # simplify, then snap to the 1 mm grid the nodes are written with (keeps it valid)
        g = translate(poly, *off)
        poly = g.simplify(0.05)  # pyright: ignore[reportAssignmentType] - simplify of a Polygon is a Polygon
        for attempt in (poly, g.buffer(0), g.buffer(0.001).buffer(-0.001)):
            try:
                poly = shapely.set_precision(attempt, 0.001)
            except shapely.errors.GEOSException:
                continue
            if poly.is_valid:
                break
        if not isinstance(poly, Polygon) or poly.is_empty:  # snapping may split slivers off: keep the largest piece
            pieces = [p for p in as_polygons(poly) if not p.is_empty]
            if not pieces:  # a sliver that snapping erased: keep it, thickened to 1 cm
                pieces = [p for p in as_polygons(g.buffer(0.01)) if not p.is_empty]
            poly = max(pieces, key=lambda p: p.area)
        ext = np.asarray(poly.exterior.coords)[:-1]
        holes = [np.asarray(r.coords)[:-1] for r in poly.interiors]
        t = self._tok("polygon")
        self.layers["polygon"].append({
            "token": t,
            "exterior_node_tokens": [self.node(x, y) for x, y in ext],
            "holes": [{"node_tokens": [self.node(x, y) for x, y in h]} for h in holes],
        })
        return t

    def add_world(self, world: World) -> None:
        """Write every map element of ``world`` (placed at ``world.origin``)."""
        off = np.asarray(world.origin, dtype=np.float64)
        L = self.layers
        # drivable area and road segments
        da = self._tok("drivable_area")
        dpolys = as_polygons(world.drivable)
        L["drivable_area"].append({"token": da, "polygon_tokens": [self.polygon(p, off) for p in dpolys]})
        for p in dpolys:
            self.drivable_polys.append((np.asarray(p.exterior.coords) + off,  # pyright: ignore[reportArgumentType] - list of (ring, holes) pairs
                                        [np.asarray(r.coords) + off for r in p.interiors]))
        segs = []
        for poly, inter in world.road_segments:
            tok = self._tok("road_segment")
            L["road_segment"].append({"token": tok, "polygon_token": self.polygon(poly, off),
                                      "is_intersection": bool(inter), "drivable_area_token": da})
            segs.append((poly, tok, inter))
            if not inter:
                ext = np.asarray(poly.exterior.coords) + off
                L["road_block"].append({"token": self._tok("road_block"), "polygon_token": self.polygon(poly, off),
                                        "from_edge_line_token": self.line(ext[:2]),
                                        "to_edge_line_token": self.line(ext[2:4]), "road_segment_token": tok})

        def seg_of(geom) -> str:
            c = geom.representative_point()
            for poly, tok, _ in segs:
                if poly.buffer(0.5).contains(c):
                    return tok
            return ""

        # lanes with divider segments, arcline paths and connectivity
        by_key: dict = {}
        for ln in world.lanes:
            road = world.roads[ln["road"]]
            c = ln["center"]
            tok = self._tok("lane")
            d = np.diff(c, axis=0)
            h = np.arctan2(d[:, 1], d[:, 0])
            h = np.append(h, h[-1])
            nrm = np.stack([-np.sin(h), np.cos(h)], 1)
            idx = np.unique(np.append(np.arange(0, len(c), 10), len(c) - 1))
            half = road.lane_w / 2
            lane = ln["lane"]
            n_same = road.n_fwd if lane >= 0 else road.n_bwd
            k = lane if lane >= 0 else -lane - 1  # 0 = next to the centre
            left_type = ("NIL" if road.divider == "median" else
                         "DOUBLE_SOLID_YELLOW" if road.divider == "double_yellow" else "SINGLE_SOLID_YELLOW")
            left_type = left_type if k == 0 else "DOUBLE_DASHED_WHITE"
            right_type = "NIL" if k == n_same - 1 else "DOUBLE_DASHED_WHITE"
            lp = c[idx] + half * nrm[idx] + off
            rp = c[idx] - half * nrm[idx] + off
            L["lane"].append({
                "token": tok, "polygon_token": self.polygon(ln["polygon"], off), "lane_type": "CAR",
                "from_edge_line_token": self.line(np.array([lp[0], rp[0]])),
                "to_edge_line_token": self.line(np.array([lp[-1], rp[-1]])),
                "left_lane_divider_segments": [{"node_token": self.node(*p), "segment_type": left_type} for p in lp],
                "right_lane_divider_segments": [{"node_token": self.node(*p), "segment_type": right_type} for p in rp],
            })
            self.arcline_path_3[tok] = arcline_paths(c + off)
            s_start = float(np.argmin(np.linalg.norm(road.center - c[0], axis=1)))
            by_key.setdefault((ln["road"], lane), []).append((s_start if lane >= 0 else -s_start, tok))
            self.connectivity[tok] = {"incoming": [], "outgoing": []}
        for pieces in by_key.values():
            pieces.sort()
            for (_, a), (_, b) in zip(pieces[:-1], pieces[1:]):
                self.connectivity[a]["outgoing"].append(b)
                self.connectivity[b]["incoming"].append(a)

        for ls in world.road_dividers:
            L["road_divider"].append({"token": self._tok("road_divider"),
                                      "line_token": self.line(np.asarray(ls.simplify(0.05).coords) + off),
                                      "road_segment_token": seg_of(ls)})
        for ls in world.lane_dividers:
            lt = self.line(np.asarray(ls.simplify(0.05).coords) + off)
            nodes = self.layers["line"][-1]["node_tokens"]
            L["lane_divider"].append({"token": self._tok("lane_divider"), "line_token": lt,
                                      "lane_divider_segments": [{"node_token": n, "segment_type": "DOUBLE_DASHED_WHITE"}
                                                                for n in nodes]})
        ped_toks = []
        for pc in world.ped_crossings:
            t = self._tok("ped_crossing")
            L["ped_crossing"].append({"token": t, "polygon_token": self.polygon(pc, off), "road_segment_token": seg_of(pc)})
            ped_toks.append(t)
        for w in as_polygons(world.sidewalks):
            L["walkway"].append({"token": self._tok("walkway"), "polygon_token": self.polygon(w, off)})
        for sl in world.stop_lines:
            L["stop_line"].append({"token": self._tok("stop_line"), "polygon_token": self.polygon(sl, off),
                                   "stop_line_type": "STOP_SIGN", "ped_crossing_tokens": [],
                                   "traffic_light_tokens": [], "road_block_token": ""})

    def to_json(self) -> dict:
        out = {"version": MAP_VERSION, "canvas_edge": [float(self.canvas[0]), float(self.canvas[1])]}
        out.update(self.layers)
        out["arcline_path_3"] = self.arcline_path_3
        out["connectivity"] = self.connectivity
        return out

    def write(self, dataroot: Path, png_name: str) -> Path:
        """Write ``maps/expansion/<location>.json`` and the basemap ``maps/<png_name>``."""
        exp = dataroot / "maps" / "expansion"
        exp.mkdir(parents=True, exist_ok=True)
        path = exp / f"{self.location}.json"
        path.write_text(json.dumps(self.to_json(), separators=(",", ":")))
        write_basemap(dataroot / "maps" / png_name, self.canvas, self.drivable_polys)
        return path


def write_basemap(path: Path, canvas, polys, res: float = BASEMAP_RES) -> float:
    """Drivable area (255) on black, ``res`` m/px, y up (row 0 at the canvas top edge), as the
    devkit's ``MapMask`` reads it. Falls back to a coarser resolution for huge canvases;
    returns the resolution used."""
    while (canvas[0] / res) * (canvas[1] / res) > _MAX_BASEMAP_PX:
        res *= 2
    W, H = int(np.ceil(canvas[0] / res)), int(np.ceil(canvas[1] / res))
    img = np.zeros((H, W), np.uint8)

    def px(p):
        return np.round(np.column_stack([p[:, 0] / res, H - p[:, 1] / res]) * 8).astype(np.int32)

    for ext, holes in polys:
        cv2.fillPoly(img, [px(ext)], 255, cv2.LINE_8, 3)
        if holes:
            cv2.fillPoly(img, [px(h) for h in holes], 0, cv2.LINE_8, 3)
    path.parent.mkdir(parents=True, exist_ok=True)
    cv2.imwrite(str(path), img, [cv2.IMWRITE_PNG_COMPRESSION, 1])
    return res


def arcline_paths(center: np.ndarray, piece: float = 10.0) -> list[dict]:
    """Arcline paths (devkit ``arcline_path_3`` entries) approximating a centreline (K, 2)
    sampled every 0.5 m: one constant-curvature piece per ``piece`` metres."""
    d = np.diff(center, axis=0)
    h = np.unwrap(np.arctan2(d[:, 1], d[:, 0]))
    seg = np.linalg.norm(d, axis=1)
    s = np.concatenate([[0.0], np.cumsum(seg)])
    out = []
    edges = np.unique(np.append(np.arange(0.0, s[-1], piece), s[-1]))
    for a, b in zip(edges[:-1], edges[1:]):
        i0 = int(np.searchsorted(s, a))
        i1 = int(min(np.searchsorted(s, b), len(center) - 1))
        if i1 <= i0:
            continue
        h0 = h[min(i0, len(h) - 1)]
        h1 = h[min(i1 - 1, len(h) - 1)]
        length = float(s[i1] - s[i0])
        dh = float(h1 - h0)
        if abs(dh) < 1e-4:
            shape, radius, seglen = "LSR", 999.0, [0.0, length, 0.0]
        else:
            shape = "LSL" if dh > 0 else "RSR"
            radius, seglen = abs(length / dh), [length, 0.0, 0.0]
        out.append({"start_pose": [float(center[i0, 0]), float(center[i0, 1]), float(h0)],
                    "end_pose": [float(center[i1, 0]), float(center[i1, 1]), float(h1)],
                    "shape": shape, "radius": float(radius), "segment_length": seglen})
    return out
