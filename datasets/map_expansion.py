"""nuScenes map expansion: loading and HDMapNet-convention vector extraction.

The map expansion JSON (``maps/expansion/<location>.json``) holds nodes (global metres),
lines (node lists) and polygons (exterior node list + holes), and layers that point at
them. ``MapExpansion.elements_in_patch`` turns the part of the map around an ego pose
into ``MapElement``s in EGO metres (x forward, y left), following HDMapNet's ground truth:

- divider: ``road_divider`` + ``lane_divider`` lines, clipped to the patch;
- ped_crossing: the two longest edges of each ``ped_crossing`` polygon (two elements),
  taken on the whole polygon (so a patch border never becomes a crossing edge), then clipped;
  nearly collinear vertices (within 5 cm) are merged first, so a side split in two is one edge;
- boundary: exterior and interior rings of the union of ``road_segment`` and ``lane``
  polygons (exteriors clockwise, interiors counter-clockwise in the ego frame), clipped
  to the patch shrunk by 0.2 m.

Every piece a clip leaves is its own element; lines are resampled every 1 m (end point
kept) and ordered along the map line.

``MapExpansion.elements_public`` builds instead the ground truth of the authors' released
evaluation (180 m patch centred on the ego, their sampling and order), which the
``superfusion-public`` AP protocol scores against (docs/metrics.md).
"""
from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import shapely
import shapely.affinity
from shapely.geometry import LinearRing, LineString, MultiLineString, MultiPolygon, Polygon, box
from shapely.ops import linemerge, unary_union

from superfusion.runtime.errors import DatasetError
from superfusion.runtime.grid import PATCH, X_RANGE, Y_RANGE
from superfusion.runtime.polyline import resample_every
from superfusion.runtime.types import CLASS_IDS, MapElement

#: Default ego patch (xmin, xmax, ymin, ymax) in metres: the BEV extent (``runtime.grid.PATCH``).
DEFAULT_PATCH = PATCH
#: HDMapNet shrinks the patch by this much before clipping boundaries (metres).
BOUNDARY_MARGIN_M = 0.2
#: Resampling step along every element (metres).
SAMPLE_STEP_M = 1.0
#: The authors' released evaluation: patch length (x) and width (y), centred on the ego
#: (metres): 180 x 30 m, twice the extent ahead by its width (as ``evaluation.public_ap``).
PUBLIC_PATCH_M = (2.0 * X_RANGE[1], Y_RANGE[1] - Y_RANGE[0])

_REQUIRED_KEYS = ("node", "line", "polygon")
_DIVIDER_LAYERS = ("road_divider", "lane_divider")
_AREA_LAYERS = ("road_segment", "lane")


def pose_2d(ego_pose: np.ndarray) -> tuple[float, float, float]:
    """(x, y, yaw radians) of a 4x4 ego -> global pose; pitch and roll are dropped, as the
    map is 2D (HDMapNet uses the yaw of the pose quaternion the same way)."""
    T = np.asarray(ego_pose, dtype=np.float64)
    if T.shape != (4, 4):
        raise DatasetError(f"ego_pose: expected a 4x4 matrix, got shape {T.shape}")
    yaw = float(np.arctan2(T[1, 0], T[0, 0]))
    return float(T[0, 3]), float(T[1, 3]), yaw


def resample_line(coords: np.ndarray, step: float = SAMPLE_STEP_M) -> np.ndarray:
    """Points every ``step`` metres along a polyline (K, 2), the last point always kept."""
    return resample_every(coords, step)


def _lines_of(geom) -> list[LineString]:
    """The non-empty LineStrings inside any shapely geometry (collections flattened)."""
    if geom is None or geom.is_empty:
        return []
    if isinstance(geom, LineString):
        return [geom]
    if isinstance(geom, MultiLineString) or hasattr(geom, "geoms"):
        out = []
        for g in geom.geoms:
            out += _lines_of(g)
        return out
    return []


def _polygons_of(geom) -> list[Polygon]:
    if geom is None or geom.is_empty:
        return []
    if isinstance(geom, Polygon):
        return [geom]
    if hasattr(geom, "geoms"):
        out = []
        for g in geom.geoms:
            out += _polygons_of(g)
        return out
    return []


def clip_ring(ring: LinearRing, patch: Polygon) -> list[LineString]:
    """Pieces of a closed ring inside ``patch``, each ordered along the ring.

    A clip can cut the ring at its start point into two pieces that really are one;
    ``linemerge`` joins such pieces again (without reversing the direction)."""
    inter = LineString(ring.coords).intersection(patch)
    pieces = _lines_of(inter)
    if len(pieces) > 1:
        pieces = _lines_of(linemerge(pieces, directed=True))
    return pieces


class MapExpansion:
    """One location's map expansion. ``path``: the ``<location>.json`` file."""

    def __init__(self, path: str | Path):
        self.path = Path(path)
        if not self.path.is_file():
            raise DatasetError(f"map expansion not found: {self.path} (expected maps/expansion/<location>.json)")
        try:
            with open(self.path) as f:
                self.data = json.load(f)
        except (OSError, json.JSONDecodeError) as e:
            raise DatasetError(f"map expansion {self.path} is not readable JSON: {e}") from None
        for key in _REQUIRED_KEYS:
            if key not in self.data:
                raise DatasetError(f"map expansion {self.path} has no '{key}' list")
        self.nodes = {n["token"]: (float(n["x"]), float(n["y"])) for n in self.data["node"]}
        self.lines = {r["token"]: r for r in self.data["line"]}
        self.polygons = {r["token"]: r for r in self.data["polygon"]}
        self._layers: dict[str, tuple[list, shapely.STRtree | None]] = {}

    # -- geometry of records ------------------------------------------------------
    def _xy(self, node_tokens, where: str) -> list[tuple[float, float]]:
        try:
            return [self.nodes[t] for t in node_tokens]
        except KeyError as e:
            raise DatasetError(f"map expansion {self.path}: {where} refers to unknown node {e.args[0]}") from None

    def line_geometry(self, line_token: str) -> LineString | None:
        """The global-frame LineString of a ``line`` record (None if under 2 nodes)."""
        rec = self.lines.get(line_token)
        if rec is None:
            raise DatasetError(f"map expansion {self.path}: unknown line token {line_token}")
        xy = self._xy(rec["node_tokens"], f"line {line_token}")
        return LineString(xy) if len(xy) >= 2 else None

    def polygon_geometry(self, polygon_token: str) -> Polygon | None:
        """The global-frame Polygon (with holes) of a ``polygon`` record (None if degenerate)."""
        rec = self.polygons.get(polygon_token)
        if rec is None:
            raise DatasetError(f"map expansion {self.path}: unknown polygon token {polygon_token}")
        ext = self._xy(rec["exterior_node_tokens"], f"polygon {polygon_token}")
        if len(ext) < 3:
            return None
        holes = [self._xy(h["node_tokens"], f"polygon {polygon_token} hole") for h in rec.get("holes", [])]
        poly = Polygon(ext, [h for h in holes if len(h) >= 3])
        if not poly.is_valid:
            poly = shapely.make_valid(poly)
            polys = _polygons_of(poly)
            if not polys:
                return None
            poly = polys[0] if len(polys) == 1 else unary_union(polys)
        return poly  # pyright: ignore[reportReturnType] - a union of valid polygon parts (shapely's stubs say BaseGeometry)

    def layer(self, name: str) -> tuple[list, shapely.STRtree | None]:
        """(global geometries, STRtree over them) of a layer, built once."""
        if name not in self._layers:
            records = self.data.get(name, [])
            geoms = []
            for r in records:
                g = self.line_geometry(r["line_token"]) if "line_token" in r else self.polygon_geometry(r["polygon_token"])
                if g is not None and not g.is_empty:
                    geoms.append(g)
            self._layers[name] = (geoms, shapely.STRtree(geoms) if geoms else None)
        return self._layers[name]

    def _query(self, name: str, area: Polygon) -> list:
        geoms, tree = self.layer(name)
        if tree is None:
            return []
        idx = tree.query(area, predicate="intersects")
        return [geoms[i] for i in np.sort(idx)]

    # -- extraction -----------------------------------------------------------------
    def elements_in_patch(self, ego_pose: np.ndarray, patch=DEFAULT_PATCH,
                          step: float = SAMPLE_STEP_M) -> list[MapElement]:
        """Vector elements around ``ego_pose`` (4x4 ego -> global) in EGO metres.

        ``patch`` = (xmin, xmax, ymin, ymax) in the ego frame. Returns dividers, then
        ped_crossing edges, then boundaries, each a polyline resampled every ``step`` m."""
        xmin, xmax, ymin, ymax = (float(v) for v in patch)
        if not (xmax > xmin and ymax > ymin):
            raise DatasetError(f"patch: expected (xmin, xmax, ymin, ymax) with xmax > xmin and ymax > ymin, got {patch}")
        ex, ey, yaw = pose_2d(ego_pose)
        c, s = np.cos(yaw), np.sin(yaw)
        # global -> ego (2D): p_ego = R^T (p - t)
        to_ego = [c, s, -s, c, -(c * ex + s * ey), -(-s * ex + c * ey)]
        to_global = [c, -s, s, c, ex, ey]
        local = box(xmin, ymin, xmax, ymax)
        area = shapely.affinity.affine_transform(local, to_global)
        shrunk = box(xmin + BOUNDARY_MARGIN_M, ymin + BOUNDARY_MARGIN_M, xmax - BOUNDARY_MARGIN_M, ymax - BOUNDARY_MARGIN_M)

        def ego(g):
            return shapely.affinity.affine_transform(g, to_ego)

        out: list[MapElement] = []

        def add(cls: int, pieces):
            for piece in pieces:
                if piece.length < 1e-3:
                    continue
                pts = resample_line(np.asarray(piece.coords)[:, :2], step)
                if len(pts) >= 2:
                    out.append(MapElement(cls, pts, 1.0, len(out) + 1))

        for name in _DIVIDER_LAYERS:
            for g in self._query(name, area):
                add(CLASS_IDS["divider"], _lines_of(ego(g).intersection(local)))

        for g in self._query("ped_crossing", area):
            for poly in _polygons_of(ego(g)):
                # merge nearly collinear vertices first, so that a long side drawn as two
                # segments still counts as one edge (no change for 4-corner crossings)
                poly = poly.simplify(0.05, preserve_topology=True)
                xy = np.asarray(poly.exterior.coords)[:, :2]  # pyright: ignore[reportAttributeAccessIssue] - simplify keeps a Polygon
                lengths = np.hypot(*np.diff(xy, axis=0).T)
                for k in sorted(np.argsort(lengths)[-2:]):
                    edge = LineString([xy[k], xy[k + 1]])
                    add(CLASS_IDS["ped_crossing"], _lines_of(edge.intersection(local)))

        areas = [ego(g) for name in _AREA_LAYERS for g in self._query(name, area)]
        if areas:
            union = unary_union([shapely.make_valid(a) for a in areas]).intersection(local.buffer(1.0))
            for poly in _polygons_of(union):
                ext = LinearRing(poly.exterior.coords)
                if ext.is_ccw:
                    ext = LinearRing(list(ext.coords)[::-1])
                add(CLASS_IDS["boundary"], clip_ring(ext, shrunk))
                for hole in poly.interiors:
                    ring = LinearRing(hole.coords)
                    if not ring.is_ccw:
                        ring = LinearRing(list(ring.coords)[::-1])
                    add(CLASS_IDS["boundary"], clip_ring(ring, shrunk))
        return out

    # -- the authors' released ground truth ---------------------------------------------
    def _raw_layer(self, name: str) -> tuple[list, shapely.STRtree | None]:
        """(record-ordered global geometries, None where the record has none, STRtree over
        the others) of a layer as the devkit builds them: a polygon from its exterior and
        holes as written (no repair; an invalid area polygon is None, as the devkit skips
        it; a crossing's edges are taken from it as it is)."""
        key = "raw:" + name
        if key not in self._layers:
            geoms: list = []
            for r in self.data.get(name, []):
                g = None
                if "line_token" in r:
                    xy = self._xy(self.lines[r["line_token"]]["node_tokens"], f"line {r['line_token']}") \
                        if r["line_token"] in self.lines else []
                    g = LineString(xy) if len(xy) >= 2 else None
                elif r.get("polygon_token") in self.polygons:
                    rec = self.polygons[r["polygon_token"]]
                    ext = self._xy(rec["exterior_node_tokens"], f"polygon {r['polygon_token']}")
                    holes = [self._xy(h["node_tokens"], f"polygon {r['polygon_token']} hole") for h in rec.get("holes", [])]
                    if len(ext) >= 3 and all(len(h) >= 3 for h in holes):
                        g = Polygon(ext, holes)
                        g = g if g.is_valid or name == "ped_crossing" else None
                geoms.append(g)
            valid = [g for g in geoms if g is not None]
            self._layers[key] = (geoms, shapely.STRtree(valid) if valid else None)
        return self._layers[key]

    def _raw_query(self, name: str, area: Polygon) -> list:
        geoms, tree = self._raw_layer(name)
        if tree is None:
            return []
        hit = set(tree.query(area, predicate="intersects").tolist())
        valid = [g for g in geoms if g is not None]
        return [valid[i] for i in sorted(hit)]

    def elements_public(self, translation, rotation) -> list[MapElement]:
        """Ground truth as the authors' released evaluation builds it (haomo-ai/SuperFusion,
        HDMapNet's ``VectorizedLocalMap`` with the devkit's patch queries), in EGO metres.

        ``translation``: the ego pose's (x, y[, z]); ``rotation``: its quaternion
        [w, x, y, z]. The patch is 180 x 30 m CENTRED on the ego (x in [-90, 90]), rotated
        by the quaternion's yaw; every element comes whole from that patch, so a boundary
        ring that closes behind the car is one element. Per record, in the map's record
        order: road_divider then lane_divider lines; per ped_crossing polygon its second-
        longest then longest edge (squared lengths ranked by ``np.argsort``); boundaries:
        the union of the road_segment and lane polygons (invalid polygons skipped), all
        exteriors (clockwise) then all interiors (counter-clockwise), each clipped to the
        patch shrunk by 0.2 m, pieces merged by an undirected ``linemerge``. Every line is
        sampled at ``np.arange(0, length, 1)`` m (its end point dropped); elements of under
        2 points are left out. ``docs/metrics.md`` (public protocol) says which of these
        rules are defects."""
        px, py = float(translation[0]), float(translation[1])
        angle = quaternion_yaw_deg(rotation)
        half_w, half_h = PUBLIC_PATCH_M[0] / 2.0, PUBLIC_PATCH_M[1] / 2.0
        patch = shapely.affinity.rotate(box(px - half_w, py - half_h, px + half_w, py + half_h), angle,
                                        origin=(px, py), use_radians=False)

        def local(g):
            g = shapely.affinity.rotate(g, -angle, origin=(px, py), use_radians=False)
            return shapely.affinity.affine_transform(g, [1.0, 0.0, 0.0, 1.0, -px, -py])

        out: list[MapElement] = []

        def add(cls: int, geom) -> None:
            if geom is None or geom.is_empty:
                return
            for line in (list(shapely.get_parts(geom)) if geom.geom_type == "MultiLineString" else [geom]):
                if line.geom_type != "LineString":
                    continue  # a point where a line touches the patch (their code stops there)
                d = np.arange(0, line.length, 1.0)
                pts = shapely.get_coordinates(shapely.line_interpolate_point(line, d))[:, :2] if len(d) else np.zeros((0, 2))
                if len(pts) >= 2:
                    out.append(MapElement(cls, pts, 1.0, len(out) + 1))

        for name in _DIVIDER_LAYERS:
            for g in self._raw_query(name, patch):
                new = g.intersection(patch)
                if not new.is_empty:
                    add(CLASS_IDS["divider"], local(new))
        for poly in self._raw_query("ped_crossing", patch):
            xy = np.array(poly.exterior.xy)
            dist = np.square(xy[:, 1:] - xy[:, :-1]).sum(0)
            for k in np.argsort(dist)[-2:]:
                edge = LineString(list(zip(xy[0, k:k + 2], xy[1, k:k + 2]))).intersection(patch)
                if not edge.is_empty:
                    add(CLASS_IDS["ped_crossing"], local(edge))
        parts = []
        for name in _AREA_LAYERS:
            polys = []
            for g in self._raw_query(name, patch):
                new = g.intersection(patch)
                if not new.is_empty:
                    new = local(new)
                    polys.append(MultiPolygon([new]) if new.geom_type == "Polygon" else new)
            parts.append(unary_union(polys))
        union = unary_union(parts)
        if union.is_empty:
            return out
        polys = list(shapely.get_parts(union)) if union.geom_type == "MultiPolygon" else _polygons_of(union)
        m = BOUNDARY_MARGIN_M
        shrunk = box(-half_w + m, -half_h + m, half_w - m, half_h - m)
        rings = []
        for poly in polys:
            ext = LinearRing(poly.exterior.coords)
            rings.append(LinearRing(list(ext.coords)[::-1]) if ext.is_ccw else ext)
        for poly in polys:
            for hole in poly.interiors:
                ring = LinearRing(hole.coords)
                rings.append(ring if ring.is_ccw else LinearRing(list(ring.coords)[::-1]))
        for ring in rings:
            lines = ring.intersection(shrunk)
            if isinstance(lines, MultiLineString):
                lines = linemerge(lines)
            add(CLASS_IDS["boundary"], lines)
        return out


def quaternion_yaw_deg(q) -> float:
    """Yaw in degrees of a quaternion [w, x, y, z], computed as the nuScenes devkit does
    (the rotation matrix as a product of the quaternion's two 4 x 4 matrices, normalised
    first unless already unit within 1e-14, applied to the x axis), so that the authors'
    patch is rotated by the same float angle."""
    q = np.asarray(q, dtype=float).reshape(4)
    if abs(1.0 - float(np.dot(q, q))) >= 1e-14:
        n = float(np.sqrt(np.dot(q, q)))
        if n > 0:
            q = q / n
    w, x, y, z = q
    left = np.array([[w, -x, -y, -z], [x, w, -z, y], [y, z, w, -x], [z, -y, x, w]])
    right = np.array([[w, -x, -y, -z], [x, w, z, -y], [y, -z, w, x], [z, y, -x, w]])
    rot = np.dot(left, right.conj().transpose())[1:][:, 1:]
    v = np.dot(rot, np.array([1, 0, 0]))
    return float(np.arctan2(v[1], v[0]) / np.pi * 180)


def map_path(dataroot: str | Path, location: str) -> Path:
    """Where the devkit keeps a location's map expansion."""
    return Path(dataroot) / "maps" / "expansion" / f"{location}.json"


__all__ = ["MapExpansion", "DEFAULT_PATCH", "PUBLIC_PATCH_M", "map_path", "pose_2d", "quaternion_yaw_deg",
           "resample_line", "clip_ring"]
