"""3D box annotations of the simulated vehicles (nuScenes ``instance`` / ``sample_annotation``).

Each vehicle of a scene is one instance; it gets a box at every key frame where it lies
within ``MAX_DISTANCE`` m of the ego and at least one LiDAR return of that key frame falls
inside it. Box centres are global metres (z at half height), ``size`` is [width, length,
height] and ``rotation`` a yaw quaternion, as in nuScenes. Visibility is derived from the
number of LiDAR points (an approximation: the simulator does not compute pixel visibility).
"""
from __future__ import annotations

import numpy as np

from superfusion.runtime.geometry import yaw_to_quat

from .map import make_token
from .world import World

MAX_DISTANCE = 70.0


def points_in_boxes(points_world: np.ndarray, boxes: np.ndarray, margin: float = 0.1) -> np.ndarray:
    """Number of points (N, 3) inside each box (V, 7) [x, y, z0, yaw, l, w, h]."""
    out = np.zeros(len(boxes), dtype=int)
    for i, (x, y, z0, yaw, l, w, h) in enumerate(boxes):
        d = points_world[:, :2] - (x, y)
        c, s = np.cos(yaw), np.sin(yaw)
        lx = d[:, 0] * c + d[:, 1] * s
        ly = -d[:, 0] * s + d[:, 1] * c
        z = points_world[:, 2] - z0
        out[i] = int(np.count_nonzero((np.abs(lx) <= l / 2 + margin) & (np.abs(ly) <= w / 2 + margin)
                                      & (z >= -margin) & (z <= h + margin)))
    return out


def _visibility(n: int) -> str:
    return "4" if n >= 60 else "3" if n >= 20 else "2" if n >= 5 else "1"


class AnnotationBuilder:
    """Collects one scene's vehicle boxes key frame by key frame."""

    def __init__(self, version: str, scene: str, world: World):
        self.version, self.scene, self.world = version, scene, world
        self.by_vehicle: dict[int, list[dict]] = {}

    def add_key_frame(self, sample_token: str, t: float, ego_xy: np.ndarray, points_world: np.ndarray) -> None:
        """Boxes at scene time ``t`` s of the key frame ``sample_token``; ``points_world``
        (N, 3) are its LiDAR returns in scene-local metres."""
        boxes, _, idx = self.world.vehicle_boxes(t, with_index=True)
        if not len(boxes):
            return
        near = np.hypot(boxes[:, 0] - ego_xy[0], boxes[:, 1] - ego_xy[1]) < MAX_DISTANCE
        boxes, idx = boxes[near], idx[near]
        counts = points_in_boxes(points_world, boxes)
        ox, oy = self.world.origin
        for b, i, n in zip(boxes, idx, counts):
            if n < 1:
                continue
            x, y, z0, yaw, l, w, h = b
            self.by_vehicle.setdefault(int(i), []).append({
                "token": make_token("sample_annotation", self.version, self.scene, int(i), sample_token),
                "sample_token": sample_token,
                "instance_token": make_token("instance", self.version, self.scene, int(i)),
                "visibility_token": _visibility(int(n)),
                "attribute_tokens": [make_token("attribute", "vehicle.moving" if self.world.vehicles[i].v > 0
                                                else "vehicle.parked")],
                "translation": [float(x + ox), float(y + oy), float(z0 + h / 2)],
                "size": [float(w), float(l), float(h)],
                "rotation": [float(q) for q in yaw_to_quat(yaw)],
                "num_lidar_pts": int(n), "num_radar_pts": 0,
            })

    def records(self) -> tuple[list[dict], list[dict]]:
        """(instance records, sample_annotation records) with prev / next chains."""
        instances, anns = [], []
        for i in sorted(self.by_vehicle):
            chain = self.by_vehicle[i]
            for k, a in enumerate(chain):
                a["prev"] = chain[k - 1]["token"] if k > 0 else ""
                a["next"] = chain[k + 1]["token"] if k + 1 < len(chain) else ""
            cat = "vehicle.truck" if self.world.vehicles[i].size[0] > 6.0 else "vehicle.car"
            instances.append({"token": chain[0]["instance_token"], "category_token": make_token("category", cat),
                              "nbr_annotations": len(chain), "first_annotation_token": chain[0]["token"],
                              "last_annotation_token": chain[-1]["token"]})
            anns += chain
        return instances, anns
