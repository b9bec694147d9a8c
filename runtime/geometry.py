"""Rigid transforms and quaternions (nuScenes convention: [w, x, y, z], active rotation).

All transforms are 4x4 homogeneous matrices mapping points from a source frame into a
target frame, e.g. ``lidar_to_ego`` maps LiDAR-frame metres into ego-frame metres.
"""
from __future__ import annotations

import numpy as np

#: rotation taking camera OpenCV axes (x right, y down, z forward) to ego axes (x forward,
#: y left, z up): the camera_to_ego rotation of a level camera looking straight ahead
CAM_AXES = np.array([[0.0, 0.0, 1.0], [-1.0, 0.0, 0.0], [0.0, -1.0, 0.0]])
CAM_AXES.flags.writeable = False


def quat_to_rot(q) -> np.ndarray:
    """Rotation matrix (3, 3) of a unit quaternion [w, x, y, z] (normalised here)."""
    w, x, y, z = np.asarray(q, dtype=np.float64) / np.linalg.norm(q)
    return np.array(
        [
            [1 - 2 * (y * y + z * z), 2 * (x * y - z * w), 2 * (x * z + y * w)],
            [2 * (x * y + z * w), 1 - 2 * (x * x + z * z), 2 * (y * z - x * w)],
            [2 * (x * z - y * w), 2 * (y * z + x * w), 1 - 2 * (x * x + y * y)],
        ]
    )


def rot_to_quat(R) -> np.ndarray:
    """Unit quaternion [w, x, y, z] (w >= 0) of a rotation matrix (3, 3)."""
    R = np.asarray(R, dtype=np.float64)
    t = np.trace(R)
    if t > 0:
        s = 2.0 * np.sqrt(t + 1.0)
        q = [0.25 * s, (R[2, 1] - R[1, 2]) / s, (R[0, 2] - R[2, 0]) / s, (R[1, 0] - R[0, 1]) / s]
    else:
        i = int(np.argmax(np.diag(R)))
        j, k = (i + 1) % 3, (i + 2) % 3
        s = 2.0 * np.sqrt(max(1.0 + R[i, i] - R[j, j] - R[k, k], 1e-12))
        v = [0.0, 0.0, 0.0]
        v[i] = 0.25 * s
        v[j] = (R[j, i] + R[i, j]) / s
        v[k] = (R[k, i] + R[i, k]) / s
        q = [(R[k, j] - R[j, k]) / s, *v]
    q = np.asarray(q)
    q /= np.linalg.norm(q)
    return q if q[0] >= 0 else -q


def yaw_to_quat(yaw: float) -> np.ndarray:
    """Quaternion [w, x, y, z] of a rotation by ``yaw`` radians about +z."""
    return np.array([np.cos(yaw / 2), 0.0, 0.0, np.sin(yaw / 2)])


def quat_yaw(q) -> float:
    """Yaw (radians, about +z) of a quaternion [w, x, y, z]."""
    R = quat_to_rot(q)
    return float(np.arctan2(R[1, 0], R[0, 0]))


def euler_to_rot(roll: float, pitch: float, yaw: float) -> np.ndarray:
    """R = Rz(yaw) @ Ry(pitch) @ Rx(roll), angles in radians."""
    cr, sr, cp, sp, cy, sy = np.cos(roll), np.sin(roll), np.cos(pitch), np.sin(pitch), np.cos(yaw), np.sin(yaw)
    Rx = np.array([[1, 0, 0], [0, cr, -sr], [0, sr, cr]])
    Ry = np.array([[cp, 0, sp], [0, 1, 0], [-sp, 0, cp]])
    Rz = np.array([[cy, -sy, 0], [sy, cy, 0], [0, 0, 1]])
    return Rz @ Ry @ Rx


def make_transform(rotation, translation) -> np.ndarray:
    """4x4 transform from a rotation (3x3 matrix or [w, x, y, z] quaternion) and a translation (3,)."""
    R = np.asarray(rotation, dtype=np.float64)
    if R.shape == (4,):
        R = quat_to_rot(R)
    T = np.eye(4)
    T[:3, :3] = R
    T[:3, 3] = np.asarray(translation, dtype=np.float64)
    return T


def invert_transform(T) -> np.ndarray:
    """Inverse of a rigid 4x4 transform."""
    T = np.asarray(T, dtype=np.float64)
    R, t = T[:3, :3], T[:3, 3]
    out = np.eye(4)
    out[:3, :3] = R.T
    out[:3, 3] = -R.T @ t
    return out


def ego_xy_to_global(ego_pose, xy) -> np.ndarray:
    """Map-plane polyline points (K, 2) in ego metres -> global metres with a 4x4 ego ->
    global pose (the ground's z is ignored)."""
    T = np.asarray(ego_pose, dtype=np.float64)
    return np.asarray(xy, dtype=np.float64) @ T[:2, :2].T + T[:2, 3]


def transform_points(T, points) -> np.ndarray:
    """Apply a 4x4 transform to points (N, 3) (extra columns, if any, are kept unchanged)."""
    T = np.asarray(T)
    pts = np.asarray(points)
    xyz = pts[:, :3] @ T[:3, :3].T + T[:3, 3]
    if pts.shape[1] == 3:
        return xyz.astype(pts.dtype, copy=False)
    out = pts.copy()
    out[:, :3] = xyz
    return out
