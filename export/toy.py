"""Toy scenes for tests and smoke runs (numpy only): a flat road with straight or gently
curved dividers, boundaries and a ped crossing, seen by a front camera and a LiDAR.

Not the project's simulator (``datasets/``): just enough signal, in every modality, for
a network to learn from in seconds. Everything is in the ego frame (metres).
"""
from __future__ import annotations

from dataclasses import dataclass

import cv2
import numpy as np

from superfusion.datasets.rasterize import DEFAULT_LINE_WIDTH_M, GTRasters, rasterize
from superfusion.runtime.config import ModelConfig
from superfusion.runtime.geometry import CAM_AXES, euler_to_rot, make_transform
from superfusion.runtime.grid import X_RANGE, Y_RANGE
from superfusion.runtime.types import CLASS_IDS, CLASSES, LINE_CLASSES, MapElement

_DIVIDER, _CROSSING, _BOUNDARY = CLASS_IDS["divider"], CLASS_IDS["ped_crossing"], CLASS_IDS["boundary"]
#: the toy road's paint and LiDAR intensity per class it draws (scene looks, not the
#: pictures' palette); a class the toy road does not draw keeps the road's look
_COLOURS = {_DIVIDER: (255, 255, 255), _CROSSING: (255, 230, 0), _BOUNDARY: (200, 60, 60)}
_INTENSITY = {_DIVIDER: 0.9, _CROSSING: 0.7, _BOUNDARY: 0.5}
_ROAD_INTENSITY = 0.1


@dataclass
class ToySample:
    image: np.ndarray  # (h, w, 3) uint8 at config.image_size
    K: np.ndarray  # (3, 3) intrinsics of that image
    cam_to_ego: np.ndarray  # (4, 4)
    points: np.ndarray  # (N, 5) ego frame [x, y, z, intensity, dt]
    gt: GTRasters
    depth_target: np.ndarray  # (h_f, w_f) int64 depth class, n_depth_bins = invalid
    elements: list


def toy_camera(config: ModelConfig, rng: np.random.Generator | None = None, hfov_deg: float = 70.0):
    """(K, cam_to_ego) of a front camera ~1.6 m high; with ``rng`` its pose is jittered."""
    w, h = config.image_size
    f = 0.5 * w / np.tan(np.radians(hfov_deg) / 2)
    K = np.array([[f, 0, (w - 1) / 2], [0, f, (h - 1) / 2], [0, 0, 1.0]])
    roll = pitch = yaw = 0.0
    t = np.array([1.5, 0.0, 1.6])
    if rng is not None:
        roll, pitch, yaw = rng.normal(0, [0.01, 0.02, 0.03])
        t = t + rng.normal(0, [0.1, 0.1, 0.05])
    R = euler_to_rot(roll, pitch, yaw) @ CAM_AXES
    return K, make_transform(R, t)


def toy_elements(rng: np.random.Generator) -> list[MapElement]:
    """Two road boundaries, one or two dividers, sometimes a ped crossing."""
    x = np.linspace(X_RANGE[0], X_RANGE[1], 46)
    bend = rng.uniform(-0.002, 0.002)
    off = rng.uniform(-3, 3)
    half = rng.uniform(5.5, 9.0)
    centre = off + bend * x ** 2
    els = [MapElement(_BOUNDARY, np.c_[x, centre - half]), MapElement(_BOUNDARY, np.c_[x, centre + half])]
    for k in range(rng.integers(1, 3)):
        y = centre + (0.0 if k == 0 else rng.choice([-1, 1]) * half / 2)
        els.append(MapElement(_DIVIDER, np.c_[x, y]))
    if rng.random() < 0.6:
        xc = rng.uniform(15, 75)
        c = off + bend * xc ** 2
        for dx in (0.0, 3.0):
            els.append(MapElement(_CROSSING, np.array([[xc + dx, c - half], [xc + dx, c + half]])))
    return els


def _texture(elements, res: float = 0.1):
    """A (300, 900, 3) ego-frame ground texture of the BEV extent at ``res`` m and a class-id map."""
    H, W = int((Y_RANGE[1] - Y_RANGE[0]) / res), int((X_RANGE[1] - X_RANGE[0]) / res)
    tex = np.full((H, W, 3), 60, np.uint8)
    cls = np.zeros((H, W), np.uint8)
    for cid in LINE_CLASSES:
        for e in elements:
            if e.cls != cid or cid not in _COLOURS:
                continue
            uv = np.round(np.c_[(e.points[:, 0] - X_RANGE[0]) / res, (e.points[:, 1] - Y_RANGE[0]) / res]).astype(np.int32)
            cv2.polylines(tex, [uv], False, _COLOURS[cid], 4)
            cv2.polylines(cls, [uv], False, cid, 4)
    return tex, cls, res


def toy_sample(config: ModelConfig, seed: int, n_points: int = 20000, jitter_camera: bool = True,
               line_width_m: float = DEFAULT_LINE_WIDTH_M) -> ToySample:
    """One toy frame: camera image, LiDAR points, GT rasters (lines ``line_width_m`` wide)
    and the depth target."""
    rng = np.random.default_rng(seed)
    els = toy_elements(rng)
    K, T = toy_camera(config, rng if jitter_camera else None)
    tex, cls, res = _texture(els)
    # LiDAR: ground points denser near the car, intensity / height by the class below
    x = X_RANGE[0] + (X_RANGE[1] - X_RANGE[0]) * rng.random(n_points) ** 1.5
    y = rng.uniform(Y_RANGE[0], Y_RANGE[1], n_points)
    j = np.clip(((x - X_RANGE[0]) / res).astype(int), 0, tex.shape[1] - 1)
    i = np.clip(((y - Y_RANGE[0]) / res).astype(int), 0, tex.shape[0] - 1)
    c = cls[i, j]
    inten = np.choose(c, [_INTENSITY.get(k, _ROAD_INTENSITY) for k in range(len(CLASSES))]) + rng.normal(0, 0.02, n_points)
    z = np.where(c == _BOUNDARY, 0.15, 0.0) + rng.normal(0, 0.02, n_points)  # kerbs stand 15 cm proud
    points = np.c_[x, y, z, inten, np.zeros(n_points)].astype(np.float32)
    # camera: ray-cast every pixel onto the ground plane z = 0
    w, h = config.image_size
    uu, vv = np.meshgrid(np.arange(w, dtype=np.float64), np.arange(h, dtype=np.float64))
    rays_cam = np.stack([uu, vv, np.ones_like(uu)], -1) @ np.linalg.inv(K).T
    rays = rays_cam @ T[:3, :3].T
    with np.errstate(divide="ignore", invalid="ignore"):
        s = -T[2, 3] / rays[..., 2]
    ground = (rays[..., 2] < -1e-6) & (s > 0)
    gx = T[0, 3] + s * rays[..., 0]
    gy = T[1, 3] + s * rays[..., 1]
    inside = ground & (gx >= X_RANGE[0]) & (gx < X_RANGE[1]) & (gy >= Y_RANGE[0]) & (gy < Y_RANGE[1])
    img = np.empty((h, w, 3), np.uint8)
    img[:] = (120, 170, 230)  # sky
    img[ground] = (90, 90, 90)
    ti = np.clip(np.nan_to_num((gy - Y_RANGE[0]) / res).astype(int), 0, tex.shape[0] - 1)
    tj = np.clip(np.nan_to_num((gx - X_RANGE[0]) / res).astype(int), 0, tex.shape[1] - 1)
    img[inside] = tex[ti[inside], tj[inside]]
    img = np.clip(img.astype(np.int16) + rng.integers(-8, 9, img.shape), 0, 255).astype(np.uint8)
    # depth target at the feature resolution: depth along the optical axis of the ground hit
    st = config.feature_stride
    hf, wf = config.feature_size
    cy = np.arange(hf) * st + (st - 1) // 2
    cx = np.arange(wf) * st + (st - 1) // 2
    depth = np.where(ground, s * rays_cam[..., 2], np.inf)[np.ix_(cy, cx)]
    k = np.floor((depth - config.depth_min) / config.depth_step)
    valid = np.isfinite(k) & (k >= 0) & (k < config.n_depth_bins)
    depth_target = np.where(valid, np.nan_to_num(k), config.n_depth_bins).astype(np.int64)
    return ToySample(img, K, T, points, rasterize(els, config.grid, line_width_m), depth_target, els)
