"""The simulated sensor rig (nuScenes-like mounting) and its calibration error.

All transforms are sensor -> ego 4x4 matrices (ego: x forward, y left, z up, origin on
the ground). Cameras use OpenCV axes (x right, y down, z forward); LIDAR_TOP uses x right,
y forward, z up. ``perturb`` draws the error between the TRUE rig (used for rendering)
and the calibration written to ``calibrated_sensor``.
"""
from __future__ import annotations

import numpy as np

from superfusion.runtime.geometry import CAM_AXES, euler_to_rot, make_transform

IMAGE_SIZE = (1600, 900)  # (width, height) pixels

#: camera channel -> (yaw about ego z in degrees, translation (3,) in metres, fx)
CAMERAS = {
    "CAM_FRONT": (0.0, (1.70, 0.016, 1.51), 1266.4),
    "CAM_FRONT_LEFT": (55.0, (1.52, 0.49, 1.51), 1257.0),
    "CAM_FRONT_RIGHT": (-55.0, (1.52, -0.49, 1.51), 1256.0),
    "CAM_BACK_LEFT": (110.0, (1.03, 0.48, 1.56), 1256.0),
    "CAM_BACK_RIGHT": (-110.0, (1.04, -0.48, 1.56), 1260.0),
    "CAM_BACK": (180.0, (0.03, 0.0, 1.57), 809.2),
}
LIDAR_TRANSLATION = (0.985, 0.0, 1.84)

# OpenCV camera axes expressed in a forward-looking frame (x fwd, y left, z up)
_CV_TO_FWD = CAM_AXES


def intrinsics(channel: str) -> np.ndarray:
    """3x3 pinhole matrix of ``channel`` for a 1600x900 image (nuScenes-like values)."""
    fx = CAMERAS[channel][2]
    cx, cy = (816.3, 491.5) if channel == "CAM_FRONT" else (800.0 + 0.0 * fx, 480.0)
    return np.array([[fx, 0.0, cx], [0.0, fx, cy], [0.0, 0.0, 1.0]])


def camera_to_ego(channel: str, pitch_deg: float = 0.0) -> np.ndarray:
    """Nominal camera (OpenCV axes) -> ego transform; ``pitch_deg`` > 0 tilts it down."""
    yaw, t, _ = CAMERAS[channel]
    R = euler_to_rot(0.0, np.deg2rad(pitch_deg), np.deg2rad(yaw)) @ _CV_TO_FWD
    return make_transform(R, t)


def lidar_to_ego() -> np.ndarray:
    """Nominal LIDAR_TOP -> ego transform (sensor x right = ego -y, y forward = ego x)."""
    return make_transform(euler_to_rot(0.0, 0.0, -np.pi / 2), LIDAR_TRANSLATION)


def random_rotation(rng: np.random.Generator, max_deg: float) -> np.ndarray:
    """A rotation by an angle in [0.5, 1] * max_deg about a random axis."""
    axis = rng.normal(size=3)
    axis /= np.linalg.norm(axis)
    ang = np.deg2rad(max_deg) * rng.uniform(0.5, 1.0)
    K = np.array([[0, -axis[2], axis[1]], [axis[2], 0, -axis[0]], [-axis[1], axis[0], 0]])
    return np.eye(3) + np.sin(ang) * K + (1 - np.cos(ang)) * K @ K


def perturb(T: np.ndarray, rng: np.random.Generator, max_deg: float, max_m: float,
            scale: float = 1.0) -> np.ndarray:
    """``T`` (sensor -> ego) with a rotation error of 0.5-1 x ``max_deg`` degrees about a
    random axis (applied in the sensor frame) and a translation error of 0.5-1 x ``max_m``
    metres in a random direction, both times ``scale`` (the same random draws whatever the
    scale, so that the sensors perturbed after this one get the same errors)."""
    out = T.copy()
    if max_deg > 0:
        out[:3, :3] = T[:3, :3] @ random_rotation(rng, max_deg * scale)
    if max_m > 0:
        d = rng.normal(size=3)
        out[:3, 3] = T[:3, 3] + d / np.linalg.norm(d) * max_m * rng.uniform(0.5, 1.0) * scale
    return out


def ego_pose_matrix(x: float, y: float, yaw: float, z: float = 0.0) -> np.ndarray:
    """Ego -> world 4x4 for a planar pose."""
    return make_transform(euler_to_rot(0.0, 0.0, yaw), (x, y, z))
