"""Velodyne HDL-32E ray casting in a simulated world (vectorised numpy).

32 beams from -30.67 to +10.67 deg (1.333 deg apart), ``N_AZIMUTH`` azimuth steps per
revolution. Rays are cast from the sensor pose against the ground (asphalt at z = 0,
everything off the road raised by the curb height, with the curb face in between),
vehicles and buildings (boxes), poles and tree trunks (vertical cylinders) and tree
canopies (spheres). Ground returns thin out at grazing incidence (as on the real sensor,
dense ground coverage ends near 30 m), intensity depends on the material (paint is
brighter than asphalt), ranges get Gaussian noise. Points come back in the SENSOR frame
(nuScenes LIDAR_TOP axes: x right, y forward, z up).
"""
from __future__ import annotations

import numpy as np

from .ground import ASPHALT, BUILDING, CURB, GRASS, MEDIAN, SIDEWALK, GroundMap
from .world import World

N_BEAMS = 32
N_AZIMUTH = 1080
ELEVATIONS_DEG = np.linspace(-30.67, 10.67, N_BEAMS)
MAX_RANGE = 100.0
MIN_RANGE = 1.0
RANGE_SIGMA = 0.02

# object material ids (after the ground ones)
VEHICLE, WALL, POLE, TRUNK, CANOPY, HEDGE = 10, 11, 12, 13, 14, 15
#: mean intensity (0-255 scale, as nuScenes) and spread per material
_INTENSITY = {GRASS: (10, 4), ASPHALT: (6, 2.5), SIDEWALK: (22, 6), MEDIAN: (12, 4), CURB: (28, 8),
              BUILDING: (20, 8), VEHICLE: (18, 12), WALL: (22, 10), POLE: (35, 10), TRUNK: (12, 4),
              CANOPY: (9, 4)}
_PAINT_INTENSITY = 60.0


def sensor_directions() -> np.ndarray:
    """Unit ray directions (N_BEAMS, N_AZIMUTH, 3) in the sensor frame; beam 0 lowest."""
    el = np.deg2rad(ELEVATIONS_DEG)[:, None]
    az = np.linspace(0, 2 * np.pi, N_AZIMUTH, endpoint=False)[None, :]
    return np.stack([np.cos(el) * np.cos(az) * np.ones_like(az), np.cos(el) * np.sin(az),
                     np.sin(el) * np.ones_like(az)], -1)


_DIRS = sensor_directions()


def _col_window(az_col0: float, a_lo: float, a_hi: float) -> np.ndarray:
    """Column indices whose world azimuth lies in [a_lo, a_hi] (radians, a_hi - a_lo < pi)."""
    step = 2 * np.pi / N_AZIMUTH
    c0 = int(np.floor((a_lo - az_col0) / step)) - 2
    c1 = int(np.ceil((a_hi - az_col0) / step)) + 2
    return np.arange(c0, c1 + 1) % N_AZIMUTH


def _az_span(o: np.ndarray, pts: np.ndarray) -> tuple[float, float] | None:
    """Azimuth interval (radians) of points (K, 2) seen from o; None if it contains o."""
    a = np.arctan2(pts[:, 1] - o[1], pts[:, 0] - o[0])
    ref = a[0]
    d = np.angle(np.exp(1j * (a - ref)))
    if d.max() - d.min() > np.pi * 0.95:
        return None
    return ref + d.min(), ref + d.max()


def _ray_box(O, D, box):
    """Entry distances (R,) of rays from O (3,) along D (R, 3) into box [x, y, z0, yaw, l, w, h]."""
    x, y, z0, yaw, l, w, h = box
    c, s = np.cos(yaw), np.sin(yaw)
    ox, oy = O[0] - x, O[1] - y
    lo = np.array([c * ox + s * oy, -s * ox + c * oy, O[2] - z0])
    ld = np.stack([c * D[:, 0] + s * D[:, 1], -s * D[:, 0] + c * D[:, 1], D[:, 2]], 1)
    half = np.array([l / 2, w / 2, h / 2])
    lo[2] -= h / 2
    ld = np.where(np.abs(ld) < 1e-12, 1e-12, ld)
    inv = 1.0 / ld
    t1 = (-half - lo) * inv
    t2 = (half - lo) * inv
    a, b = np.minimum(t1, t2), np.maximum(t1, t2)
    tmin = np.maximum(np.maximum(a[:, 0], a[:, 1]), a[:, 2])
    tmax = np.minimum(np.minimum(b[:, 0], b[:, 1]), b[:, 2])
    hit = (tmax >= tmin) & (tmin > 0)
    return np.where(hit, tmin, np.inf)


def _ray_cylinder(O, D, x, y, r, z0, z1):
    dx, dy = O[0] - x, O[1] - y
    a = D[:, 0] ** 2 + D[:, 1] ** 2
    b = 2 * (dx * D[:, 0] + dy * D[:, 1])
    c = dx * dx + dy * dy - r * r
    disc = b * b - 4 * a * c
    with np.errstate(invalid="ignore", divide="ignore"):
        t = (-b - np.sqrt(disc)) / (2 * a)
    z = O[2] + t * D[:, 2]
    ok = (disc >= 0) & (t > 0) & (z >= z0) & (z <= z1)
    return np.where(ok, t, np.inf)


def _ray_sphere(O, D, c3, r):
    oc = O - c3
    b = D @ oc
    c = oc @ oc - r * r
    disc = b * b - c
    with np.errstate(invalid="ignore"):
        t = -b - np.sqrt(disc)
    return np.where((disc >= 0) & (t > 0), t, np.inf)


def ground_hits(world: World, ground: GroundMap, O: np.ndarray, D: np.ndarray, t01: tuple | None = None):
    """Ray distances, material ids and paint coverage (0-255) of the ground for rays from
    ``O`` (3,) along unit directions ``D`` (..., 3) (scene-local): the road surface (the
    plane z = 0, or the terrain), everything off the road raised by the curb height, the
    curb face in between. Rays that do not hit it within range get inf / -1 / 0. On the
    terrain, ``t01`` may give the rays' crossings of the road-level and the raised surface
    (``Terrain.crossings_grid``) instead of searching them ray by ray."""
    if world.terrain is not None:
        return _terrain_ground_hits(world, ground, O, D, t01=t01)
    h = world.curb_h
    shape = D.shape[:-1]
    tbest = np.full(shape, np.inf)
    mat = np.full(shape, -1, np.int16)
    paint = np.zeros(shape)
    dz = D[..., 2]
    down = dz < -1e-3
    with np.errstate(divide="ignore"):
        t0 = np.where(down, O[2] / -dz, np.inf)
        t1 = np.where(down, (O[2] - h) / -dz, np.inf)
    g = down & (t1 < MAX_RANGE + 5)
    p0 = O[:2] + t0[g][:, None] * D[g][:, :2]
    p1 = O[:2] + t1[g][:, None] * D[g][:, :2]
    m0, c0 = ground.lookup(p0[:, 0], p0[:, 1])
    m1, c1 = ground.lookup(p1[:, 0], p1[:, 1])
    raised1 = m1 != ASPHALT
    raised0 = m0 != ASPHALT
    tg = np.where(raised1, t1[g], np.where(raised0, 0.5 * (t0[g] + t1[g]), t0[g]))
    mg = np.where(raised1, m1, np.where(raised0, CURB, m0))
    cg = np.where(raised1 | raised0, 0, c0).astype(np.float64)
    tbest[g], mat[g], paint[g] = tg, mg, cg
    return tbest, mat, paint


def _terrain_ground_hits(world: World, ground: GroundMap, O: np.ndarray, D: np.ndarray,
                         t_cap: float = MAX_RANGE + 5, t01: tuple | None = None):
    """``ground_hits`` on the terrain: the first crossings of the road-level surface (t0)
    and of the raised one (t1 <= t0) decide as on the flat world. ``t01`` gives them when
    the caller has them (``Terrain.crossings_grid``)."""
    shape = D.shape[:-1]
    Df = D.reshape(-1, 3)
    if t01 is None:
        t0, t1 = world.terrain.first_crossing(O, Df, t_cap, offsets=(0.0, world.curb_h))
    else:
        t0, t1 = (np.where(np.asarray(t) < t_cap, t, np.inf).astype(np.float64).ravel() for t in t01)
    tbest = np.full(len(Df), np.inf)
    mat = np.full(len(Df), -1, np.int16)
    paint = np.zeros(len(Df))
    g1 = np.nonzero(np.isfinite(t1))[0]
    p1 = O[:2] + t1[g1, None] * Df[g1, :2]
    m1, _ = ground.lookup(p1[:, 0], p1[:, 1])
    raised1 = m1 != ASPHALT
    tbest[g1[raised1]], mat[g1[raised1]] = t1[g1[raised1]], m1[raised1]
    g0 = g1[~raised1]
    g0 = g0[np.isfinite(t0[g0])]
    p0 = O[:2] + t0[g0, None] * Df[g0, :2]
    m0, c0 = ground.lookup(p0[:, 0], p0[:, 1])
    raised0 = m0 != ASPHALT
    tbest[g0] = np.where(raised0, 0.5 * (t0[g0] + t1[g0]), t0[g0])
    mat[g0] = np.where(raised0, CURB, m0)
    paint[g0] = np.where(raised0, 0, c0)
    return tbest.reshape(shape), mat.reshape(shape), paint.reshape(shape)


def scene_objects(world: World, O: np.ndarray, t: float, max_range: float = MAX_RANGE) -> list:
    """The solid objects within ``max_range`` m of ``O`` at scene time ``t``:
    [(kind "box" | "cyl" | "sph", parameters, material id)] (see the ``_ray_*`` helpers).
    On the terrain, objects stand on the ground under them (buildings reach 0.6 m into it,
    so that a slope does not show a gap under a wall)."""
    boxes, _ = world.vehicle_boxes(t)
    objs = []

    def near(x, y, r):
        return np.hypot(x - O[0], y - O[1]) - r < max_range

    def boxes_near(bb, m):
        return [("box", row, m) for row in bb[near(bb[:, 0], bb[:, 1], np.hypot(bb[:, 4], bb[:, 5]) / 2)]]

    objs += boxes_near(world.building_boxes(), WALL)
    objs += [("box", row, VEHICLE) for row in boxes]
    objs += boxes_near(world.hedge_boxes(), HEDGE)
    tr = world.trees
    if len(tr):
        keep = near(tr[:, 0], tr[:, 1], tr[:, 4])
        for t_, base in zip(tr[keep], world.object_base(tr[keep, 0], tr[keep, 1])):
            objs.append(("cyl", (t_[0], t_[1], t_[2], base, base + t_[3]), TRUNK))
            objs.append(("sph", (t_[0], t_[1], base + t_[3] + t_[4] * 0.7, t_[4]), CANOPY))
    pl = world.poles
    if len(pl):
        keep = near(pl[:, 0], pl[:, 1], pl[:, 2])
        for p, base in zip(pl[keep], world.object_base(pl[keep, 0], pl[keep, 1])):
            objs.append(("cyl", (p[0], p[1], p[2], base, base + p[3]), POLE))
    return objs


def ray_distances(kind: str, prm, O: np.ndarray, D: np.ndarray) -> np.ndarray:
    """Entry distances (R,) of rays from O along D (R, 3) into one ``scene_objects`` entry."""
    if kind == "box":
        return _ray_box(O, D, prm)
    if kind == "cyl":
        return _ray_cylinder(O, D, *prm)
    return _ray_sphere(O, D, np.array(prm[:3]), prm[3])


def _cast(world: World, ground: GroundMap, O: np.ndarray, D: np.ndarray, t: float):
    """Nearest hits of the sensor rays D (B, A, 3): distances, material ids, paint coverage,
    the index of the object hit (-1: ground or nothing) and the objects."""
    tbest, mat, paint = ground_hits(world, ground, O, D)  # the ground with the curb step
    oid = np.full(tbest.shape, -1, np.int32)
    # --- objects, each tested on the azimuth columns it spans ---
    az_col0 = float(np.arctan2(D[N_BEAMS // 2, 0, 1], D[N_BEAMS // 2, 0, 0]))
    objs = scene_objects(world, O, t)
    for k, (kind, prm, m) in enumerate(objs):
        if kind == "box":
            x, y, _, yaw, l, w, _ = prm
            rad = np.hypot(l, w) / 2
            c, s = np.cos(yaw), np.sin(yaw)
            corners = np.array([[l, w], [-l, w], [-l, -w], [l, -w]]) / 2 @ np.array([[c, s], [-s, c]]) + [x, y]
        else:
            x, y, rad = prm[0], prm[1], (prm[2] if kind == "cyl" else prm[3])
            ang = np.arctan2(y - O[1], x - O[0]) + np.pi / 2
            off = rad * np.array([np.cos(ang), np.sin(ang)])
            corners = np.array([[x, y] + off, [x, y] - off])
        if np.hypot(x - O[0], y - O[1]) - rad > MAX_RANGE:
            continue
        span = _az_span(O, corners)
        cols = np.arange(N_AZIMUTH) if span is None else _col_window(az_col0, *span)
        tt = ray_distances(kind, prm, O, D[:, cols].reshape(-1, 3)).reshape(N_BEAMS, -1)
        cur = tbest[:, cols]
        better = tt < cur
        if better.any():
            bi, ci = np.nonzero(better)
            tbest[bi, cols[ci]] = tt[bi, ci]
            mat[bi, cols[ci]] = m
            paint[bi, cols[ci]] = 0
            oid[bi, cols[ci]] = k
    return tbest, mat, paint, oid, objs


def cast_sweep(world: World, ground: GroundMap, T_world_sensor: np.ndarray, t: float,
               rng: np.random.Generator, physics=None) -> tuple[np.ndarray, dict]:
    """One revolution from the sensor pose ``T_world_sensor`` (4, 4, scene-local) at scene
    time ``t`` s. Returns points (N, 5) float32 [x, y, z, intensity, ring] in the sensor
    frame, and stats {"ground": bool mask (N,) of ground returns}. ``physics``
    (``physics.Physics``; None = version 1) selects the sensor model."""
    if physics is not None and physics.lidar_calibrated:
        return _cast_sweep_v2(world, ground, T_world_sensor, t, rng, physics.ground_graze_width,
                              physics.ground_graze_centre, physics.lidar_intensity_gain, physics.lidar_return_noise,
                              physics.lidar_ground_texture, physics.lidar_ground_texture_m,
                              physics.lidar_side_texture, physics.lidar_side_texture_m,
                              physics.lidar_sidewalk_gain)
    R, O = T_world_sensor[:3, :3], T_world_sensor[:3, 3]
    D = _DIRS @ R.T  # (B, A, 3) world directions
    dz = D[..., 2]
    tbest, mat, paint, _, _ = _cast(world, ground, O, D, t)

    # --- returns: range limits, grazing-angle dropout, intensity, noise ---
    valid = np.isfinite(tbest) & (tbest < MAX_RANGE) & (tbest > MIN_RANGE)
    is_ground = (mat >= 0) & (mat < VEHICLE)
    graze = np.rad2deg(np.arcsin(np.clip(-dz, 0, 1)))  # elevation below the horizon
    graze = graze + np.where(paint > 128, 0.8, 0.0)  # retro-reflective paint returns from further
    p_keep = np.where(is_ground, 1.0 / (1.0 + np.exp(-(graze - 2.8) / 0.35)), 0.97)
    valid &= rng.random(valid.shape) < p_keep
    bi, ai = np.nonzero(valid)
    r = tbest[bi, ai] + rng.normal(0, RANGE_SIGMA, len(bi))
    m = mat[bi, ai]
    mean = np.zeros(len(m))
    sd = np.zeros(len(m))
    for k, (mu, sig) in _INTENSITY.items():
        sel = m == k
        mean[sel], sd[sel] = mu, sig
    pc = paint[bi, ai] / 255.0
    mean = mean * (1 - pc) + _PAINT_INTENSITY * pc
    inten = np.clip(mean + sd * rng.standard_normal(len(m)) * 0.5, 0, 255)
    xyz = r[:, None] * _DIRS[bi, ai]
    pts = np.column_stack([xyz, inten, bi]).astype(np.float32)
    return pts, {"ground": is_ground[bi, ai]}


# --- physics 2 ----------------------------------------------------------------------
#: share of each of the lowest rings' firings that the sensor's own mount and the car's
#: roof stop within 1 m (measured on real LIDAR_TOP files: rings 0-8)
MOUNT_BLOCKED = np.array([0.81, 0.72, 0.60, 0.53, 0.47, 0.44, 0.26, 0.11, 0.03] + [0.0] * (N_BEAMS - 9))
#: diffuse reflectivity (0-1) and intensity median (0-255) per material
_REFLECT = {GRASS: (0.30, 9), ASPHALT: (0.08, 5), SIDEWALK: (0.25, 20), MEDIAN: (0.30, 10), CURB: (0.30, 24),
            BUILDING: (0.25, 20), VEHICLE: (0.12, 10), WALL: (0.25, 24), POLE: (0.30, 30), TRUNK: (0.15, 12),
            CANOPY: (0.35, 30), HEDGE: (0.35, 28)}
_PAINT_MEDIAN = 55.0
#: range (m) at which a surface of reflectivity 0.2 seen head-on is detected half the time;
#: it scales with sqrt(reflectivity x cos(incidence)) (received power ~ rho cos / r^2)
DETECT_R50_M = 50.0
DETECT_SHARPNESS = 4.0
#: share of vehicle / pole returns from retro-reflectors (plates, lamps, signs)
_RETRO = {VEHICLE: 0.03, POLE: 0.12}


def _incidence_cos(objs: list, oid: np.ndarray, O: np.ndarray, D: np.ndarray, tbest: np.ndarray) -> np.ndarray:
    """|cos| of the angle between each object-hitting ray and the surface normal there."""
    out = np.ones(oid.shape)
    for k in np.unique(oid[oid >= 0]):
        sel = oid == k
        kind, prm, _ = objs[k]
        d = D[sel]
        p = O + tbest[sel][:, None] * d
        if kind == "box":
            x, y, z0, yaw, l, w, h = prm
            c, s = np.cos(yaw), np.sin(yaw)
            lx = c * (p[:, 0] - x) + s * (p[:, 1] - y)
            ly = -s * (p[:, 0] - x) + c * (p[:, 1] - y)
            lz = p[:, 2] - (z0 + h / 2)
            rel = np.abs(np.stack([lx / (l / 2), ly / (w / 2), lz / (h / 2)], 1))
            ax = np.argmax(rel, 1)
            ld = np.stack([c * d[:, 0] + s * d[:, 1], -s * d[:, 0] + c * d[:, 1], d[:, 2]], 1)
            out[sel] = np.abs(ld[np.arange(len(ld)), ax])
        elif kind == "cyl":
            n = np.stack([p[:, 0] - prm[0], p[:, 1] - prm[1]], 1)
            n /= np.linalg.norm(n, axis=1, keepdims=True) + 1e-12
            out[sel] = np.abs(n[:, 0] * d[:, 0] + n[:, 1] * d[:, 1])
        else:
            n = p - np.asarray(prm[:3])
            n /= np.linalg.norm(n, axis=1, keepdims=True) + 1e-12
            out[sel] = np.abs(np.einsum("ij,ij->i", n, d))
    return out


def ground_texture(seed: int, x: np.ndarray, y: np.ndarray, lattice_m: float) -> np.ndarray:
    """A unit-normal field over the world's ground, fixed by ``seed``: independent normal
    values on the nodes of a ``lattice_m`` grid (from a hash of the node and the seed, so no
    state and the same value in every sweep and frame), bilinear between them."""
    u, v = np.asarray(x, np.float64) / lattice_m, np.asarray(y, np.float64) / lattice_m
    i0, j0 = np.floor(u).astype(np.int64), np.floor(v).astype(np.int64)
    fu, fv = u - i0, v - j0

    def node(i, j):
        with np.errstate(over="ignore"):
            h = (i.astype(np.uint64) * np.uint64(0x9E3779B97F4A7C15)) ^ (j.astype(np.uint64) * np.uint64(0xC2B2AE3D27D4EB4F))
            h ^= np.uint64(int(seed) * 0x165667B1 % 2 ** 64)
            for shift, mul in ((30, 0xBF58476D1CE4E5B9), (27, 0x94D049BB133111EB)):  # splitmix64's finaliser
                h = (h ^ (h >> np.uint64(shift))) * np.uint64(mul)
            h ^= h >> np.uint64(31)
        a = ((h >> np.uint64(11)).astype(np.float64) + 0.5) / 2.0 ** 53  # (0, 1)
        b = ((h & np.uint64(0x1FFFFF)).astype(np.float64) + 0.5) / 2.0 ** 21
        return np.sqrt(-2 * np.log(a)) * np.cos(2 * np.pi * b)  # Box-Muller

    return (node(i0, j0) * (1 - fu) * (1 - fv) + node(i0 + 1, j0) * fu * (1 - fv)
            + node(i0, j0 + 1) * (1 - fu) * fv + node(i0 + 1, j0 + 1) * fu * fv)


def _cast_sweep_v2(world: World, ground: GroundMap, T_world_sensor: np.ndarray, t: float,
                   rng: np.random.Generator, graze_width: float, graze_centre: float,
                   intensity_gain: float = 1.0, return_noise: float = 0.55, texture: float = 0.0,
                   texture_m: float = 1.0, side_texture: float = 0.0, side_texture_m: float = 6.0,
                   sidewalk_gain: float = 1.0) -> tuple[np.ndarray, dict]:
    """``cast_sweep`` with the physics-2 sensor: every firing stored (no-returns and mount
    hits as points within 1 m, as real files hold them), detection by reflectivity,
    incidence and range, integer intensities with retro-reflectors (``intensity_gain``
    scales the diffuse returns' intensities, not the retro-reflectors'). Each return's
    intensity has its own log-normal noise (``return_noise``); ground returns also take
    ``ground_texture``'s factor exp(``texture`` f) where they land (physics 11); returns from
    the ground off the carriageway another, exp(``side_texture`` f2) on a ``side_texture_m``
    lattice, and the sidewalks' median scales by ``sidewalk_gain`` (physics 13)."""
    R, O = T_world_sensor[:3, :3], T_world_sensor[:3, 3]
    D = _DIRS @ R.T
    tbest, mat, paint, oid, objs = _cast(world, ground, O, D, t)
    valid = np.isfinite(tbest) & (tbest < MAX_RANGE) & (tbest > MIN_RANGE)
    is_ground = (mat >= 0) & (mat < VEHICLE)
    # ground: grazing angle to the local surface (terrain normal), as on the flat world
    cos_g = np.clip(-D[..., 2], 0, 1)
    if world.terrain is not None and is_ground.any():
        gi = np.nonzero(is_ground & valid)
        p = O + tbest[gi][:, None] * D[gi]
        gx, gy = world.terrain.gradient(p[:, 0], p[:, 1])
        n = np.stack([-gx, -gy, np.ones_like(gx)], 1)
        n /= np.linalg.norm(n, axis=1, keepdims=True)
        cos_g[gi] = np.clip(-np.einsum("ij,ij->i", n, D[gi]), 0, 1)
    graze = np.rad2deg(np.arcsin(cos_g)) + np.where(paint > 128, 0.8, 0.0)
    p_ground = 1.0 / (1.0 + np.exp(-(graze - graze_centre) / graze_width))
    # objects: received power ~ reflectivity x cos(incidence) / range^2
    rho = np.zeros(tbest.shape)
    for k, (r_, _) in _REFLECT.items():
        rho[mat == k] = r_
    cos_o = _incidence_cos(objs, oid, O, D, tbest)
    r50 = DETECT_R50_M * np.sqrt(np.maximum(rho * cos_o, 1e-4) / 0.2)
    with np.errstate(over="ignore"):
        p_obj = 0.97 / (1.0 + (np.where(np.isfinite(tbest), tbest, 1e6) / r50) ** DETECT_SHARPNESS)
    valid &= rng.random(valid.shape) < np.where(is_ground, p_ground, p_obj)
    blocked = _MOUNT
    valid &= ~blocked
    # returns
    bi, ai = np.nonzero(valid)
    r = tbest[bi, ai] + rng.normal(0, RANGE_SIGMA, len(bi))
    m = mat[bi, ai]
    med = np.zeros(len(m))
    for k, (_, mu) in _REFLECT.items():
        med[m == k] = mu * (sidewalk_gain if k == SIDEWALK else 1.0)
    pc = paint[bi, ai] / 255.0
    med = med * (1 - pc) + _PAINT_MEDIAN * pc
    cosi = np.where(is_ground[bi, ai], cos_g[bi, ai] ** 0.15, 0.55 + 0.45 * cos_o[bi, ai])
    inten = med * cosi * np.exp(rng.normal(0.0, return_noise, len(m))) * intensity_gain  # (x 1.0 is exact)
    if texture > 0 or side_texture > 0:  # no draws from rng: older versions stay bit for bit
        g = np.nonzero(is_ground[bi, ai])[0]
        hit = O + tbest[bi[g], ai[g]][:, None] * D[bi[g], ai[g]]
        if texture > 0:
            inten[g] *= np.exp(texture * ground_texture(world.seed, hit[:, 0], hit[:, 1], texture_m))
        if side_texture > 0:  # its own field (another seed), off the road and the paint only
            s = (m[g] != ASPHALT) & (pc[g] < 0.5)
            inten[g[s]] *= np.exp(side_texture * ground_texture(world.seed + 7919, hit[s, 0], hit[s, 1],
                                                                side_texture_m))
    for k, share in _RETRO.items():
        sel = np.nonzero((m == k) & (rng.random(len(m)) < share))[0]
        inten[sel] = rng.uniform(120.0, 255.0, len(sel))
    inten = np.clip(np.round(inten), 0, 255)
    xyz = r[:, None] * _DIRS[bi, ai]
    # mount hits and no-returns: stored within 1 m of the sensor, as in real files
    nb, na = np.nonzero(~valid)
    near_r = np.where(blocked[nb, na], rng.uniform(0.5, 0.85, len(nb)), rng.uniform(0.06, 0.45, len(nb)))
    near_i = np.where(blocked[nb, na], rng.integers(1, 5, len(nb)),
                      np.clip(np.round(np.exp(rng.normal(np.log(6.0), 1.1, len(nb)))), 0, 255))
    pts = np.concatenate([
        np.column_stack([xyz, inten, bi]),
        np.column_stack([near_r[:, None] * _DIRS[nb, na], near_i, nb]),
    ]).astype(np.float32)
    ground_mask = np.concatenate([is_ground[bi, ai], np.zeros(len(nb), bool)])
    order = np.argsort(np.concatenate([bi * N_AZIMUTH + ai, nb * N_AZIMUTH + na]), kind="stable")
    return pts[order], {"ground": ground_mask[order]}


def _mount_mask() -> np.ndarray:
    """(B, A) firings stopped by the mount: the lowest rings over a sector behind the sensor."""
    az = np.linspace(0, 2 * np.pi, N_AZIMUTH, endpoint=False)[None, :]
    behind = np.abs(np.angle(np.exp(1j * (az + np.pi / 2)))) / np.pi  # 0 behind (-y), 1 in front
    return behind < MOUNT_BLOCKED[:, None]


_MOUNT = _mount_mask()  # fixed hardware: the same firings every sweep
