"""True depth images of the simulated cameras, for measuring depth targets against truth.

The simulator knows the exact geometry, so it can say how far each camera pixel's ray
travels before it hits something: the same ground (with the curb step) and the same
solid objects the LiDAR's rays hit (``lidar.ground_hits`` / ``scene_objects``).
Depth is along the camera's optical axis (OpenCV z), in metres; 0 = the ray hits
nothing within ``max_range`` (sky).

Files: ``<dataroot>/sim/<version>/depth/<CHANNEL>/<image basename>.png``, beside the
dataset and not in the nuScenes tables, 16-bit PNG holding ``round(depth * 256)`` (the
KITTI depth convention; 0 = none), at ``DEPTH_SCALE`` of the camera's resolution, with
intrinsics ``runtime.preprocess.resize_intrinsics(K, camera size, depth size)``.
"""
from __future__ import annotations

from pathlib import Path

import cv2
import numpy as np

from superfusion.runtime.errors import DatasetError
from superfusion.runtime.files import write_atomic
from superfusion.runtime.preprocess import resize_intrinsics

from .camera import box_corners3
from .ground import GroundMap
from .lidar import MAX_RANGE, ground_hits, ray_distances, scene_objects
from .world import World

#: resolution of the stored depth image relative to the camera image
DEPTH_SCALE = 0.5
MAX_DEPTH_RANGE = 150.0


def _object_bbox(kind: str, prm, T_cw: np.ndarray, K: np.ndarray, size: tuple[int, int]):
    """Pixel box (u0, u1, v0, v1) that an object can cover, or None if it is out of view."""
    if kind == "box":
        pts = box_corners3(np.asarray(prm, np.float64))
    elif kind == "cyl":
        x, y, r, z0, z1 = prm
        pts = np.array([[x + dx, y + dy, z] for dx in (-r, r) for dy in (-r, r) for z in (z0, z1)])
    else:
        x, y, z, r = prm
        pts = np.array([[x + dx, y + dy, z + dz] for dx in (-r, r) for dy in (-r, r) for dz in (-r, r)])
    cam = pts @ T_cw[:3, :3].T + T_cw[:3, 3]
    W, H = size
    if (cam[:, 2] <= 0.05).all():
        return None
    if (cam[:, 2] <= 0.05).any():  # straddles the camera plane: test the whole image
        return 0, W, 0, H
    uv = cam @ K.T
    uv = uv[:, :2] / uv[:, 2:3]
    u0, v0 = np.floor(uv.min(0)).astype(int) - 1
    u1, v1 = np.ceil(uv.max(0)).astype(int) + 2
    u0, v0, u1, v1 = max(u0, 0), max(v0, 0), min(u1, W), min(v1, H)
    if u0 >= u1 or v0 >= v1:
        return None
    return u0, u1, v0, v1


def render_depth(world: World, ground: GroundMap, K: np.ndarray, T_world_cam: np.ndarray, t: float,
                 size: tuple[int, int], max_range: float = MAX_DEPTH_RANGE) -> np.ndarray:
    """Depth (H, W) float32 metres along the optical axis of a camera with intrinsics ``K``
    (for ``size`` = (W, H) pixels) at pose ``T_world_cam`` (OpenCV axes -> scene-local)
    at scene time ``t`` s; 0 where the ray hits nothing within ``max_range`` m."""
    W, H = size
    R, O = T_world_cam[:3, :3], T_world_cam[:3, 3]
    uu, vv = np.meshgrid(np.arange(W, dtype=np.float64), np.arange(H, dtype=np.float64))
    rays_cam = np.stack([uu, vv, np.ones_like(uu)], -1) @ np.linalg.inv(K).T  # z = 1
    norm = np.linalg.norm(rays_cam, axis=-1)
    D = (rays_cam / norm[..., None]) @ R.T  # unit world directions (H, W, 3)
    t01 = None
    if world.terrain is not None:  # the smooth terrain on a column grid; the curb step and materials per pixel
        lam = world.terrain.crossings_grid(O, R @ np.linalg.inv(K), W, np.arange(H, dtype=np.float64),
                                           MAX_RANGE + 5, offsets=(0.0, world.curb_h), u0=0.0)
        t01 = tuple(lm * norm for lm in lam)
    tbest, _, _ = ground_hits(world, ground, O, D, t01=t01)
    T_cw = np.linalg.inv(T_world_cam)
    for kind, prm, _m in scene_objects(world, O, t, max_range):
        box = _object_bbox(kind, prm, T_cw, K, size)
        if box is None:
            continue
        u0, u1, v0, v1 = box
        sub = D[v0:v1, u0:u1].reshape(-1, 3)
        tt = ray_distances(kind, prm, O, sub).reshape(v1 - v0, u1 - u0)
        cur = tbest[v0:v1, u0:u1]
        np.minimum(cur, tt, out=cur)
    depth = tbest / norm  # distance along the ray -> depth along the optical axis
    depth[~np.isfinite(depth) | (tbest > max_range)] = 0.0
    return depth.astype(np.float32)


def depth_size(image_size: tuple[int, int]) -> tuple[int, int]:
    """(W, H) of the stored depth image of a camera image of ``image_size``."""
    return max(1, int(round(image_size[0] * DEPTH_SCALE))), max(1, int(round(image_size[1] * DEPTH_SCALE)))


def depth_path(dataroot: str | Path, version: str, image_filename: str) -> Path:
    """Where the true depth of the camera image ``image_filename`` (as in sample_data) lies."""
    p = Path(image_filename)
    channel = p.parent.name
    return Path(dataroot) / "sim" / version / "depth" / channel / (p.stem + ".png")


def write_depth(path: Path, depth: np.ndarray) -> None:
    d16 = np.clip(np.round(depth * 256.0), 0, 65535).astype(np.uint16)
    ok, buf = cv2.imencode(".png", d16)
    if not ok:
        raise DatasetError(f"could not encode the depth image {path}")
    write_atomic(path, buf.tobytes(), fsync=False)


def read_depth(path: str | Path) -> np.ndarray:
    """A stored true depth image: (H, W) float32 metres, 0 = none."""
    path = Path(path)
    d16 = cv2.imread(str(path), cv2.IMREAD_UNCHANGED)
    if d16 is None or d16.dtype != np.uint16 or d16.ndim != 2:
        raise DatasetError(f"true depth image {path}: expected a 16-bit one-channel PNG (simulate writes them)")
    return d16.astype(np.float32) / 256.0


def depth_intrinsics(K: np.ndarray, image_size: tuple[int, int]) -> np.ndarray:
    """Intrinsics of the stored depth image of a camera with ``K`` at ``image_size``."""
    return resize_intrinsics(K, image_size, depth_size(image_size))
