"""Ground that is not flat (physics 2): grades and vertical curves, road crown and
cross-fall, gentle undulation, rougher verges; and the car that rides on it.

The height is a raster (``res`` m/px) over the scene with a margin, built once per scene
from its own random stream, and looked up bilinearly. The map stays 2D (as in nuScenes):
the terrain moves the sensors, the ground returns and the objects up and down, never the
map elements or the GT rasters. The curb step of ``lidar.ground_hits`` sits on top of it
(everything off the road is raised by ``world.curb_h`` above the terrain).

Rays meet the terrain by ``first_crossing``: each ray is sampled where its height lies
inside the terrain's local height band, the first sign change of (ray height - ground
height) is bracketed and refined by five regula falsi (Illinois) steps. The car's pitch and roll follow
the terrain under its wheels plus a slow suspension sway.
"""
from __future__ import annotations

from typing import TYPE_CHECKING

import cv2
import numpy as np

from superfusion.runtime.geometry import euler_to_rot, make_transform

from .ground import _px, _rings
from .shapes import as_polygons
from .world import World

if TYPE_CHECKING:
    from .physics import Physics

WHEELBASE_M = 2.8
TRACK_M = 1.6
N_SAMPLES = 24  # samples per ray across the height band


def _smooth_noise(rng: np.random.Generator, shape: tuple[int, int], sigma_px: float) -> np.ndarray:
    """Gaussian-smoothed white noise with unit standard deviation."""
    n = cv2.GaussianBlur(rng.standard_normal(shape).astype(np.float32), (0, 0), sigma_px)
    return n / (n.std() + 1e-9)


class Terrain:
    """Ground height z(x, y) in scene-local metres (road surface level; the curb step and the
    raised sidewalks are added by the ray casters)."""

    def __init__(self, world: World, rng: np.random.Generator, res: float = 0.5, margin: float = 140.0,
                 roll_scale: float = 1.0, grade_scale: float = 1.0, verge_blur_m: float = 4.0,
                 pitch_sway_scale: float = 1.0, pitch_sway_freq_scale: float = 1.0,
                 cross_fall_scale: float = 1.0, roll_sway_scale: float = 1.0, outward_fall: bool = False):
        x0, y0, x1, y1 = world.bounds
        self.res = res
        self.x0, self.y0 = x0 - margin, y0 - margin
        W = int(np.ceil((x1 - x0 + 2 * margin) / res)) + 1
        H = int(np.ceil((y1 - y0 + 2 * margin) / res)) + 1
        xs = self.x0 + np.arange(W) * res
        ys = self.y0 + np.arange(H) * res
        X, Y = np.meshgrid(xs, ys)
        z = np.zeros((H, W), np.float64)
        # grades and vertical curves: two long waves, each at most a few per cent steep
        self.grades = []
        for _ in range(2):
            slope = float(rng.uniform(0.006, 0.03)) * grade_scale
            length = float(rng.uniform(180.0, 420.0))
            theta, phase = float(rng.uniform(0, np.pi)), float(rng.uniform(0, 2 * np.pi))
            amp = slope * length / (2 * np.pi)
            z += amp * np.sin(2 * np.pi * (X * np.cos(theta) + Y * np.sin(theta)) / length + phase)
            self.grades.append(slope)
        # gentle undulation everywhere, rougher verges off the road
        z += float(rng.uniform(0.02, 0.05)) * _smooth_noise(rng, (H, W), 12.0 / res)
        road = np.zeros((H, W), np.uint8)
        A = np.array([[1 / res, 0, -self.x0 / res], [0, 1 / res, -self.y0 / res]])
        ext, _holes = _rings(as_polygons(world.drivable))  # the road's outline (islands stay road level)
        cv2.fillPoly(road, [_px(A, e) for e in ext], 1, cv2.LINE_8, 3)
        if world.lots:  # open paved lots are as smooth as the road (physics 12)
            cv2.fillPoly(road, [_px(A, e) for e in _rings(world.lots)[0]], 1, cv2.LINE_8, 3)
        off = cv2.GaussianBlur(1.0 - road.astype(np.float32), (0, 0), verge_blur_m / res)
        rough = float(rng.uniform(0.06, 0.18)) * _smooth_noise(rng, (H, W), 3.0 / res)
        z += off * rough
        # road crown: the surface falls off from each carriageway's crown line (cross-fall); with
        # ``outward_fall`` a divided road's carriageways fall from the median to their outer edges
        crown = np.full((H, W), 255, np.uint8)
        for r in world.roads:
            if r.divider != "median":
                lines = [(r.left_edge + r.right_edge) / 2]
            elif outward_fall:
                lines = [-r.half_median, r.half_median]
            else:
                lines = [(r.right_edge - r.half_median) / 2, (r.left_edge + r.half_median) / 2]
            for d in lines:
                cv2.polylines(crown, [_px(A, r.offset_line(d))], False, 0, 1, cv2.LINE_8, 3)
        dist = cv2.distanceTransform(crown, cv2.DIST_L2, 5) * res
        self.cross_fall = float(rng.uniform(0.015, 0.028)) * roll_scale * cross_fall_scale
        z -= cv2.GaussianBlur((self.cross_fall * np.minimum(dist, 9.0)).astype(np.float32), (0, 0), 1.0 / res)
        self.z = z.astype(np.float32)
        gy, gx = np.gradient(self.z.astype(np.float64), res)
        self.max_slope = float(np.hypot(gx, gy).max()) * 1.05 + 1e-3
        # the car's suspension sway (pitch, roll in degrees) as slow sums of sines in time
        # (the amplitudes and the pitch terms' frequencies scaled after the draws, which stay the same)
        self._sway = [(float(rng.uniform(a0, a1)) * k, float(rng.uniform(0.15, 0.6)) * fk, float(rng.uniform(0, 6.3)))
                      for (a0, a1), k, fk in zip(((0.03, 0.1), (0.03, 0.1), (0.1, 0.3), (0.1, 0.3)),
                                                 (pitch_sway_scale, pitch_sway_scale, roll_scale * roll_sway_scale,
                                                  roll_scale * roll_sway_scale),
                                                 (pitch_sway_freq_scale, pitch_sway_freq_scale, 1.0, 1.0))]

    @classmethod
    def for_physics(cls, world: World, rng: np.random.Generator, phys: Physics) -> Terrain:
        """The terrain and the car's sway of one simulator physics version."""
        return cls(world, rng, roll_scale=phys.roll_scale, grade_scale=phys.grade_scale,
                   verge_blur_m=phys.verge_blur_m, pitch_sway_scale=phys.pitch_sway_scale,
                   pitch_sway_freq_scale=phys.pitch_sway_freq_scale,
                   cross_fall_scale=phys.cross_fall_scale, roll_sway_scale=phys.roll_sway_scale,
                   outward_fall=phys.outward_fall)

    # --- look-ups -------------------------------------------------------------------
    def height(self, x, y) -> np.ndarray:
        """Bilinear ground height at scene-local points (any shape; float64)."""
        x = np.asarray(x, np.float64)
        y = np.asarray(y, np.float64)
        shape = np.broadcast(x, y).shape
        u = ((np.broadcast_to(x, shape) - self.x0) / self.res).astype(np.float32).ravel()
        v = ((np.broadcast_to(y, shape) - self.y0) / self.res).astype(np.float32).ravel()
        n = u.size
        if n == 0:
            return np.zeros(shape)
        cols = 4096
        pad = (-n) % cols
        if pad:
            u = np.concatenate([u, np.zeros(pad, np.float32)])
            v = np.concatenate([v, np.zeros(pad, np.float32)])
        out = cv2.remap(self.z, u.reshape(-1, cols), v.reshape(-1, cols), cv2.INTER_LINEAR,
                        borderMode=cv2.BORDER_REPLICATE)
        return out.ravel()[:n].reshape(shape).astype(np.float64)

    def gradient(self, x, y, h: float = 0.5) -> tuple[np.ndarray, np.ndarray]:
        """(dz/dx, dz/dy) by central differences over ``h`` m."""
        gx = (self.height(np.asarray(x) + h, y) - self.height(np.asarray(x) - h, y)) / (2 * h)
        gy = (self.height(x, np.asarray(y) + h) - self.height(x, np.asarray(y) - h)) / (2 * h)
        return gx, gy

    def band(self, xy: np.ndarray, radius: float) -> tuple[float, float]:
        """(min, max) ground height within ``radius`` m of a point (raster window)."""
        r = int(np.ceil(radius / self.res)) + 2
        j = int(round((xy[0] - self.x0) / self.res))
        i = int(round((xy[1] - self.y0) / self.res))
        H, W = self.z.shape
        win = self.z[max(i - r, 0):min(i + r + 1, H), max(j - r, 0):min(j + r + 1, W)]
        if not win.size:
            win = self.z
        return float(win.min()), float(win.max())

    # --- rays -----------------------------------------------------------------------
    def first_crossing(self, O: np.ndarray, D: np.ndarray, t_cap: float, offsets=(0.0,),
                       n: int = N_SAMPLES) -> list[np.ndarray]:
        """Distances (R,) along unit rays D (R, 3) from O (3,) to where each first meets the
        surface terrain + offset, for each of ``offsets``; inf where it does not within
        ``t_cap`` m. A ray is searched only where it can meet the ground: inside the local
        height band and inside the cone that the terrain's steepest slope allows around the
        ground under O; short searches use fewer samples."""
        D = np.asarray(D, np.float64).reshape(-1, 3)
        R = len(D)
        lo, hi = self.band(O[:2], t_cap + 5.0)
        lo, hi = lo + min(offsets) - 0.01, hi + max(offsets) + 0.01
        dz = D[:, 2]
        with np.errstate(divide="ignore", invalid="ignore"):
            ta_ = (hi - O[2]) / dz
            tb_ = (lo - O[2]) / dz
            ta = np.where(np.abs(dz) > 1e-9, np.minimum(ta_, tb_), 0.0)
            tb = np.where(np.abs(dz) > 1e-9, np.maximum(ta_, tb_), np.inf)
            # cone: |z_ground(p) - z_ground(O)| <= slope * horizontal distance
            h0 = O[2] - float(self.height(O[0], O[1])) - max(offsets)
            h1 = O[2] - float(self.height(O[0], O[1])) - min(offsets)
            hor = np.hypot(D[:, 0], D[:, 1])
            k = self.max_slope * hor
            ta = np.maximum(ta, np.where(-dz + k > 1e-9, h0 / (-dz + k), np.inf) if h0 > 0 else 0.0)
            tb = np.minimum(tb, np.where(-dz - k > 1e-9, h1 / (-dz - k), np.inf) if h1 > 0 else np.inf)
        ta = np.maximum(ta, 0.0)
        tb = np.minimum(tb, t_cap)
        outs = [np.full(R, np.inf) for _ in offsets]
        span = tb - ta
        live_all = np.nonzero(ta < tb)[0]
        for lo_s, hi_s, n_s in ((0.0, 4.0, 6), (4.0, 16.0, 12), (16.0, np.inf, n)):
            live = live_all[(span[live_all] >= lo_s) & (span[live_all] < hi_s)]
            if len(live):
                self._search(O, D, ta, tb, live, offsets, n_s, outs)
        return outs

    def crossings_grid(self, O: np.ndarray, M: np.ndarray, W: int, vs: np.ndarray, t_cap: float,
                       offsets=(0.0,), step: int = 8, u0: float = 0.5, row_step: int = 1) -> list[np.ndarray]:
        """For a pinhole camera whose pixel (u, v) looks along M @ (u, v, 1) from O: the ray
        parameter lam (len(vs), W) float32 at which each pixel of rows ``vs`` (all W columns)
        meets terrain + offset, i.e. the point O + lam * M @ (u, v, 1) (lam is the depth when M
        = R K^-1); inf where it does not within ``t_cap`` m. Rays are searched on a column grid
        every ``step`` px and lam interpolated between (the ground is smooth). Column j is at
        u = j + ``u0``; with ``row_step`` > 1 only every row_step-th row is searched (rows
        between are interpolated too)."""
        vs = np.asarray(vs, np.float64)
        rows = np.arange(0, len(vs), row_step)
        if rows[-1] != len(vs) - 1:
            rows = np.append(rows, len(vs) - 1)
        nc = int(np.ceil((W - 0.5) / step)) + 1
        uc = u0 + step * np.arange(nc, dtype=np.float64)
        uu, vg = np.meshgrid(uc, vs[rows])
        d = np.stack([uu, vg, np.ones_like(uu)], -1) @ np.asarray(M, np.float64).T
        nrm = np.linalg.norm(d, axis=-1)
        ts = self.first_crossing(O, (d / nrm[..., None]).reshape(-1, 3), t_cap, offsets)
        mapx = np.broadcast_to((np.arange(W, dtype=np.float32) / step)[None, :], (len(vs), W))
        fy = np.interp(np.arange(len(vs)), rows, np.arange(len(rows))).astype(np.float32)
        mapy = np.broadcast_to(fy[:, None], (len(vs), W))
        mapx, mapy = np.ascontiguousarray(mapx), np.ascontiguousarray(mapy)
        outs = []
        for t in ts:
            lam = t.reshape(uu.shape) / nrm
            fin = np.isfinite(lam)
            li = cv2.remap(np.where(fin, lam, 0.0).astype(np.float32), mapx, mapy, cv2.INTER_LINEAR,
                           borderMode=cv2.BORDER_REPLICATE)
            fi = cv2.remap(fin.astype(np.float32), mapx, mapy, cv2.INTER_LINEAR, borderMode=cv2.BORDER_REPLICATE)
            li[fi < 0.999] = np.inf
            outs.append(li)
        return outs

    def _search(self, O, D, ta, tb, live, offsets, n, outs) -> None:
        s = np.linspace(0.0, 1.0, n)
        ts = ta[live, None] + (tb[live] - ta[live])[:, None] * s[None, :]  # (L, n)
        P = O[None, None, :] + ts[..., None] * D[live][:, None, :]
        base = P[..., 2] - self.height(P[..., 0], P[..., 1])
        for k, off in enumerate(offsets):
            f = base - off
            below = f < 0
            has = below.any(1) & ~below[:, 0]
            idx = np.argmax(below, 1)
            sel = np.nonzero(has)[0]
            if not len(sel):
                continue
            i1 = idx[sel]
            ta_s, tb_s = ts[sel, i1 - 1], ts[sel, i1]
            fa, fb = f[sel, i1 - 1], f[sel, i1]
            ray = live[sel]
            side = np.zeros(len(sel))
            tm = ta_s
            for _ in range(5):  # regula falsi inside the bracket (Illinois: no stuck end)
                tm = ta_s + fa / (fa - fb) * (tb_s - ta_s)
                pm = O[None, :] + tm[:, None] * D[ray]
                fm = pm[:, 2] - self.height(pm[:, 0], pm[:, 1]) - off
                up = fm > 0
                fb = np.where(up & (side > 0), fb * 0.5, fb)
                fa = np.where(~up & (side < 0), fa * 0.5, fa)
                ta_s, fa = np.where(up, tm, ta_s), np.where(up, fm, fa)
                tb_s, fb = np.where(up, tb_s, tm), np.where(up, fb, fm)
                side = np.where(up, 1.0, -1.0)
            outs[k][ray] = tm

    # --- the car ----------------------------------------------------------------------
    def ego_matrix(self, x: float, y: float, yaw: float, t: float) -> np.ndarray:
        """Ego -> scene-local 4x4 of a car at (x, y) heading ``yaw`` on the terrain at time
        ``t`` s: on the ground under its centre, pitched and rolled with it (plus sway)."""
        c, s = np.cos(yaw), np.sin(yaw)
        fx, fy = x + c * WHEELBASE_M / 2, y + s * WHEELBASE_M / 2
        bx, by = x - c * WHEELBASE_M / 2, y - s * WHEELBASE_M / 2
        lx, ly = x - s * TRACK_M / 2, y + c * TRACK_M / 2
        rx, ry = x + s * TRACK_M / 2, y - c * TRACK_M / 2
        zf, zb, zl, zr, z0 = self.height(np.array([fx, bx, lx, rx, x]), np.array([fy, by, ly, ry, y]))
        pitch = -np.arctan2(zf - zb, WHEELBASE_M)  # nose up = negative pitch about +y (x fwd, z up)
        roll = np.arctan2(zl - zr, TRACK_M)  # left side up = positive roll about +x
        sw_p = sum(a * np.sin(2 * np.pi * f * t + p) for a, f, p in self._sway[:2])
        sw_r = sum(a * np.sin(2 * np.pi * f * t + p) for a, f, p in self._sway[2:])
        R = euler_to_rot(roll + np.deg2rad(sw_r), pitch + np.deg2rad(sw_p), yaw)
        return make_transform(R, (x, y, float(z0)))
