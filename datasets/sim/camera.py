"""Camera rendering of a simulated world (pinhole, OpenCV axes, RGB uint8).

The ground is drawn by warping top-down rasters (near / mid / far tiers, finer near the
camera) through the ground-plane homography with 3x vertical supersampling; vertical
objects (buildings, vehicles, poles, trees) are drawn as shaded polygons in depth order
(painter's algorithm) after clipping at the near plane; then sky, haze that lowers far
contrast, exposure, optical blur and sensor noise. Markings stay faintly visible to 90 m.
"""
from __future__ import annotations

from dataclasses import dataclass

import cv2
import numpy as np
import shapely

from .ground import ASPHALT, BUILDING, CURB, GRASS, MEDIAN, SIDEWALK, draw_ground
from .shapes import building_corners
from .world import World

_SS = 2  # vertical supersampling of the ground
#: ground tiers: (forward from, forward to, half width, metres per pixel forward, lateral);
#: far tiers are coarse along the view (one image row covers metres there) but keep ~4 cm
#: laterally so that 15 cm lines stay visible at 90 m
_TIERS = ((0.5, 24.0, 16.0, 0.02, 0.02), (20.0, 62.0, 42.0, 0.08, 0.04), (58.0, 132.0, 88.0, 0.2, 0.045),
          (128.0, 260.0, 170.0, 0.4, 0.3))


@dataclass
class Look:
    """Lighting / weather of a scene (colours linear RGB in [0, 1])."""

    name: str
    sky_top: np.ndarray
    sky_horizon: np.ndarray
    haze: np.ndarray
    visibility: float  # metres: haze factor 1 - exp(-d / visibility)
    sun_dir: np.ndarray  # unit vector towards the sun (scene-local)
    sun: float  # direct light strength
    ambient: float
    exposure: float
    noise: float  # sensor noise sigma (0-255 units)


def make_look(weather: str, rng: np.random.Generator) -> Look:
    """A lighting preset ("clear", "overcast", "dusk") with random variation."""
    az = rng.uniform(-np.pi, np.pi)
    el = {"clear": rng.uniform(25, 65), "overcast": 50.0, "dusk": rng.uniform(3, 12)}[weather]
    el = np.deg2rad(el)
    sun_dir = np.array([np.cos(el) * np.cos(az), np.cos(el) * np.sin(az), np.sin(el)])
    j = lambda: rng.uniform(0.92, 1.08, 3)  # noqa: E731
    if weather == "clear":
        return Look("clear", np.array([0.30, 0.50, 0.85]) * j(), np.array([0.72, 0.80, 0.90]) * j(),
                    np.array([0.75, 0.80, 0.86]), rng.uniform(350, 700), sun_dir, 0.65, 0.55,
                    rng.uniform(0.9, 1.1), rng.uniform(1.5, 3.0))
    if weather == "overcast":
        return Look("overcast", np.array([0.62, 0.64, 0.67]) * j(), np.array([0.78, 0.79, 0.80]) * j(),
                    np.array([0.74, 0.75, 0.77]), rng.uniform(220, 400), sun_dir, 0.15, 0.85,
                    rng.uniform(0.85, 1.0), rng.uniform(2.0, 3.5))
    if weather == "dusk":
        return Look("dusk", np.array([0.20, 0.22, 0.42]) * j(), np.array([0.95, 0.60, 0.38]) * j(),
                    np.array([0.62, 0.50, 0.45]), rng.uniform(260, 500), sun_dir, 0.45, 0.40,
                    rng.uniform(0.6, 0.8), rng.uniform(3.0, 5.0))
    raise ValueError(weather)


# albedo (RGB) of the ground materials
_ALBEDO = np.zeros((8, 3), np.float32)
_ALBEDO[GRASS] = (0.20, 0.30, 0.12)
_ALBEDO[ASPHALT] = (0.25, 0.25, 0.26)
_ALBEDO[SIDEWALK] = (0.55, 0.54, 0.51)
_ALBEDO[MEDIAN] = (0.24, 0.34, 0.14)
_ALBEDO[CURB] = (0.66, 0.66, 0.63)
_ALBEDO[BUILDING] = (0.4, 0.4, 0.4)
_WHITE = np.array([0.86, 0.86, 0.84], np.float32)
_YELLOW = np.array([0.86, 0.66, 0.16], np.float32)
# physics 2: lighter, more uniform asphalt and dirtier paint (calibrated on real CAM_FRONT)
_ALBEDO_ISP = _ALBEDO.copy()
_ALBEDO_ISP[ASPHALT] = (0.40, 0.40, 0.41)
_WHITE_ISP = np.array([0.58, 0.58, 0.57], np.float32)
_YELLOW_ISP = np.array([0.62, 0.5, 0.22], np.float32)


class TextureMap:
    """Scene-wide low-frequency albedo variation and paint wear, in scene-local metres
    (so the texture stays put on the ground from frame to frame)."""

    def __init__(self, world: World, rng: np.random.Generator, res: float = 0.25):
        x0, y0, x1, y1 = world.bounds
        m = 20.0
        self.x0, self.y1, self.res = x0 - m, y1 + m, res
        W = int(np.ceil((x1 - x0 + 2 * m) / res))
        H = int(np.ceil((y1 - y0 + 2 * m) / res))
        coarse = cv2.GaussianBlur(rng.standard_normal((H, W)).astype(np.float32), (0, 0), 10)
        mid = cv2.GaussianBlur(rng.standard_normal((H, W)).astype(np.float32), (0, 0), 2)
        fine = cv2.GaussianBlur(rng.standard_normal((H, W)).astype(np.float32), (0, 0), 0.8)
        albedo = 1.0 + 2.2 * coarse / (coarse.std() + 1e-6) * 0.06 + mid / (mid.std() + 1e-6) * 0.05
        wear = np.clip(0.6 + 0.9 * (fine / (fine.std() + 1e-6) * 0.35 + mid / (mid.std() + 1e-6) * 0.4), 0.05, 1.0)
        self.A = np.array([[1 / res, 0, -self.x0 / res], [0, -1 / res, self.y1 / res]])
        albedo = albedo.astype(np.float32)
        self._stains(world, rng, albedo)
        self.img = np.dstack([albedo, wear]).astype(np.float32)

    def _stains(self, world: World, rng: np.random.Generator, albedo: np.ndarray) -> None:
        """Darker wheel paths along the lanes and a few repaired (darker) asphalt patches:
        long stripes and edges that are not markings, as on real roads."""
        stain = np.zeros(albedo.shape, np.float32)
        for ln in world.lanes:
            c = ln["center"]
            d = np.diff(c, axis=0)
            n = np.stack([-d[:, 1], d[:, 0]], 1) / (np.linalg.norm(d, axis=1, keepdims=True) + 1e-9)
            n = np.vstack([n, n[-1:]])
            for side in (-0.85, 0.85):
                pts = (c + side * n) @ self.A[:, :2].T + self.A[:, 2]
                cv2.polylines(stain, [np.round(pts * 8).astype(np.int32)], False, float(rng.uniform(0.05, 0.1)),
                              max(int(round(0.55 / self.res)), 1), cv2.LINE_AA, 3)
        for poly, _ in world.road_segments:
            for _ in range(int(rng.integers(0, 3))):
                p = poly.representative_point() if rng.random() < 0.3 else None
                x0, y0, x1, y1 = poly.bounds
                cx, cy = (p.x, p.y) if p is not None else (rng.uniform(x0, x1), rng.uniform(y0, y1))
                if not poly.contains(shapely.Point(cx, cy)):
                    continue
                w_, l_, a = rng.uniform(1.5, 4), rng.uniform(2, 10), rng.uniform(0, np.pi)
                box = cv2.boxPoints(((0.0, 0.0), (l_, w_), np.rad2deg(a))) + [cx, cy]
                cv2.fillPoly(stain, [np.round((box @ self.A[:, :2].T + self.A[:, 2]) * 8).astype(np.int32)],
                             float(rng.uniform(-0.08, 0.15)), cv2.LINE_AA, 3)
        albedo *= 1.0 - cv2.GaussianBlur(stain, (0, 0), 0.8)


def _ground_homography(K: np.ndarray, T_cam_world: np.ndarray) -> np.ndarray:
    """3x3 map from scene-local ground points (x, y, 1) at z = 0 to image pixels."""
    R, t = T_cam_world[:3, :3], T_cam_world[:3, 3]
    return K @ np.column_stack([R[:, 0], R[:, 1], t])


def _clip_near(P: np.ndarray, z0: float = 0.3) -> np.ndarray:
    """Clip a convex polygon (K, 3) in camera coordinates to z >= z0."""
    out = []
    n = len(P)
    for i in range(n):
        a, b = P[i], P[(i + 1) % n]
        ina, inb = a[2] >= z0, b[2] >= z0
        if ina:
            out.append(a)
        if ina != inb:
            s = (z0 - a[2]) / (b[2] - a[2])
            out.append(a + s * (b - a))
    return np.asarray(out)


_BOX_FACES = ((0, 1, 2, 3), (4, 5, 6, 7), (0, 1, 5, 4), (1, 2, 6, 5), (2, 3, 7, 6), (3, 0, 4, 7))


def box_corners3(b: np.ndarray) -> np.ndarray:
    """Corners (8, 3) of a box [x, y, z0, yaw, l, w, h]: bottom 0-3, top 4-7."""
    xy = building_corners(np.array([[b[0], b[1], b[3], b[4], b[5]]]))[0]
    bot = np.column_stack([xy, np.full(4, b[2])])
    top = np.column_stack([xy, np.full(4, b[2] + b[6])])
    return np.vstack([bot, top])


def render_camera(world: World, look: Look, K: np.ndarray, T_world_cam: np.ndarray, t: float,
                  rng: np.random.Generator, tex: TextureMap, size: tuple[int, int] = (1600, 900),
                  physics=None) -> np.ndarray:
    """Render the camera with pose ``T_world_cam`` (camera OpenCV axes -> scene-local) at
    scene time ``t`` s. Returns an (H, W, 3) uint8 RGB image. ``physics``
    (``physics.Physics``; None = version 1) selects the ground (plane or terrain) and the
    camera's processing. Painted in layers: sky, ground, vertical objects far to near,
    then the exposure, optics and noise."""
    isp = physics is not None and physics.camera_isp
    W, H = size
    T_cw = np.linalg.inv(T_world_cam)
    # per-pixel ray directions (world) are linear in (u, v): d = M @ (u, v, 1)
    M = (T_world_cam[:3, :3] @ np.linalg.inv(K)).astype(np.float32)
    img, dzc = _sky(look, M, W, H)
    if world.terrain is not None:
        _terrain_ground(world, look, K, T_world_cam, t, tex, img, isp,
                        curb_scale=physics.curb_albedo_scale if physics is not None else 1.0)
    else:
        rows_ground = np.nonzero((cv2.resize(dzc, (W, H), interpolation=cv2.INTER_LINEAR) < -1e-4).any(1))[0]
        if len(rows_ground):
            _flat_ground(world, look, K, T_world_cam, t, tex, img, M, int(rows_ground[0]))
    prims, canopies = _vertical_objects(world, look, K, T_cw, t, (W, H), physics)
    _draw_objects(img, prims, canopies, look, K, (W, H), rng)
    return _expose(img, look, rng, physics if isp else None)


def _sky(look: Look, M: np.ndarray, W: int, H: int) -> tuple[np.ndarray, np.ndarray]:
    """The sky over the whole image, coloured on a coarse grid (it is smooth) and resized;
    also the coarse grid's upward ray component (< 0 where a ray meets the ground)."""
    dxc, dyc, dzc = rays_coarse(M, W, H)
    el = dzc / np.sqrt(dxc * dxc + dyc * dyc + dzc * dzc)  # > 0 looking up
    sk = (np.clip(el / 0.35, 0, 1) ** 0.7)[..., None]
    sky = look.sky_horizon.astype(np.float32) * (1 - sk) + look.sky_top.astype(np.float32) * sk
    return cv2.resize(sky, (W, H), interpolation=cv2.INTER_LINEAR), dzc


def _flat_ground(world: World, look: Look, K: np.ndarray, T_world_cam: np.ndarray, t: float, tex: TextureMap,
                 img: np.ndarray, M: np.ndarray, first_row: int) -> None:
    """The flat ground (version 1 worlds) painted into ``img`` from image row ``first_row``
    (the first that sees it) down: the materials and the paint of each distance tier warped
    onto supersampled rows, textured, lit, averaged and hazed."""
    H, W = img.shape[:2]
    T_cw = np.linalg.inv(T_world_cam)
    cam = T_world_cam[:3, 3]
    Rwc = T_world_cam[:3, :3]
    us = np.arange(W, dtype=np.float32) + 0.5
    v0 = max(first_row - 8, 0)
    # ground distance per pixel at 1x (for haze and the ground mask)
    vs1 = np.arange(v0, H, dtype=np.float32) + 0.5
    dx, dy, dz = (M[i, 0] * us[None, :] + M[i, 1] * vs1[:, None] + M[i, 2] for i in range(3))
    with np.errstate(divide="ignore", invalid="ignore"):
        tg = np.where(dz < -1e-6, np.float32(cam[2]) / -dz, np.inf).astype(np.float32)
    dist = tg * np.sqrt(dx * dx + dy * dy + dz * dz)
    fwd = Rwc[:, 2].copy()
    fwd[2] = 0
    fwd /= np.linalg.norm(fwd) + 1e-12
    left = np.array([-fwd[1], fwd[0], 0.0])
    # forward ground distance of each supersampled row (centre column)
    vs = v0 + (np.arange((H - v0) * _SS, dtype=np.float32) + 0.5) / _SS
    c = W // 2
    dcol = M @ np.stack([np.full_like(vs, c + 0.5), vs, np.ones_like(vs)])
    with np.errstate(divide="ignore", invalid="ignore"):
        tcol = np.where(dcol[2] < -1e-6, cam[2] / -dcol[2], np.inf)
    f_row = tcol * (dcol[0] * fwd[0] + dcol[1] * fwd[1])
    Hg = _ground_homography(K, T_cw)
    S = np.array([[1.0, 0, 0], [0, _SS, -v0 * _SS], [0, 0, 1]])  # image px -> band px
    Hs = len(vs)
    mat = np.full((Hs, W), GRASS, np.uint8)
    paint = np.zeros((Hs, W, 3), np.uint8)  # white, yellow, shadow coverage
    shadows = shadow_polygons(world, look, t, cam[:2])
    lo_f = _TIERS[0][0]
    for k, (f0, f1, hw, res, res_l) in enumerate(_TIERS):
        hi_f = f1 - 2.0 if k < len(_TIERS) - 1 else f1
        band = np.nonzero(np.isfinite(f_row) & (f_row >= lo_f) & (f_row < hi_f))[0]
        lo_f = hi_f
        if not len(band):
            continue
        r0, r1 = int(band[0]), int(band[-1]) + 1
        A, m_r, w_r, y_r, s_r = _tier_rasters(world, (f0, f1, hw, res, res_l), cam, fwd, left, shadows)
        Hk = np.array([[1.0, 0, 0], [0, 1, -r0], [0, 0, 1]]) @ S @ Hg @ np.linalg.inv(np.vstack([A, [0, 0, 1]]))
        mat[r0:r1] = cv2.warpPerspective(m_r, Hk, (W, r1 - r0), flags=cv2.INTER_NEAREST, borderValue=GRASS)
        paint[r0:r1] = cv2.warpPerspective(np.dstack([w_r, y_r, s_r]), Hk, (W, r1 - r0), flags=cv2.INTER_LINEAR)
    Ht = S @ Hg @ np.linalg.inv(np.vstack([tex.A, [0, 0, 1]]))
    tw = cv2.warpPerspective(tex.img, Ht, (W, Hs), flags=cv2.INTER_LINEAR, borderValue=(1.0, 1.0, 0))
    lut = _ALBEDO.copy()
    if not world.median_grass:
        lut[MEDIAN] = _ALBEDO[SIDEWALK] * 0.9
    light = look.ambient + look.sun * max(look.sun_dir[2], 0.0)
    col = lut[np.minimum(mat, 7)] * (tw[..., :1] * np.float32(light))
    # paint only where there is some (a few per cent of the pixels)
    _blend_paint(col, paint, tw, look, light, _WHITE, _YELLOW)
    col = col.reshape(H - v0, _SS, W, 3).mean(1)
    hz = (1.0 - np.exp(-np.minimum(dist, 1e6) / np.float32(look.visibility)))[..., None]
    col += (look.haze.astype(np.float32) - col) * hz
    isg = np.isfinite(tg)[..., None]
    img[v0:] = np.where(isg, col, img[v0:])


def _vehicle_parts(vb: np.ndarray, vc: np.ndarray, physics) -> tuple[list, list, list]:
    """Each vehicle as boxes (dark underbody, body, cab; lamps with the vehicle_lights
    physics): the boxes, colours and kinds groups."""
    clear = 0.32  # ground clearance; the dark box below stands for wheels and shadow
    under = vb.copy()
    under[:, 4] *= 0.84
    under[:, 5] *= 0.94
    under[:, 6] = clear + 0.02
    lower = vb.copy()
    lower[:, 2] = vb[:, 2] + clear
    lower[:, 6] = vb[:, 6] * 0.58 - clear
    cab = vb.copy()
    cab[:, 2] = vb[:, 2] + vb[:, 6] * 0.58
    cab[:, 6] = vb[:, 6] * 0.42
    cab[:, 4] = vb[:, 4] * 0.62
    cab[:, 5] = vb[:, 5] * 0.9
    groups = [under, lower, cab]
    cols = [np.full_like(vc, 22.0), vc, vc * 0.3 + 18]
    kinds = [np.zeros(len(vb))] * 3
    if physics is not None and physics.vehicle_lights:
        lb, lc, lit = vehicle_lights(vb, clear)
        groups.append(lb)
        cols.append(lc)
        kinds.append(np.where(lit, 2, 0))  # lamps (kind 2) are lit, not shaded by the sun
    return groups, cols, kinds


def _vertical_objects(world: World, look: Look, K: np.ndarray, T_cw: np.ndarray, t: float, size: tuple[int, int],
                      physics) -> tuple[list, list]:
    """The shaded box faces of buildings, hedges, vehicles, poles and tree trunks (depth,
    polygon (K, 3) camera coords, colour 0-1, kind: 0 plain, 1 building, 2 lamp) and the
    tree canopies in front of the camera (depth, centre in camera coords, radius)."""
    sun_cam = T_cw[:3, :3] @ look.sun_dir
    groups, cols, kinds = [], [], []
    if len(world.buildings):
        groups.append(world.building_boxes())
        cols.append(world.building_colors)
        kinds.append(np.full(len(world.buildings), 1))
    if len(world.hedges):
        groups.append(world.hedge_boxes())
        cols.append(np.tile([34.0, 58.0, 26.0], (len(world.hedges), 1)))
        kinds.append(np.zeros(len(world.hedges)))
    vb, vc = world.vehicle_boxes(t)
    if len(vb):
        g, c, k = _vehicle_parts(vb, vc, physics)
        groups += g
        cols += c
        kinds += k
    if len(world.poles):
        pl = world.poles
        base = world.object_base(pl[:, 0], pl[:, 1])
        groups.append(np.column_stack([pl[:, 0], pl[:, 1], base, np.zeros(len(pl)), 2 * pl[:, 2], 2 * pl[:, 2],
                                       pl[:, 3]]))
        cols.append(np.tile([120.0, 120.0, 118.0], (len(pl), 1)))
        kinds.append(np.zeros(len(pl)))
    tr = world.trees
    tb = world.object_base(tr[:, 0], tr[:, 1])  # where the trunks stand
    if len(tr):
        groups.append(np.column_stack([tr[:, 0], tr[:, 1], tb, np.zeros(len(tr)), 2 * tr[:, 2],
                                       2 * tr[:, 2], tr[:, 3] + tr[:, 4] * 0.3]))
        cols.append(np.tile([80.0, 60.0, 45.0], (len(tr), 1)))
        kinds.append(np.zeros(len(tr)))
    prims = []
    if groups:
        prims = _box_faces(np.vstack(groups), np.vstack(cols), np.concatenate(kinds), T_cw, K, size, look, sun_cam)
    canopies = []
    if len(tr):
        c3 = np.column_stack([tr[:, 0], tr[:, 1], tb + tr[:, 3] + tr[:, 4] * 0.7])
        cc = c3 @ T_cw[:3, :3].T + T_cw[:3, 3]
        for c_, r_ in zip(cc[cc[:, 2] > tr[:, 4] + 0.3], tr[cc[:, 2] > tr[:, 4] + 0.3, 4]):
            canopies.append((float(np.linalg.norm(c_)) - 0.6 * r_, c_, r_))
    return prims, canopies


def _draw_objects(img: np.ndarray, prims: list, canopies: list, look: Look, K: np.ndarray, size: tuple[int, int],
                  rng: np.random.Generator) -> None:
    """The faces (buildings with windows) and canopies drawn into ``img`` far to near, hazed
    with their distance; each canopy drawn takes a random shade from ``rng``."""
    W, H = size
    order = sorted([(p[0], 0, i) for i, p in enumerate(prims)] + [(c[0], 1, i) for i, c in enumerate(canopies)],
                   reverse=True)
    sh = 3
    for d, kind, i in order:
        hz = 1.0 - np.exp(-d / look.visibility)
        if kind == 0:
            _, P0, color, kind_ = prims[i]
            P = _clip_near(P0)
            if len(P) < 3:
                continue
            uv = (P @ K.T)
            uv = uv[:, :2] / uv[:, 2:3]
            if np.abs(uv).max() > 1e5:
                continue
            color = color * (1 - hz) + look.haze * hz
            cv2.fillPoly(img, [np.round(uv * (1 << sh)).astype(np.int32)], color.tolist(), cv2.LINE_AA, sh)
            if kind_ == 1 and d < 160 and len(P) == 4 and (P0[:, 2] > 0.3).all():  # buildings: windows
                win = _windows(P0, K)
                if win is not None:
                    glass = (0.25 * look.sky_horizon + 0.08) * (1 - hz) + look.haze * hz
                    cv2.fillPoly(img, list(np.round(win * (1 << sh)).astype(np.int32)), glass.tolist(),
                                 cv2.LINE_AA, sh)
        else:
            _, cc, r = canopies[i]
            uv = K @ cc
            u, v = uv[0] / uv[2], uv[1] / uv[2]
            rad = K[0, 0] * r / cc[2]
            if -rad < u < W + rad and -rad < v < H + rad:
                g = np.array([0.12, 0.24, 0.08]) * (look.ambient + 0.6 * look.sun) * rng.uniform(0.85, 1.15)
                g = g * (1 - hz) + look.haze * hz
                cv2.ellipse(img, (int(u * 8), int(v * 8)), (int(rad * 8), int(rad * 8 * 0.9)), 0, 0, 360,
                            g.tolist(), -1, cv2.LINE_AA, 3)


def _expose(img: np.ndarray, look: Look, rng: np.random.Generator, isp_physics=None) -> np.ndarray:
    """Exposure (with auto-exposure jitter), vignette, then the camera's processing
    (``isp_physics``: the physics whose ISP runs) or the version-1 gamma, blur and noise."""
    H, W = img.shape[:2]
    img *= (look.exposure * rng.uniform(0.97, 1.03) * _vignette(W, H))[..., None]  # auto-exposure jitter
    if isp_physics is not None:
        p = isp_physics
        return _process(img, look, rng, p.isp_sharpen, p.isp_sharpen_sigma, p.isp_noise_scale, p.isp_saturation)
    img8 = cv2.LUT(np.clip(img * 255.0 + 0.5, 0, 255).astype(np.uint8), _GAMMA)
    img8 = cv2.GaussianBlur(img8, (0, 0), 0.7)
    bank = _noise_bank()
    oy, ox = rng.integers(0, 64, 2)
    noisy = img8.astype(np.float32) + bank[oy:oy + H, ox:ox + W] * np.float32(look.noise)
    return np.clip(noisy, 0, 255).astype(np.uint8)


def _tier_rasters(world: World, tier: tuple, cam: np.ndarray, fwd: np.ndarray, left: np.ndarray, shadows: list):
    """One ground tier's top-down rasters around the camera: (affine A world -> raster,
    material, white paint, yellow paint, shadow coverage)."""
    f0, f1, hw, res, res_l = tier
    A = np.zeros((2, 3))
    A[0, :2] = -left[:2] / res_l
    A[1, :2] = -fwd[:2] / res
    A[0, 2] = hw / res_l - A[0, :2] @ cam[:2]
    A[1, 2] = f1 / res - A[1, :2] @ cam[:2]
    shape = (int(round((f1 - f0) / res)), int(round(2 * hw / res_l)))
    m_r, w_r, y_r = draw_ground(world, A, shape)
    s_r = np.zeros(shape, np.uint8)
    if shadows:
        cv2.fillPoly(s_r, [np.round((q @ A[:, :2].T + A[:, 2]) * 8).astype(np.int32) for q in shadows],
                     255, cv2.LINE_AA, 3)
    return A, m_r, w_r, y_r, s_r


def _blend_paint(col: np.ndarray, paint: np.ndarray, tw: np.ndarray, look: Look, light: float, white: np.ndarray,
                 yellow: np.ndarray, wear_power: float | None = None) -> None:
    """Lay the paint (white, yellow coverage, worn by the texture's wear, raised to
    ``wear_power`` if given) and the cast shadows onto the ground colours ``col`` in place;
    only where there is some (a few per cent of the pixels)."""
    py, px = np.nonzero(paint.max(2) > 0)
    if not len(py):
        return
    wear = tw[py, px, 1:2] if wear_power is None else tw[py, px, 1:2] ** wear_power
    pw = paint[py, px, :2].astype(np.float32) * (wear / 255.0)
    cp = col[py, px]
    cp += (white * np.float32(light) - cp) * pw[:, :1]
    cp += (yellow * np.float32(light) - cp) * pw[:, 1:2]
    # cast shadows: only the ambient part of the light reaches the ground there
    dark = 1.0 - (1.0 - look.ambient / light) * (paint[py, px, 2:3].astype(np.float32) / 255.0)
    col[py, px] = cp * dark


def _terrain_ground(world: World, look: Look, K: np.ndarray, T_world_cam: np.ndarray, t: float, tex: TextureMap,
                    img: np.ndarray, isp: bool, step: int = 8, curb_scale: float = 1.0) -> None:
    """Draw the ground on the terrain into ``img`` (H, W, 3 linear RGB) in place.

    Each supersampled row's rays meet the terrain (``Terrain.first_crossing``) on a column
    grid every ``step`` px, interpolated to every pixel; the tier rasters and the texture
    are then sampled there (``cv2.remap``) instead of through one ground homography. Rays
    that meet no ground within 300 m keep the sky (a crest hides what lies behind it)."""
    H, W = img.shape[:2]
    cam = T_world_cam[:3, 3]
    Rwc = T_world_cam[:3, :3]
    M = Rwc @ np.linalg.inv(K)
    # rows that can see ground: up to 4 degrees above the horizon (uphill roads)
    vv = np.arange(H) + 0.5
    dcen = M @ np.stack([np.full(H, W / 2), vv, np.ones(H)])
    el = dcen[2] / np.linalg.norm(dcen, axis=0)
    cand = np.nonzero(el < np.sin(np.deg2rad(4.0)))[0]
    if not len(cand):
        return
    v0 = max(int(cand[0]) - 4, 0)
    vs = v0 + (np.arange((H - v0) * _SS) + 0.5) / _SS
    (lam,) = world.terrain.crossings_grid(cam, M, W, vs, 300.0, step=step, row_step=_SS)
    hit = np.isfinite(lam)
    lam = np.where(hit, lam, 0.0).astype(np.float32)
    u = np.arange(W, dtype=np.float32)[None, :] + 0.5
    v = vs.astype(np.float32)[:, None]
    M32 = M.astype(np.float32)
    rx = M32[0, 0] * u + M32[0, 1] * v + M32[0, 2]
    ry = M32[1, 0] * u + M32[1, 1] * v + M32[1, 2]
    rz = M32[2, 0] * u + M32[2, 1] * v + M32[2, 2]
    gx = np.float32(cam[0]) + lam * rx
    gy = np.float32(cam[1]) + lam * ry
    gt = np.where(hit, lam * np.sqrt(rx * rx + ry * ry + rz * rz), np.inf)
    fwd = Rwc[:, 2].copy()
    fwd[2] = 0
    fwd /= np.linalg.norm(fwd) + 1e-12
    left = np.array([-fwd[1], fwd[0], 0.0])
    fd = (gx - cam[0]) * fwd[0] + (gy - cam[1]) * fwd[1]
    Hs = len(vs)
    mat = np.full((Hs, W), GRASS, np.uint8)
    paint = np.zeros((Hs, W, 3), np.uint8)
    shadows = shadow_polygons(world, look, t, cam[:2])
    lo_f = _TIERS[0][0]
    for k, (f0, f1, hw, res, res_l) in enumerate(_TIERS):
        hi_f = f1 - 2.0 if k < len(_TIERS) - 1 else f1
        sel = hit & (fd >= lo_f) & (fd < hi_f)
        lo_f = hi_f
        rows = np.nonzero(sel.any(1))[0]
        if not len(rows):
            continue
        r0, r1 = int(rows[0]), int(rows[-1]) + 1
        A, m_r, w_r, y_r, s_r = _tier_rasters(world, (f0, f1, hw, res, res_l), cam, fwd, left, shadows)
        bx, by = gx[r0:r1], gy[r0:r1]
        mx = (A[0, 0] * bx + A[0, 1] * by + A[0, 2]).astype(np.float32)
        my = (A[1, 0] * bx + A[1, 1] * by + A[1, 2]).astype(np.float32)
        sb = sel[r0:r1]
        mm = cv2.remap(m_r, mx, my, cv2.INTER_NEAREST, borderValue=GRASS)
        pp = cv2.remap(np.dstack([w_r, y_r, s_r]), mx, my, cv2.INTER_LINEAR, borderValue=(0, 0, 0))
        mat[r0:r1][sb] = mm[sb]
        paint[r0:r1][sb] = pp[sb]
    tmx = (tex.A[0, 0] * gx + tex.A[0, 1] * gy + tex.A[0, 2]).astype(np.float32)
    tmy = (tex.A[1, 0] * gx + tex.A[1, 1] * gy + tex.A[1, 2]).astype(np.float32)
    tw = cv2.remap(tex.img, tmx, tmy, cv2.INTER_LINEAR, borderMode=cv2.BORDER_CONSTANT, borderValue=(1.0, 1.0, 0))
    lut = (_ALBEDO_ISP if isp else _ALBEDO).copy()
    lut[CURB] *= np.float32(curb_scale)  # physics 6: weathered kerbs (x 1.0 is exact: physics 2-5 unchanged)
    lut[ASPHALT] *= world.asphalt_rgb.astype(np.float32)  # physics 14: a tinted grey (x 1.0 before)
    if not world.median_grass:
        lut[MEDIAN] = lut[SIDEWALK] * 0.9
    white, yellow = (_WHITE_ISP, _YELLOW_ISP) if isp else (_WHITE, _YELLOW)
    light = look.ambient + look.sun * max(look.sun_dir[2], 0.0)
    col = lut[np.minimum(mat, 7)] * (tw[..., :1] * np.float32(light))
    _blend_paint(col, paint, tw, look, light, white, yellow, wear_power=1.6 if isp else None)
    col = col.reshape(H - v0, _SS, W, 3).mean(1)
    gt1 = gt.reshape(H - v0, _SS, W)
    isg = np.asarray(np.isfinite(gt1).all(axis=1), dtype=bool)
    dist = np.where(isg, gt1.mean(1), 1e6)
    hz = (1.0 - np.exp(-np.minimum(dist, 1e6) / look.visibility))[..., None].astype(np.float32)
    col += (look.haze.astype(np.float32) - col) * hz
    img[v0:] = np.where(isg[..., None], col, img[v0:])


#: physics 2 camera processing: saturation kept, lens blur sigma (px), noise in linear units
ISP_SATURATION = 0.5
ISP_BLUR_PX = 0.8
ISP_NOISE = 2.2


def _process(img: np.ndarray, look: Look, rng: np.random.Generator, sharpen: float = 0.0,
             sharpen_sigma: float = 1.0, noise_scale: float = 1.0, saturation: float = ISP_SATURATION) -> np.ndarray:
    """The physics-2 camera: sensor noise on the linear image (before the processing, not on
    top of it; ``noise_scale`` of it is left after denoising), clipped highlights, gamma,
    lens blur (MTF), the image processor's sharpening (an unsharp mask of amount
    ``sharpen`` on the luminance, none at 0, as physics 2-4) and its lower saturation (the
    share ``saturation`` of the colour kept). Returns uint8 RGB."""
    H, W = img.shape[:2]
    bank = _noise_bank()
    oy, ox = rng.integers(0, 64, 2)
    shot = np.sqrt(np.clip(img, 0.0, 1.0) + 0.02)  # brighter pixels are noisier (photon noise)
    lin = img + bank[oy:oy + H, ox:ox + W] * (np.float32(look.noise * ISP_NOISE * noise_scale / 255.0) * shot)
    img8 = cv2.LUT(np.clip(lin * 255.0 + 0.5, 0, 255).astype(np.uint8), _GAMMA)
    img8 = cv2.GaussianBlur(img8, (0, 0), ISP_BLUR_PX)
    f = img8.astype(np.float32)
    grey = f @ np.array([0.299, 0.587, 0.114], np.float32)
    if sharpen > 0:  # on the luminance only, as image processors sharpen: colour edges stay as they were
        detail = np.float32(sharpen) * (grey - cv2.GaussianBlur(grey, (0, 0), sharpen_sigma))
        f += detail[..., None]
        grey = grey + detail
    f = grey[..., None] + (f - grey[..., None]) * np.float32(saturation)
    return np.clip(f + 0.5, 0, 255).astype(np.uint8)


def shadow_polygons(world: World, look: Look, t: float, near_xy: np.ndarray, radius: float = 180.0) -> list:
    """Ground polygons (scene-local metres) of the shadows that buildings, vehicles, trees and
    poles within ``radius`` m of ``near_xy`` cast at scene time ``t`` (none without sun)."""
    el = float(np.arcsin(np.clip(look.sun_dir[2], -1, 1)))
    if look.sun < 0.3 or el <= np.deg2rad(2):
        return []
    d = -look.sun_dir[:2] / (np.linalg.norm(look.sun_dir[:2]) + 1e-12)  # shadows point away from the sun
    k = 1.0 / np.tan(el)
    boxes = []
    if len(world.buildings):
        b = world.buildings
        boxes.append(np.column_stack([b[:, :5], b[:, 5]]))
    vb, _ = world.vehicle_boxes(t)
    if len(vb):
        boxes.append(np.column_stack([vb[:, 0], vb[:, 1], vb[:, 3], vb[:, 4], vb[:, 5], vb[:, 6]]))
    if len(world.poles):
        p = world.poles
        boxes.append(np.column_stack([p[:, 0], p[:, 1], np.zeros(len(p)), 2 * p[:, 2], 2 * p[:, 2], p[:, 3]]))
    if len(world.trees):
        tr = world.trees
        boxes.append(np.column_stack([tr[:, 0], tr[:, 1], np.zeros(len(tr)), 2 * tr[:, 2], 2 * tr[:, 2], tr[:, 3]]))
    out = []
    if boxes:
        B = np.vstack(boxes)
        B = B[np.hypot(B[:, 0] - near_xy[0], B[:, 1] - near_xy[1]) < radius]
        foot = building_corners(B[:, :5])  # (N, 4, 2)
        shift = np.minimum(B[:, 5] * k, 60.0)[:, None, None] * d
        pts = np.concatenate([foot, foot + shift], 1).astype(np.float32)
        out += [cv2.convexHull(q)[:, 0, :].astype(np.float64) for q in pts]
    if len(world.trees):
        tr = world.trees[np.hypot(world.trees[:, 0] - near_xy[0], world.trees[:, 1] - near_xy[1]) < radius]
        ang = np.linspace(0, 2 * np.pi, 12, endpoint=False)
        ring = np.stack([np.cos(ang), np.sin(ang)], 1)
        for x, y, _, th, r in tr:
            c = np.array([x, y]) + min((th + 0.7 * r) * k, 60.0) * d
            out.append(c + r * ring * np.array([1.0, 1.0]))
    return out


_GAMMA = np.clip(((np.arange(256) / 255.0) ** (1 / 1.15)) * 255.0 + 0.5, 0, 255).astype(np.uint8)


def vehicle_lights(vb: np.ndarray, clear: float) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Boxes (6 V, 7), colours (0-255) and a lit flag (lamps; the plates are sun-shaded) of
    each vehicle's head lights (front, warm white), tail lights (rear, red) and its two
    number plates, standing 2 cm proud of its ends."""
    x, y, z0, yaw, ln, w, h = (vb[:, k] for k in range(7))
    c, s = np.cos(yaw), np.sin(yaw)
    boxes, cols, lit = [], [], []
    for end, lamp in ((1.0, (235.0, 230.0, 205.0)), (-1.0, (205.0, 30.0, 25.0))):
        along = end * (ln / 2 + 0.01)
        for side, size, zc, col in ((1.0, (0.32, 0.14), 0.62, lamp), (-1.0, (0.32, 0.14), 0.62, lamp),
                                    (0.0, (0.52, 0.12), 0.28, (225.0, 225.0, 212.0))):
            lat = side * (w / 2 - 0.24)
            z = z0 + clear + zc * (h * 0.58 - clear)
            boxes.append(np.column_stack([x + c * along - s * lat, y + s * along + c * lat, z, yaw,
                                          np.full_like(x, 0.04), np.full_like(x, size[0]), np.full_like(x, size[1])]))
            cols.append(np.tile(col, (len(vb), 1)))
            lit.append(np.full(len(vb), side != 0.0))
    return np.vstack(boxes), np.vstack(cols), np.concatenate(lit)


def rays_coarse(M: np.ndarray, W: int, H: int, step: int = 16):
    """World ray direction components on a coarse grid (every ``step`` px) of the image."""
    us = np.linspace(0.5, W - 0.5, W // step + 2, dtype=np.float32)[None, :]
    vs = np.linspace(0.5, H - 0.5, H // step + 2, dtype=np.float32)[:, None]
    return [(M[i, 0] * us + M[i, 1] * vs + M[i, 2]).astype(np.float32) for i in range(3)]


_CACHE: dict = {}


def _windows(P: np.ndarray, K: np.ndarray) -> np.ndarray | None:
    """Image quads (n, 4, 2) of a window grid on a vertical building face P (4, 3) in camera
    coordinates (P[0], P[1] a horizontal edge, P[3] above P[0]); None for roofs."""
    up = P[3] - P[0]
    along = P[1] - P[0]
    if abs(up[1]) < 0.8 * np.linalg.norm(up):  # camera y is down: not a vertical face
        return None
    if up[1] > 0:  # make P0-P3 go up in the world
        return None
    h, w = np.linalg.norm(up), np.linalg.norm(along)
    nf, nc = int(h // 3.3), int(w // 3.0)
    if nf < 1 or nc < 1 or nf * nc > 600:
        return None
    i, j = np.meshgrid(np.arange(nc), np.arange(nf))
    a0, a1 = ((i + 0.22) / nc).ravel(), ((i + 0.78) / nc).ravel()
    b0, b1 = ((j + 0.35) / nf).ravel(), ((j + 0.8) / nf).ravel()
    corners = np.stack([np.stack([a0, b0], 1), np.stack([a1, b0], 1), np.stack([a1, b1], 1), np.stack([a0, b1], 1)], 1)
    X = P[0] + corners[..., :1] * along + corners[..., 1:] * up
    uv = X @ K.T
    return uv[..., :2] / uv[..., 2:3]


def _box_faces(boxes: np.ndarray, colors: np.ndarray, kinds: np.ndarray, T_cw: np.ndarray, K: np.ndarray,
               size: tuple[int, int], look: Look, sun_cam: np.ndarray) -> list:
    """Visible, shaded faces of boxes (N, 7) [x, y, z0, yaw, l, w, h] (scene-local) as
    (depth m, corners (4, 3) in camera coordinates, colour RGB 0-1, kind) tuples; boxes
    behind the camera, outside the view or beyond 220 m are culled."""
    W, H = size
    xy = building_corners(boxes[:, [0, 1, 3, 4, 5]])  # (N, 4, 2)
    z0 = np.repeat(boxes[:, 2:3], 4, 1)
    z1 = z0 + boxes[:, 6:7]
    C = np.concatenate([np.dstack([xy, z0]), np.dstack([xy, z1])], 1)  # (N, 8, 3)
    Cc = C @ T_cw[:3, :3].T + T_cw[:3, 3]
    z = Cc[..., 2]
    keep = (z > 0.3).any(1) & (np.linalg.norm(Cc.mean(1), axis=1) < 220)
    zc = np.maximum(z, 0.3)
    u = (K[0, 0] * Cc[..., 0] + K[0, 2] * zc) / zc
    v = (K[1, 1] * Cc[..., 1] + K[1, 2] * zc) / zc
    allz = (z > 0.3).all(1)
    out_view = allz & ((u < 0).all(1) | (u > W).all(1) | (v < 0).all(1) | (v > H).all(1))
    keep &= ~out_view
    idx = np.nonzero(keep)[0]
    if not len(idx):
        return []
    F = np.array(_BOX_FACES)
    P = Cc[idx][:, F]  # (n, 6, 4, 3)
    n = np.cross(P[:, :, 1] - P[:, :, 0], P[:, :, 2] - P[:, :, 0])
    n /= np.linalg.norm(n, axis=-1, keepdims=True) + 1e-12
    ctr = Cc[idx].mean(1)[:, None]
    fc = P.mean(2)
    flip = np.einsum("nfk,nfk->nf", n, fc - ctr) < 0
    n[flip] *= -1
    vis = np.einsum("nfk,nfk->nf", n, fc) < 0
    shade = look.ambient + look.sun * np.clip(n @ sun_cam, 0, None) * 0.9
    shade = np.where((kinds[idx] == 2)[:, None], 1.0, shade)  # lamps (kind 2): lit, not sun-shaded
    depth = np.linalg.norm(fc, axis=-1)
    out = []
    for bi, fi in zip(*np.nonzero(vis)):
        out.append((float(depth[bi, fi]), P[bi, fi], colors[idx[bi]] / 255.0 * shade[bi, fi], int(kinds[idx[bi]])))
    return out


def _vignette(W: int, H: int) -> np.ndarray:
    key = ("vign", W, H)
    if key not in _CACHE:
        yy, xx = np.mgrid[0:H, 0:W].astype(np.float32)
        _CACHE[key] = 1.0 - 0.09 * (((xx - W / 2) / (W / 2)) ** 2 + ((yy - H / 2) / (H / 2)) ** 2)
    return _CACHE[key]


def _noise_bank() -> np.ndarray:
    """Fixed sensor-noise pattern pool (unit sigma), cropped at a random offset per frame."""
    if "noise" not in _CACHE:
        g = np.random.default_rng(12345)
        lum = g.standard_normal((1600 + 64, 1600 + 64, 1), dtype=np.float32)
        chroma = g.standard_normal((1600 + 64, 1600 + 64, 3), dtype=np.float32) * 0.6
        _CACHE["noise"] = lum + chroma
    return _CACHE["noise"]
