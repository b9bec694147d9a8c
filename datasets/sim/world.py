"""Procedural driving world of one simulated scene (scene-local frame, metres).

The world lives in a scene-local 2D frame (x east, y north, z up, ground at z = 0); the
writer adds ``World.origin`` to put it into the location's global map frame. A world is
a main road (the ego's route: straights and arcs) plus perpendicular cross roads that
make T and 4-way intersections, with everything derived from those centrelines:
drivable area, lanes, medians, sidewalks, painted markings (as quads), ped crossings,
stop lines, and the static (buildings, trees, poles) and dynamic (vehicles) objects.
Traffic drives on the right. Everything is drawn from ``numpy.random.Generator`` only,
so a world is deterministic for its seed.
"""
from __future__ import annotations

from dataclasses import dataclass, field
from typing import Any

import numpy as np
import shapely
from shapely.geometry import LineString, Polygon
from shapely.ops import unary_union

from .shapes import as_polygons, building_corners

#: Sampling step of centrelines (metres).
STEP = 0.5
#: Dash pattern of lane dividers: painted length, gap (metres).
DASH_ON, DASH_OFF = 3.0, 6.0
LINE_W = 0.15  # painted line width (m)

# paint colour ids
WHITE, YELLOW = 0, 1


@dataclass
class Road:
    """A road: dense centreline (N, 2) with heading (N,) and arclength (N,), and its
    cross-section. Offsets are metres to the LEFT of the centreline direction; the
    ``n_fwd`` lanes driving along the centreline are on the right (negative offsets)."""

    center: np.ndarray
    heading: np.ndarray
    s: np.ndarray
    n_fwd: int
    n_bwd: int
    lane_w: float
    divider: str  # "double_yellow" | "solid_yellow" | "median"
    median_w: float
    parking_w: float
    sidewalk_w: float
    straights: list = field(default_factory=list)  # (s0, s1) straight intervals

    @property
    def half_median(self) -> float:
        return self.median_w / 2 if self.divider == "median" else 0.0

    @property
    def right_edge(self) -> float:
        return -(self.half_median + self.n_fwd * self.lane_w + self.parking_w)

    @property
    def left_edge(self) -> float:
        return self.half_median + self.n_bwd * self.lane_w + self.parking_w

    def lane_offset(self, lane: int) -> float:
        """Centre offset of lane ``lane``: 0..n_fwd-1 forward (right), -1..-n_bwd backward."""
        if lane >= 0:
            return -(self.half_median + (lane + 0.5) * self.lane_w)
        return self.half_median + (-lane - 0.5) * self.lane_w

    def offset_line(self, d: float, s0: float | None = None, s1: float | None = None) -> np.ndarray:
        """Points (K, 2) of the line ``d`` metres left of the centreline, s in [s0, s1]."""
        if s0 is None and s1 is None:
            h = self.heading
            return self.center + d * np.stack([-np.sin(h), np.cos(h)], 1)
        s0 = self.s[0] if s0 is None else max(float(s0), self.s[0])
        s1 = self.s[-1] if s1 is None else min(float(s1), self.s[-1])
        inner = self.s[(self.s > s0) & (self.s < s1)]
        return self.pose_at(np.concatenate([np.array([s0]), inner, np.array([s1])]), d)[:, :2]

    def pose_at(self, s, d: float = 0.0) -> np.ndarray:
        """(x, y, heading) at arclength(s) ``s`` (scalar or array), offset ``d`` left."""
        s = np.clip(np.asarray(s, dtype=np.float64), self.s[0], self.s[-1])
        x = np.interp(s, self.s, self.center[:, 0])
        y = np.interp(s, self.s, self.center[:, 1])
        if getattr(self, "_h_unwrapped", None) is None:
            self._h_unwrapped = np.unwrap(self.heading)
        h = np.interp(s, self.s, self._h_unwrapped)
        return np.stack([x - d * np.sin(h), y + d * np.cos(h), h], -1)

    def strip(self, d0: float, d1: float, s0=None, s1=None) -> Polygon:
        a = self.offset_line(d0, s0, s1)
        b = self.offset_line(d1, s0, s1)
        return Polygon(np.vstack([a, b[::-1]])).buffer(0)


def _dense_path(start: np.ndarray, heading0: float, pieces: list[tuple[float, float]]):
    """Integrate (length, curvature) pieces into a dense centreline sampled every STEP m."""
    ks = np.concatenate([np.full(max(int(round(L / STEP)), 1), k) for L, k in pieces])
    h = heading0 + np.concatenate([[0.0], np.cumsum(ks * STEP)])
    hm = (h[:-1] + h[1:]) / 2
    steps = STEP * np.stack([np.cos(hm), np.sin(hm)], 1)
    pts = start + np.vstack([[0, 0], np.cumsum(steps, 0)])
    return pts, h, np.arange(len(pts)) * STEP


def _quads_along(pts: np.ndarray, width: float, keep: np.ndarray | None = None) -> np.ndarray:
    """Quads (Q, 4, 2) painting a line of ``width`` along polyline ``pts``; ``keep`` (N-1,)
    selects the segments painted."""
    if len(pts) < 2:
        return np.zeros((0, 4, 2))
    d = np.diff(pts, axis=0)
    n = np.stack([-d[:, 1], d[:, 0]], 1) / np.maximum(np.linalg.norm(d, axis=1, keepdims=True), 1e-9)
    # extend each segment slightly so curved lines have no cracks
    a = pts[:-1] - d * 0.02
    b = pts[1:] + d * 0.02
    w = width / 2
    q = np.stack([a + w * n, b + w * n, b - w * n, a - w * n], 1)
    return q if keep is None else q[keep]


@dataclass
class Vehicle:
    """A vehicle on ``road`` lane ``lane``: moving at arclength s(t) = s0 + v t (forward lanes)
    or s0 - v t (backward lanes), or following the ego at a fixed gap; static if v == 0."""

    road: int
    offset: float
    s0: float
    v: float
    yaw_sign: int  # +1 along the centreline, -1 against
    size: tuple  # (length, width, height)
    color: tuple  # RGB 0-255
    follow_gap: float | None = None


@dataclass
class World:
    """All geometry of one scene in the scene-local frame (see module doc)."""

    seed: int
    roads: list
    curb_h: float
    drivable: object
    medians: list
    sidewalks: object
    boxes: list  # intersection boxes (Polygon)
    clip_zone: object  # where dividers are not painted (boxes + crossings)
    road_segments: list  # (Polygon, is_intersection)
    lanes: list  # dicts: polygon, road, lane, center (K, 2) along driving direction
    lane_dividers: list  # LineString
    road_dividers: list  # LineString
    ped_crossings: list  # Polygon
    stop_lines: list  # Polygon
    paint: list  # (quads (Q, 4, 2), colour id)
    buildings: np.ndarray  # (B, 6) cx, cy, yaw, length, width, height
    building_colors: np.ndarray  # (B, 3)
    trees: np.ndarray  # (T, 5) x, y, trunk radius, trunk height, canopy radius
    poles: np.ndarray  # (P, 4) x, y, radius, height
    vehicles: list
    ego_lane: int
    ego_speed: np.ndarray  # (2,) base speed m/s, variation amplitude m/s
    ego_s0: float
    bounds: tuple  # (xmin, ymin, xmax, ymax) of everything
    origin: np.ndarray = field(default_factory=lambda: np.zeros(2))
    median_grass: bool = True
    terrain: Any = None  # terrain.Terrain (physics 2) or None: the plane z = 0
    hedges: np.ndarray = field(default_factory=lambda: np.zeros((0, 6)))  # (H, 6) x, y, yaw, l, w, h (physics 2)
    lots: list = field(default_factory=list)  # open paved lots at road level (Polygon; physics 12, add_open_lots)
    #: RGB factors on the asphalt's albedo in the camera (physics 14: a tinted grey, ``asphalt_tint``)
    asphalt_rgb: np.ndarray = field(default_factory=lambda: np.ones(3))
    #: painted areas that are no map element (physics 14, ``add_road_hatching``): (kind, Polygon),
    #: kind "island" (hatched median), "gore" (hatched edge) or "arrow"
    hatched: list = field(default_factory=list)

    def ground_z(self, x, y) -> np.ndarray:
        """Road-level ground height at scene-local points (0 on the flat world)."""
        if self.terrain is None:
            return np.zeros(np.broadcast(np.asarray(x), np.asarray(y)).shape)
        return self.terrain.height(x, y)

    def object_base(self, x, y) -> np.ndarray:
        """Height of the raised ground (sidewalks, verges) that poles and trees stand on."""
        return self.ground_z(x, y) + self.curb_h

    def building_boxes(self) -> np.ndarray:
        """Buildings as boxes (B, 7) [x, y, z_bottom, yaw, length, width, height] on the raised
        ground; on the terrain they reach 0.6 m into it, so a slope shows no gap under a wall.
        The camera, the LiDAR and the true depth all see these."""
        b, h = self.buildings, self.curb_h
        if self.terrain is None:
            return np.column_stack([b[:, 0], b[:, 1], np.full(len(b), h), b[:, 2:6]])
        return np.column_stack([b[:, 0], b[:, 1], self.ground_z(b[:, 0], b[:, 1]) + h - 0.6, b[:, 2:5],
                                b[:, 5] + 0.6])

    def hedge_boxes(self) -> np.ndarray:
        """Hedges as boxes (H, 7) like ``building_boxes``, reaching 0.2 m into the ground."""
        g = self.hedges
        return np.column_stack([g[:, 0], g[:, 1], self.object_base(g[:, 0], g[:, 1]) - 0.2, g[:, 2:5],
                                g[:, 5] + 0.2]).reshape(-1, 7)

    # --- ego and traffic motion -------------------------------------------------
    def ego_s(self, t) -> np.ndarray:
        """Arclength of the ego along the main road at time ``t`` seconds (array ok)."""
        v0, amp = self.ego_speed
        t = np.asarray(t, dtype=np.float64)
        w = 2 * np.pi / 23.0
        return self.ego_s0 + v0 * t + amp / w * (1 - np.cos(w * t))

    def ego_pose(self, t) -> np.ndarray:
        """(x, y, yaw) of the ego (scene-local) at time ``t`` s; yaw along its lane."""
        road = self.roads[0]
        return road.pose_at(self.ego_s(t), road.lane_offset(self.ego_lane))

    def vehicle_boxes(self, t: float, with_index: bool = False) -> tuple:
        """Boxes (V, 7) [x, y, z_bottom, yaw, length, width, height] at time ``t`` s, and
        their colours (V, 3); with ``with_index`` also the indices (V,) into ``vehicles``."""
        out, cols, idx = [], [], []
        for i, v in enumerate(self.vehicles):
            road = self.roads[v.road]
            if v.follow_gap is not None:
                s = self.ego_s(t) + v.follow_gap
            else:
                s = v.s0 + v.yaw_sign * v.v * t
            if s < road.s[0] + 2 or s > road.s[-1] - 2:
                continue
            x, y, h = road.pose_at(s, v.offset)
            yaw = h if v.yaw_sign > 0 else h + np.pi
            out.append([x, y, float(self.ground_z(x, y)), yaw, *v.size])
            cols.append(v.color)
            idx.append(i)
        boxes = np.asarray(out).reshape(-1, 7)
        colors = np.asarray(cols, dtype=np.float64).reshape(-1, 3)
        return (boxes, colors, np.asarray(idx, dtype=int)) if with_index else (boxes, colors)


def _pieces(rng: np.random.Generator, length: float) -> list[tuple[float, float]]:
    """Random (length, curvature) pieces: straights and arcs, heading kept within +-60 deg."""
    pieces = [(float(rng.uniform(70, 110)), 0.0)]
    total, heading = pieces[0][0], 0.0
    while total < length:
        if pieces[-1][1] == 0.0 and rng.random() < 0.6:
            R = float(rng.uniform(70, 400))
            ang = np.deg2rad(rng.uniform(12, 45))
            sign = -np.sign(heading) if abs(heading) > np.deg2rad(25) else rng.choice([-1.0, 1.0])
            heading += sign * ang
            pieces.append((R * ang, sign / R))
            total += R * ang
        else:
            L = float(rng.uniform(60, 160))
            pieces.append((L, 0.0))
            total += L
    return pieces


def _road(rng, center, heading, s, straights=(), **override) -> Road:
    n_fwd = int(override.get("n_fwd", rng.choice([1, 1, 2, 2, 2, 3, 3, 4])))
    n_bwd = int(override.get("n_bwd", max(1, min(4, n_fwd + rng.integers(-1, 2)))))
    div = override.get("divider", rng.choice(["double_yellow", "solid_yellow", "median"], p=[0.45, 0.25, 0.3]))
    return Road(
        center=center, heading=heading, s=s, n_fwd=n_fwd, n_bwd=n_bwd,
        lane_w=float(override.get("lane_w", rng.uniform(3.0, 3.75))), divider=str(div),
        median_w=float(rng.uniform(1.5, 4.0)),
        parking_w=float(override.get("parking_w", rng.choice([0.0, 0.0, 2.4]))),
        sidewalk_w=float(rng.uniform(2.0, 4.0)), straights=list(straights),
    )


def _zebra(road: Road, s_mid: float, width: float, d0: float, d1: float):
    """Ped crossing polygon across ``road`` centred at s_mid (``width`` m along the road,
    from offset d0 to d1) and its zebra bar quads (bars parallel to the traffic)."""
    poly = road.strip(d0, d1, s_mid - width / 2, s_mid + width / 2)
    x, y, h = road.pose_at(s_mid)
    t = np.array([np.cos(h), np.sin(h)])
    n = np.array([-np.sin(h), np.cos(h)])
    ds = np.arange(d0 + 0.45, d1 - 0.25, 1.0)
    c = np.array([x, y]) + ds[:, None] * n
    hw, hl = 0.25, width / 2 - 0.15
    bars = np.stack([c + hl * t + hw * n, c - hl * t + hw * n, c - hl * t - hw * n, c + hl * t - hw * n], 1)
    return poly, bars


def generate_world(seed: int, drive_length: float, bare_intersection_share: float = 0.0) -> World:
    """A random world whose main road is long enough for ``drive_length`` metres of ego
    travel plus 90+ m of look-ahead and 50 m behind. Deterministic for ``seed``: the
    steps below draw from one generator in this order. With ``bare_intersection_share``
    (physics 15) that share of the intersections has no zebra crossings, drawn from a stream
    of its own; the rest of the world is as without it."""
    rng = np.random.default_rng(seed)
    bare = np.random.default_rng(np.random.SeedSequence([seed, 13])) if bare_intersection_share > 0 else None
    ego_s0 = 55.0
    total = ego_s0 + drive_length + 140.0
    pieces = _pieces(rng, total)
    heading0 = float(rng.uniform(-np.pi, np.pi))
    center, heading, s = _dense_path(np.zeros(2), heading0, pieces)
    straights, acc = [], 0.0
    for L, k in pieces:
        if k == 0.0:
            straights.append((acc, acc + L))
        acc += L
    main = _road(rng, center, heading, s, straights)
    curb_h = float(rng.uniform(0.10, 0.20))
    cross_roads, marks = _intersections(rng, main, straights, ego_s0, bare, bare_intersection_share)
    roads = [main] + cross_roads
    surf = _surfaces(roads, marks["boxes"], marks["crossing_polys"])
    lanes, lane_divs, road_divs, paint = _lanes_and_paint(roads, surf["box_union"], surf["clip_zone"],
                                                          marks["stop_lines"], marks["zebra_quads"], seed)
    blds, bcols, trees, poles = _static_objects(rng, roads, surf)
    ego_lane, ego_speed, vehicles = _vehicles(rng, main, roads, ego_s0, surf["clip_zone"], surf["box_union"])

    xmin, ymin, xmax, ymax = surf["sidewalks"].bounds
    if len(blds):
        b = np.asarray(blds)
        r_b = np.hypot(b[:, 3], b[:, 4]) / 2
        xmin, ymin = min(xmin, (b[:, 0] - r_b).min()), min(ymin, (b[:, 1] - r_b).min())
        xmax, ymax = max(xmax, (b[:, 0] + r_b).max()), max(ymax, (b[:, 1] + r_b).max())
    return World(
        seed=seed, roads=roads, curb_h=curb_h, drivable=surf["drivable"], medians=surf["medians"],
        sidewalks=surf["sidewalks"], boxes=marks["boxes"], clip_zone=surf["clip_zone"],
        road_segments=surf["road_segments"], lanes=lanes, lane_dividers=lane_divs, road_dividers=road_divs,
        ped_crossings=marks["crossings"], stop_lines=marks["stop_lines"], paint=paint,
        buildings=np.asarray(blds).reshape(-1, 6), building_colors=np.asarray(bcols).reshape(-1, 3),
        trees=trees, poles=poles, vehicles=vehicles, ego_lane=ego_lane, ego_speed=ego_speed, ego_s0=ego_s0,
        bounds=(float(xmin), float(ymin), float(xmax), float(ymax)), median_grass=bool(rng.random() < 0.6),
    )


def _intersections(rng: np.random.Generator, main: Road, straights: list, ego_s0: float,
                   bare: np.random.Generator | None = None, bare_share: float = 0.0):
    """Cross roads at intersections on the main road's straights, the zebra crossings
    around them and mid-block ones. An intersection is bare (no zebra painted on any of its
    arms and none in the map; everything else as it was: stop lines, the gaps in the lines)
    with ``bare_share``, drawn from ``bare``. Returns (cross roads, {"boxes", "crossings",
    "stop_lines", "crossing_polys", "zebra_quads"})."""
    roads: list[Road] = []
    boxes, crossings, stop_lines, crossing_polys = [], [], [], []
    zebra_quads = []
    inter_s = []
    for s0, s1 in straights:
        if s1 - s0 < 60:
            continue
        sc = float(rng.uniform(s0 + 28, s1 - 28))
        if inter_s and sc - inter_s[-1] < 70:
            continue
        if rng.random() < 0.75:
            inter_s.append(sc)
    for sc in inter_s:
        kind = rng.choice(["T_left", "T_right", "4way"], p=[0.3, 0.3, 0.4])
        x, y, h = main.pose_at(sc)
        n = np.array([-np.sin(h), np.cos(h)])
        arm = float(rng.uniform(55, 85))
        a, b = {"4way": (-arm, arm), "T_left": (0.0, arm), "T_right": (-arm, 0.0)}[str(kind)]
        p0 = np.array([x, y]) + a * n
        length = b - a
        c_center, c_head, c_s = _dense_path(p0, h + np.pi / 2, [(length, 0.0)])
        cross = _road(rng, c_center, c_head, c_s, [(0.0, length)],
                      n_fwd=int(rng.choice([1, 1, 2])), divider=rng.choice(["double_yellow", "solid_yellow"]),
                      parking_w=0.0)
        cross.n_bwd = cross.n_fwd
        roads.append(cross)
        hw = max(cross.left_edge, -cross.right_edge)
        box = main.strip(main.right_edge, main.left_edge, sc - hw, sc + hw)
        boxes.append(box)
        cw = float(rng.uniform(3.0, 4.0))
        zebras = bare is None or bare.random() >= bare_share
        # crossings over the main road on both sides of the box
        for sgn in (-1, 1):
            sm = sc + sgn * (hw + 1.0 + cw / 2)
            poly, bars = _zebra(main, sm, cw, main.right_edge, main.left_edge)
            if zebras:
                crossings.append(poly)
                zebra_quads.append(bars)
            crossing_polys.append(poly.buffer(0.6))  # bare or not, the lines keep clear of it
            # stop line of the lanes approaching this side of the intersection
            s_stop = sm + sgn * (cw / 2 + 1.2)
            if sgn < 0:  # forward lanes approach from low s
                sl = main.strip(main.right_edge + main.parking_w, -main.half_median, s_stop - 0.2, s_stop + 0.2)
            else:
                sl = main.strip(main.half_median, main.left_edge - main.parking_w, s_stop - 0.2, s_stop + 0.2)
            stop_lines.append(sl)
        # crossings over each arm of the cross road, just outside the main road
        for s_edge, sgn in ((-a + main.right_edge, -1), (-a + main.left_edge, 1)):
            sm = s_edge + sgn * (1.0 + cw / 2)
            if cross.s[0] + 5 < sm < cross.s[-1] - 5:
                poly, bars = _zebra(cross, sm, cw, cross.right_edge, cross.left_edge)
                if zebras:
                    crossings.append(poly)
                    zebra_quads.append(bars)
                crossing_polys.append(poly.buffer(0.6))
    # mid-block crossings
    for s0, s1 in straights:
        if rng.random() < 0.45:
            sm = float(rng.uniform(s0 + 15, s1 - 15))
            if all(abs(sm - sc) > 45 for sc in inter_s) and ego_s0 + 10 < sm:
                cw = float(rng.uniform(3.0, 4.0))
                poly, bars = _zebra(main, sm, cw, main.right_edge, main.left_edge)
                crossings.append(poly)
                zebra_quads.append(bars)
                crossing_polys.append(poly.buffer(0.6))
    return roads, {"boxes": boxes, "crossings": crossings, "stop_lines": stop_lines,
                   "crossing_polys": crossing_polys, "zebra_quads": zebra_quads}


def _surfaces(roads: list[Road], boxes: list, crossing_polys: list) -> dict:
    """Drivable area, medians, sidewalks and road segments (no random draws)."""
    box_union = unary_union(boxes) if boxes else Polygon()
    clip_zone = unary_union([box_union.buffer(0.8, join_style="mitre"), *crossing_polys])
    road_polys = [r.strip(r.right_edge, r.left_edge) for r in roads]
    medians = []
    for r in roads:
        if r.divider == "median":
            m = r.strip(-r.half_median, r.half_median).difference(clip_zone.buffer(2.0))
            medians += [g for g in getattr(m, "geoms", [m]) if g.area > 1.0]
    median_union = unary_union(medians) if medians else Polygon()
    surface = unary_union(road_polys)
    surface = surface.buffer(4.0, join_style="round").buffer(-4.0, join_style="round")  # round corners
    drivable = surface.difference(median_union)
    sw = max(r.sidewalk_w for r in roads)
    sidewalks = surface.buffer(sw, join_style="mitre").difference(surface)
    # road segments: road pieces outside the boxes, and the boxes (intersections)
    road_segments = []
    for rp in road_polys:
        g = rp.difference(box_union).difference(median_union).intersection(drivable)
        road_segments += [(p, False) for p in getattr(g, "geoms", [g]) if p.area > 5.0]
    for b in boxes:
        g = b.intersection(drivable)
        road_segments += [(p, True) for p in getattr(g, "geoms", [g]) if p.area > 5.0]
    return {"box_union": box_union, "clip_zone": clip_zone, "medians": medians, "median_union": median_union,
            "surface": surface, "drivable": drivable, "sidewalk_w": sw, "sidewalks": sidewalks,
            "road_segments": road_segments}


def _lanes_and_paint(roads: list[Road], box_union, clip_zone, stop_lines: list, zebra_quads: list, seed: int):
    """Lane polygons and centrelines, lane and road dividers, and the paint quads (white,
    yellow) of the markings (no random draws; dash phases follow ``seed``)."""
    lanes, lane_divs, road_divs, paint_w, paint_y = [], [], [], [], []
    for ri, r in enumerate(roads):
        for lane in list(range(r.n_fwd)) + [-(k + 1) for k in range(r.n_bwd)]:
            d = r.lane_offset(lane)
            g = r.strip(d - r.lane_w / 2, d + r.lane_w / 2).difference(box_union)
            for p in getattr(g, "geoms", [g]):
                if p.area < 10.0:
                    continue
                c = r.offset_line(d)
                inside = shapely.contains_xy(p.buffer(0.05), c[:, 0], c[:, 1])
                c = c[inside]
                if len(c) < 3:
                    continue
                lanes.append({"polygon": p, "road": ri, "lane": lane, "center": c if lane >= 0 else c[::-1],
                              "offset": d})
        # lane dividers between same-direction lanes (dashed white)
        offs = [-(r.half_median + k * r.lane_w) for k in range(1, r.n_fwd)]
        offs += [r.half_median + k * r.lane_w for k in range(1, r.n_bwd)]
        for d in offs:
            pts = r.offset_line(d)
            g = LineString(pts).difference(clip_zone)
            lane_divs += [ln for ln in getattr(g, "geoms", [g]) if ln.length > 2.0]
            mid = (pts[:-1] + pts[1:]) / 2
            phase = np.mod(r.s[:-1] + 0.25 + seed * 1.7, DASH_ON + DASH_OFF) < DASH_ON
            keep = phase & ~shapely.contains_xy(clip_zone, mid[:, 0], mid[:, 1])
            paint_w.append(_quads_along(pts, LINE_W, keep))
        # road divider (centre, yellow) when there is no median
        if r.divider != "median":
            pts = r.offset_line(0.0)
            g = LineString(pts).difference(clip_zone)
            road_divs += [ln for ln in getattr(g, "geoms", [g]) if ln.length > 2.0]
            mid = (pts[:-1] + pts[1:]) / 2
            keep = ~shapely.contains_xy(clip_zone, mid[:, 0], mid[:, 1])
            if r.divider == "double_yellow":
                for dd in (-0.12, 0.12):
                    paint_y.append(_quads_along(r.offset_line(dd), LINE_W * 0.8, keep))
            else:
                paint_y.append(_quads_along(pts, LINE_W * 1.2, keep))
        # edge line between the traffic lanes and a parking strip
        if r.parking_w > 0:
            for d in (r.right_edge + r.parking_w, r.left_edge - r.parking_w):
                pts = r.offset_line(d)
                mid = (pts[:-1] + pts[1:]) / 2
                paint_w.append(_quads_along(pts, LINE_W, ~shapely.contains_xy(clip_zone, mid[:, 0], mid[:, 1])))
    for sl in stop_lines:
        rect = np.asarray(sl.minimum_rotated_rectangle.exterior.coords)[:4]
        paint_w.append(rect[None])
    paint = []
    if paint_w or zebra_quads:  # a world of single-lane roads without crossings has no white paint
        paint.append((np.concatenate(paint_w + zebra_quads), WHITE))
    if paint_y:
        paint.append((np.concatenate(paint_y), YELLOW))
    return lanes, lane_divs, road_divs, paint


def _static_objects(rng: np.random.Generator, roads: list[Road], surf: dict):
    """Buildings (with colours) along both sides of every road, trees and poles on the
    sidewalks. Returns (buildings rows, colours, trees (T, 5), poles (P, 4))."""
    surface, sw, clip_zone = surf["surface"], surf["sidewalk_w"], surf["clip_zone"]
    keep_out = unary_union([surface.buffer(sw + 0.3), surf["median_union"]])
    shapely.prepare(keep_out)
    blds, bcols, trees, poles = [], [], [], []
    palette = np.array([[180, 170, 160], [150, 140, 130], [200, 195, 185], [120, 110, 105], [170, 150, 120],
                        [140, 150, 160], [210, 200, 170], [100, 100, 110]], float)
    occupied = []
    for r in roads:
        for side in (-1, 1):
            edge = r.right_edge if side < 0 else r.left_edge
            s_cur = float(r.s[0]) + rng.uniform(0, 10)
            while s_cur < r.s[-1]:
                front = float(rng.uniform(8, 30))
                depth = float(rng.uniform(10, 25))
                setback = float(rng.uniform(1.0, 8.0))
                d = edge + side * (r.sidewalk_w + setback + depth / 2)
                x, y, h = r.pose_at(s_cur + front / 2, d)
                if rng.random() < 0.8:
                    hgt = float(rng.choice([rng.uniform(4, 12), rng.uniform(12, 40)], p=[0.7, 0.3]))
                    c, sn = np.cos(h), np.sin(h)
                    corners = np.array([[front / 2, depth / 2], [-front / 2, depth / 2], [-front / 2, -depth / 2],
                                        [front / 2, -depth / 2]]) @ np.array([[c, sn], [-sn, c]]) + [x, y]
                    fp = Polygon(corners)
                    if not fp.intersects(keep_out) and not any(fp.intersects(o) for o in occupied[-40:]):
                        blds.append([x, y, h, front, depth, hgt])
                        bcols.append(palette[rng.integers(len(palette))] * rng.uniform(0.8, 1.1))
                        occupied.append(fp.buffer(0.5))
                s_cur += front + float(rng.uniform(2, 15))
            # trees and poles on the sidewalk's outer / inner part
            for s_t in np.arange(r.s[0] + rng.uniform(0, 8), r.s[-1], rng.uniform(8, 16)):
                if rng.random() < 0.6:
                    x, y, _ = r.pose_at(s_t, edge + side * r.sidewalk_w * 0.75)
                    trees.append([x, y, rng.uniform(0.12, 0.22), rng.uniform(1.8, 3.2), rng.uniform(1.2, 2.4)])
            for s_p in np.arange(r.s[0] + rng.uniform(0, 20), r.s[-1], rng.uniform(25, 40)):
                x, y, _ = r.pose_at(s_p, edge + side * 0.5)
                poles.append([x, y, rng.uniform(0.08, 0.15), rng.uniform(5, 9)])
    trees = np.asarray(trees).reshape(-1, 5)
    poles = np.asarray(poles).reshape(-1, 4)
    if len(trees):  # no trees on the road (e.g. where a cross road meets the sidewalk)
        ok = ~shapely.contains_xy(surface.buffer(1.0), trees[:, 0], trees[:, 1])
        ok &= ~shapely.contains_xy(clip_zone.buffer(1.0), trees[:, 0], trees[:, 1])
        trees = trees[ok]
    if len(poles):
        poles = poles[~shapely.contains_xy(surface.buffer(0.2), poles[:, 0], poles[:, 1])]
    return blds, bcols, trees, poles


def _vehicle_size(rng: np.random.Generator, p_large: float) -> tuple:
    """(length, width, height) metres: a bus or truck with probability ``p_large``, else a car."""
    if rng.random() < p_large:
        return (float(rng.uniform(7, 11)), float(rng.uniform(2.4, 2.6)), float(rng.uniform(2.8, 3.6)))
    return (float(rng.uniform(4.0, 5.2)), float(rng.uniform(1.75, 2.0)), float(rng.uniform(1.4, 1.9)))


def _vehicle_color(rng: np.random.Generator) -> tuple:
    """An RGB body colour: white, black, grey, red, blue or beige, its brightness varied."""
    base = [[220, 220, 225], [30, 30, 35], [120, 120, 125], [160, 20, 25], [20, 40, 120], [190, 190, 180]]
    return tuple(np.asarray(base[rng.integers(len(base))], float) * rng.uniform(0.85, 1.1))


def _vehicles(rng: np.random.Generator, main: Road, roads: list[Road], ego_s0: float, clip_zone, box_union):
    """The ego's lane and speed, traffic in the main road's lanes, parked cars and cars
    waiting on cross roads. Returns (ego lane, ego speed (2,), vehicles)."""
    ego_lane = int(rng.integers(main.n_fwd))
    ego_speed = np.array([rng.uniform(6.0, 12.0), 0.0])
    ego_speed[1] = min(ego_speed[0] - 5.0, 15.0 - ego_speed[0], 2.0) * rng.uniform(-1, 1)
    vehicles = []

    def vsize():
        return _vehicle_size(rng, 0.12)

    def vcolor():
        return _vehicle_color(rng)

    for lane in range(main.n_fwd):
        if lane == ego_lane:
            if rng.random() < 0.6:
                vehicles.append(Vehicle(0, main.lane_offset(lane), 0, 0, 1, vsize(), vcolor(),
                                        follow_gap=float(rng.uniform(14, 45))))
            continue
        # one speed per lane and gaps of >= 15 m, so vehicles in a lane never overlap
        v_lane = float(rng.uniform(5, 14))
        starts = ego_s0 - 30 + np.cumsum(rng.uniform(15, 90, int(rng.integers(1, 4))))
        for s0 in starts:
            vehicles.append(Vehicle(0, main.lane_offset(lane), float(s0), v_lane, 1, vsize(), vcolor()))
    for k in range(main.n_bwd):
        v_lane = float(rng.uniform(5, 14))
        starts = ego_s0 + np.cumsum(rng.uniform(15, 90, int(rng.integers(1, 5))))
        for s0 in starts:
            vehicles.append(Vehicle(0, main.lane_offset(-(k + 1)), float(s0), v_lane, -1, vsize(), vcolor()))
    for ri, r in enumerate(roads):
        if r.parking_w > 0:
            for d in (r.right_edge + r.parking_w / 2, r.left_edge - r.parking_w / 2):
                s_cur = float(r.s[0]) + rng.uniform(0, 15)
                while s_cur < r.s[-1]:
                    x, y, _ = r.pose_at(s_cur, d)
                    if rng.random() < 0.5 and not clip_zone.buffer(3.0).contains(shapely.Point(x, y)):
                        vehicles.append(Vehicle(ri, d, s_cur, 0.0, 1 if d < 0 else -1, vsize()[:1] + (1.85, 1.6),
                                                vcolor()))
                    s_cur += float(rng.uniform(6.5, 20))
        elif ri > 0 and rng.random() < 0.5:  # a car or two waiting on a cross road
            s_w = float(rng.uniform(r.s[0] + 5, r.s[-1] - 5))
            x, y, _ = r.pose_at(s_w)
            if not box_union.buffer(8.0).contains(shapely.Point(x, y)):
                vehicles.append(Vehicle(ri, r.lane_offset(0), s_w, 0.0, 1, vsize(), vcolor()))
    return ego_lane, ego_speed, vehicles


def clutter_hedges(world: World, rng: np.random.Generator) -> np.ndarray:
    """Hedges and bushes just outside the sidewalks, with gaps (physics 2's verge clutter):
    rows (H, 6) [x, y, yaw, length, width, height]. Drawn from their own stream, so the
    rest of the world is the same with or without them."""
    busy = unary_union(as_polygons(world.drivable) + as_polygons(world.sidewalks) + list(world.lots)).buffer(0.15)
    shapely.prepare(busy)
    out = []
    for r in world.roads:
        for side in (-1, 1):
            edge = r.right_edge if side < 0 else r.left_edge
            s_cur = float(r.s[0]) + rng.uniform(0, 12)
            while s_cur < r.s[-1]:
                length = float(rng.uniform(3.0, 14.0))
                if rng.random() < 0.45:
                    width = float(rng.uniform(0.7, 1.6))
                    d = edge + side * (r.sidewalk_w + 0.3 + width / 2 + rng.uniform(0, 1.5))
                    x, y, h = r.pose_at(s_cur + length / 2, d)
                    row = [float(x), float(y), float(h), length, width, float(rng.uniform(0.6, 1.8))]
                    foot = building_corners(np.array([row[:5]]))[0]
                    if not shapely.intersects(busy, Polygon(foot)):
                        out.append(row)
                s_cur += length + float(rng.uniform(1.0, 12.0))
    hedges = np.asarray(out, dtype=np.float64).reshape(-1, 6)
    if len(hedges) and len(world.buildings):  # not inside buildings
        keep = np.ones(len(hedges), bool)
        b = world.buildings
        for i, (x, y, *_r) in enumerate(hedges):
            near = np.hypot(b[:, 0] - x, b[:, 1] - y) < np.hypot(b[:, 3], b[:, 4]) / 2 + 2.0
            keep[i] = not near.any()
        hedges = hedges[keep]
    return hedges


def add_open_lots(world: World, rng: np.random.Generator, share: float) -> None:
    """Open paved lots behind the sidewalks (physics 12): car parks and forecourts at road
    level, with parked cars, where the frontage would otherwise hold buildings and a verge.
    Each side of every road is cut into stretches of 20-70 m; a stretch becomes a lot 12-40 m
    deep with probability ``share``. Buildings, trees and poles on a lot go; cars stand on it
    in rows parallel to the road. A lot is no map element (so no GT), and real roads have many
    (the real scene's LiDAR sees flat ground far to the sides: docs/realism.md, "Physics 12").
    Drawn from its own stream and applied before the terrain and the clutter, so a world
    without lots is the same as before."""
    keep_out = unary_union(as_polygons(world.drivable) + as_polygons(world.sidewalks) + list(world.medians))
    keep_out = keep_out.buffer(0.05)
    lots, cars = [], []
    for ri, r in enumerate(world.roads):
        for side in (-1, 1):
            edge = r.right_edge if side < 0 else r.left_edge
            s_cur = float(r.s[0]) + float(rng.uniform(0, 20))
            while s_cur < r.s[-1]:
                length = float(rng.uniform(20, 70))
                depth = float(rng.uniform(12, 40))
                if rng.random() < share:
                    d0, d1 = sorted((edge, edge + side * (1.0 + depth)))
                    lot = r.strip(d0, d1, s_cur, s_cur + length).difference(keep_out)
                    lot_polys = [g for g in as_polygons(lot) if g.area > 50.0]
                    lots += lot_polys
                    if lot_polys:  # rows of parked cars, parallel to the road
                        inner = edge + side * 9.0  # past the sidewalk (<= 4 m) and a drive aisle
                        for d in np.arange(inner, edge + side * (depth - 2.0), side * 6.0):
                            for s_car in np.arange(s_cur + 2.5, s_cur + length - 2.5, float(rng.uniform(5.5, 8.0))):
                                if rng.random() < 0.3:
                                    cars.append((ri, float(d), float(s_car), 1 if rng.random() < 0.5 else -1,
                                                 _vehicle_size(rng, 0.05), _vehicle_color(rng)))
                s_cur += length
    if not lots:
        return
    area = unary_union(lots)
    world.lots = as_polygons(area)  # disjoint: the rasters fill several rings even-odd, so overlaps would cancel
    x0, y0, x1, y1 = area.bounds
    bx0, by0, bx1, by1 = world.bounds
    world.bounds = (min(bx0, x0), min(by0, y0), max(bx1, x1), max(by1, y1))
    shapely.prepare(area)
    if len(world.buildings):
        feet = [Polygon(c) for c in building_corners(world.buildings)]
        keep = ~np.array([area.intersects(f) for f in feet])
        world.buildings, world.building_colors = world.buildings[keep], world.building_colors[keep]
    if len(world.trees):
        world.trees = world.trees[~shapely.contains_xy(area.buffer(1.0), world.trees[:, 0], world.trees[:, 1])]
    if len(world.poles):
        world.poles = world.poles[~shapely.contains_xy(area, world.poles[:, 0], world.poles[:, 1])]
    inside = area.buffer(-1.2)
    shapely.prepare(inside)
    for ri, d, s_car, sign, size, colour in cars:
        road = world.roads[ri]
        if not road.s[0] + 2 < s_car < road.s[-1] - 2:
            continue
        x, y, _h = road.pose_at(s_car, d)
        if inside.contains(shapely.Point(x, y)):
            world.vehicles.append(Vehicle(ri, d, s_car, 0.0, sign, size, colour))


def extra_traffic(world: World, rng: np.random.Generator, per_100m: float) -> list:
    """More moving vehicles on the main road (physics 4's denser traffic): about
    ``per_100m`` more per lane and 100 m of road around the drive, at the lane's speed and
    at least 12 m (bumper to bumper) from every vehicle already in it, so none overlap
    while they move; in the ego's lane one or two more cars ahead of the one it follows (at
    the same speed, when it follows one). Drawn from their own stream and appended, so the
    rest of the world is the same with or without them."""
    main = world.roads[0]
    mine = [v for v in world.vehicles if v.road == 0]

    def size():
        return _vehicle_size(rng, 0.1)

    def color():
        return _vehicle_color(rng)

    out = []
    lead = [v for v in mine if v.follow_gap is not None]
    if lead:
        gap = float(lead[0].follow_gap) + lead[0].size[0]
        for _ in range(int(rng.integers(1, 3))):
            gap += float(rng.uniform(12, 40))
            s = size()
            out.append(Vehicle(0, lead[0].offset, 0, 0, 1, s, color(), follow_gap=gap))
            gap += s[0]
    span = (world.ego_s0 - 40.0, float(main.s[-1]) - 5.0)
    lanes = [(lane, 1) for lane in range(main.n_fwd) if lane != world.ego_lane]
    lanes += [(-(k + 1), -1) for k in range(main.n_bwd)]
    for lane, sign in lanes:
        offset = main.lane_offset(lane)
        there = [v for v in mine if v.follow_gap is None and v.offset == offset and v.yaw_sign == sign]
        v_lane = float(there[0].v) if there else float(rng.uniform(5, 14))
        taken = [(v.s0, v.size[0]) for v in there]
        n = int(rng.poisson(per_100m * (span[1] - span[0]) / 100.0))
        for s0 in np.sort(rng.uniform(span[0], span[1], n)):
            s = size()
            if all(abs(float(s0) - t0) >= 12.0 + (ln + s[0]) / 2 for t0, ln in taken):
                out.append(Vehicle(0, offset, float(s0), v_lane, sign, s, color()))
                taken.append((float(s0), s[0]))
    return out


def asphalt_tint(rng: np.random.Generator, tint: float) -> np.ndarray:
    """RGB factors on the asphalt's albedo for one scene (physics 14): a warm grey, red up and
    blue down by ``tint`` x U(0.3, 1.5) (linear light, before the camera's processing, which
    keeps ``isp_saturation`` of the colour). The real scene's asphalt is RGB 142/136/129
    (docs/realism.md, "The colour of the road"); the earlier versions' is colourless."""
    w = tint * float(rng.uniform(0.3, 1.5))
    return np.array([1.0 + w, 1.0, 1.0 - w])


def _bar(p: np.ndarray, q: np.ndarray, width: float) -> np.ndarray:
    """Quads (Q, 4, 2) of bars of ``width`` from points p (Q, 2) to q (Q, 2)."""
    d = q - p
    n = np.stack([-d[:, 1], d[:, 0]], 1) / np.maximum(np.linalg.norm(d, axis=1, keepdims=True), 1e-9)
    w = width / 2
    return np.stack([p + w * n, q + w * n, q - w * n, p - w * n], 1)


def _xy(road: Road, s, d) -> np.ndarray:
    """Points (K, 2) at arclengths ``s`` and offsets ``d`` (arrays of one length) of ``road``."""
    s, d = np.broadcast_arrays(np.asarray(s, np.float64), np.asarray(d, np.float64))
    x, y, h = road.pose_at(s).T
    return np.stack([x - d * np.sin(h), y + d * np.cos(h)], 1)


def _hatch(road: Road, s0: float, s1: float, bounds, rng: np.random.Generator, chevron: bool) -> list:
    """The stripes of a hatched area of ``road`` between arclengths s0-s1 and the offsets
    ``bounds(s)`` = (low, high) (arrays over s): parallel bars at 30-60 degrees to the road
    every 2-4 m, or (``chevron``) V shapes pointing against the traffic, each half its own
    quad list (the rasters fill a call's quads even-odd, so halves that touch go apart)."""
    gap = float(rng.uniform(2.0, 4.0))
    ang = np.deg2rad(float(rng.uniform(30.0, 60.0)))
    width = float(rng.uniform(0.25, 0.45))
    sk = np.arange(s0 + gap / 2, s1 - gap / 4, gap)
    if not len(sk):
        return []
    lo, hi = bounds(sk)
    keep = hi - lo > 0.4
    sk, lo, hi = sk[keep], lo[keep], hi[keep]
    if not len(sk):
        return []
    inset = width / 2 + 0.1  # clear of the edge lines
    lo, hi = lo + inset, hi - inset
    run = 1.0 / np.tan(ang)
    if not chevron:
        return [_bar(_xy(road, sk, lo), _xy(road, sk + (hi - lo) * run, hi), width)]
    mid = (lo + hi) / 2
    return [_bar(_xy(road, sk, mid), _xy(road, sk + (hi - mid) * run, hi - 0.05), width),
            _bar(_xy(road, sk, mid), _xy(road, sk + (mid - lo) * run, lo + 0.05), width)]


def _taper(s0: float, s1: float, full: float, ramp: float):
    """Width (m) along s of an area ``full`` m wide that narrows to nothing over ``ramp`` m at
    both ends."""
    def width(s):
        s = np.asarray(s, np.float64)
        return full * np.clip(np.minimum(s - s0, s1 - s) / ramp, 0.0, 1.0)
    return width


def _arrow(road: Road, s_tip: float, d: float, sign: int, turn: int) -> list:
    """Quads of a painted lane arrow whose tip is at (``s_tip``, ``d``), pointing along the
    road (``sign`` +1) or against it (-1): a 0.18 m shaft 4 m long and a 1 m head, bent
    left or right (``turn`` -1 / +1; 0: straight)."""
    sh = 0.18
    tail, neck = s_tip - sign * 5.0, s_tip - sign * 1.2
    shaft = _bar(_xy(road, [tail], [d]), _xy(road, [neck], [d]), sh)
    if turn:
        # the head sits 0.9 m to the turning side, joined by a short diagonal
        side = -sign * turn * 0.9  # offsets grow to the left; +turn is a right turn for the driver
        bend = _bar(_xy(road, [neck - sign * 0.8], [d]), _xy(road, [neck], [d + side]), sh)
        base = d + side
        pts = _xy(road, [neck, neck, s_tip, s_tip], [base - 0.5, base + 0.5, base, base])
        return [shaft, bend, pts[None]]
    pts = _xy(road, [neck, neck, s_tip, s_tip], [d - 0.5, d + 0.5, d, d])
    return [shaft, pts[None]]


def add_road_hatching(world: World, rng: np.random.Generator, per_100m: float) -> None:
    """Painted areas that are no map element (physics 14), on the main road about
    ``per_100m`` each per 100 m, clear of the intersections and crossings:

    - hatched islands on a road with a painted centre: 1.2-3 m wide, 15-45 m long, tapered,
      with edge lines and diagonal or chevron stripes, yellow (3 in 4) or white, in place of
      the centre line there (the road divider stays the map's centre line);
    - hatched gores along a kerb (or a parking strip's edge): 1.5-3.5 m wide, white, with an edge
      line on the traffic's side;
    - lane arrows (straight, left, right) in a lane, white.

    Real roads paint stripes that are no crossing (the real scene's gore and chevrons: docs/
    realism.md, "Trained with the white balance jittered"); worlds without them teach a
    network that every stripe is one. Drawn from their own stream and appended to the paint,
    so a world without them is the same as before."""
    main = world.roads[0]
    keep_out = world.clip_zone.buffer(4.0)  # type: ignore[attr-defined]  (a shapely geometry)
    shapely.prepare(keep_out)
    length = float(main.s[-1] - main.s[0])
    kinds = ["island", "gore", "arrow"] if main.divider != "median" else ["gore", "arrow"]
    n = int(rng.poisson(per_100m * len(kinds) * length / 100.0))  # tries; those too near others are dropped
    quads: dict[int, list] = {WHITE: [], YELLOW: []}
    extra: list = []  # separate fills: stripes that touch the edge lines (even-odd)
    taken: list = []
    centre_gone = []
    for _ in range(n):
        kind = str(rng.choice(kinds))
        span = float(rng.uniform(15.0, 45.0)) if kind != "arrow" else 5.0
        s0 = float(rng.uniform(main.s[0] + 5.0, main.s[-1] - 5.0 - span))
        s1 = s0 + span
        # the area's offsets: the centre and width of an island; the kerb and the side the hatching grows to
        # for a gore (+1: to the left); a lane's centre for an arrow
        chevron, sign, turn = False, 1, 0
        if kind == "island":
            full = float(rng.uniform(1.2, 3.0))
            colour = YELLOW if rng.random() < 0.75 else WHITE
            chevron = bool(rng.random() < 0.4)
            edge, grow = 0.0, 0.0
            lo_d, hi_d = -full / 2, full / 2
        elif kind == "gore":
            full = float(rng.uniform(1.5, 3.5))
            colour = WHITE
            right = bool(rng.random() < 0.5)
            edge = (main.right_edge + main.parking_w) if right else (main.left_edge - main.parking_w)
            grow = 1.0 if right else -1.0  # from the kerb towards the traffic
            lo_d, hi_d = (edge, edge + full) if right else (edge - full, edge)
        else:
            full, grow = 2.0, 0.0
            sign = 1 if rng.random() < 0.5 else -1  # +1: the forward lanes, the arrow along the road
            lane = int(rng.integers(0, main.n_fwd)) if sign > 0 else -int(rng.integers(1, main.n_bwd + 1))
            turn = int(rng.choice([0, 0, -1, 1]))
            edge = main.lane_offset(lane)
            lo_d, hi_d, colour = edge - 1.0, edge + 1.0, WHITE
        area = main.strip(lo_d, hi_d, s0, s1)
        if area.is_empty or keep_out.intersects(area) or any(area.intersects(t) for t in taken):
            continue
        taken.append(area.buffer(2.0))
        world.hatched.append((kind, area))
        if kind == "arrow":
            parts = _arrow(main, s1 if sign > 0 else s0, edge, sign, turn)
            quads[WHITE] += parts[:1]
            extra += [(q, WHITE) for q in parts[1:]]
            continue
        wid = _taper(s0, s1, full, min(8.0, span / 3))
        ss = np.arange(s0, s1 + 0.25, 0.5)

        def bounds(s, wid=wid, edge=edge, grow=grow, island=kind == "island"):
            w = wid(s)
            if island:  # centred on the road's centre line
                return edge - w / 2, edge + w / 2
            return np.minimum(edge, edge + grow * w), np.maximum(edge, edge + grow * w)
        if kind == "island":
            for side in (-1, 1):
                quads[colour].append(_quads_along(_xy(main, ss, side * wid(ss) / 2), LINE_W))
            centre_gone.append(main.strip(-full / 2 - 0.05, full / 2 + 0.05, s0, s1))
        else:
            quads[WHITE].append(_quads_along(_xy(main, ss, edge + grow * wid(ss)), LINE_W))
        extra += [(q, colour) for q in _hatch(main, s0, s1, bounds, rng, chevron)]
    if centre_gone:  # the island replaces the centre line along it
        gone = unary_union(centre_gone)
        shapely.prepare(gone)
        paint = []
        for q, colour in world.paint:
            c = q.mean(1)
            if colour == YELLOW:
                q = q[~shapely.contains_xy(gone, c[:, 0], c[:, 1])]
            if len(q):
                paint.append((q, colour))
        world.paint = paint
    for colour, qs in quads.items():
        qs = [q for q in qs if len(q)]
        if qs:
            world.paint.append((np.concatenate(qs), colour))
    world.paint += [(q, c) for q, c in extra if len(q)]
