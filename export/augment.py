"""Training augmentation that moves every input and target together (numpy only).

A training sample here is a ``dict`` with (frames and units as docs/design.md):

- ``image``        (h, w, 3) uint8 RGB at the network input size
- ``K``            (3, 3) intrinsics of that image (pixels)
- ``cam_to_ego``   (4, 4) camera (OpenCV axes) -> ego
- ``points``       (N, 5) float32 [x, y, z, intensity, dt], ego frame (metres, seconds)
- ``depth_target`` (h_f, w_f) int64 depth classes at the feature stride
- ``elements``     list[MapElement] in ego metres (GT rasters are drawn from them AFTER
                   augmenting, so semantic, instance and direction always follow)

Geometric augmentations change the WORLD, never one sensor alone:

- ``mirror``: a left-right mirror of the world, y -> -y. Points and map elements get y
  negated; the image is flipped horizontally and the intrinsics follow (cx' = w - 1 - cx,
  skew negated); ``cam_to_ego`` is conjugated by the two mirrors (diag(1, -1, 1) in the
  ego frame, diag(-1, 1, 1) in the camera frame) so it stays a proper rotation (det +1);
  the depth target is flipped horizontally (depth along the optical axis is unchanged,
  and the feature blocks stay aligned because w is a multiple of the stride).
- ``rotate_yaw``: the ego frame turned by a small yaw about +z: points, elements and the
  camera pose rotate; image and depth target are unchanged (the camera still sees the
  same scene). Needs map elements read from a patch larger than the grid.

Photometric jitter (brightness, contrast, saturation, and the white balance when asked for)
touches the image only. The white balance exists because the simulator paints its asphalt
colourless: a model trained without it read the warm grey of a real road as "no road" and
drew next to nothing where its LiDAR alone draws the lanes (docs/realism.md, "The colour of
the road"). The LiDAR
intensity perturbation (off unless asked for) touches the points' intensity only: a gain
per frame and a spatially correlated multiplicative noise over the ego ground plane, so that
no class can rest on the intensity's level or its texture alone (issue 33: a model trained on
the simulator drew crossings on real frames from the LiDAR intensity alone). The sparse
depth channel and the frustum indices are NOT stored here: they are recomputed from the
augmented points and calibration (``export.inputs.network_inputs``), so they can never
disagree with the geometry.
"""
from __future__ import annotations

from dataclasses import dataclass

import cv2
import numpy as np

from superfusion.runtime.errors import InputError
from superfusion.runtime.types import MapElement

#: y -> -y in the ego frame and x -> -x in the camera frame (OpenCV axes).
MIRROR_EGO = np.diag([1.0, -1.0, 1.0])
MIRROR_CAM = np.diag([-1.0, 1.0, 1.0])


@dataclass
class AugmentConfig:
    """Probabilities and ranges of the random augmentations (``enabled=False``: none)."""

    enabled: bool = True
    mirror_prob: float = 0.5
    yaw_deg: float = 0.0  # uniform in [-yaw_deg, yaw_deg]; 0 = off
    brightness: float = 0.2  # multiplicative, uniform in [1 - b, 1 + b]
    contrast: float = 0.2
    saturation: float = 0.2
    # the camera's white balance: each colour channel times exp(u), u uniform in [-w, w] per
    # channel (0 = off; off draws nothing, so runs without it are unchanged)
    white_balance: float = 0.0
    # LiDAR intensity (0 = off; off draws nothing, so runs without it are unchanged)
    intensity_gain: float = 0.0  # per-frame gain exp(u), u uniform in [-g, g]
    intensity_texture: float = 0.0  # std of the log-intensity noise field
    intensity_texture_m: float = 1.0  # its correlation length: node spacing of the field (metres)


def _copy(sample: dict) -> dict:
    out = dict(sample)
    out["elements"] = [MapElement(e.cls, e.points.copy(), e.confidence, e.instance_id) for e in sample["elements"]]
    return out


def mirror_intrinsics(K: np.ndarray, width: int) -> np.ndarray:
    """Intrinsics of an image of ``width`` pixels flipped horizontally (u' = w - 1 - u)."""
    K = np.asarray(K, dtype=np.float64)
    out = K.copy()
    out[0, 1] = -K[0, 1]
    out[0, 2] = width - 1 - K[0, 2]
    return out


def mirror_cam_to_ego(cam_to_ego: np.ndarray) -> np.ndarray:
    """The camera pose in the mirrored world: M_ego @ T @ M_cam (a rotation again, det +1)."""
    T = np.asarray(cam_to_ego, dtype=np.float64)
    out = np.eye(4)
    out[:3, :3] = MIRROR_EGO @ T[:3, :3] @ MIRROR_CAM
    out[:3, 3] = MIRROR_EGO @ T[:3, 3]
    return out


def mirror(sample: dict) -> dict:
    """The sample in a world mirrored left-right (y -> -y); see the module docstring."""
    w = sample["image"].shape[1]
    out = _copy(sample)
    out["image"] = np.ascontiguousarray(sample["image"][:, ::-1])
    out["K"] = mirror_intrinsics(sample["K"], w)
    out["source_size"] = None  # no longer a plain resize of the source image (runtime.public)
    out["cam_to_ego"] = mirror_cam_to_ego(sample["cam_to_ego"])
    pts = np.array(sample["points"], dtype=np.float32, copy=True)
    pts[:, 1] = -pts[:, 1]
    out["points"] = pts
    if sample.get("depth_target") is not None:
        out["depth_target"] = np.ascontiguousarray(sample["depth_target"][:, ::-1])
    for e in out["elements"]:
        e.points[:, 1] = -e.points[:, 1]
    return out


def rotate_yaw(sample: dict, yaw: float) -> dict:
    """The sample with its ego frame turned by ``yaw`` radians about +z (world rotated by
    +yaw as seen from the car): points, elements and cam_to_ego rotate together."""
    c, s = np.cos(yaw), np.sin(yaw)
    R = np.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]])
    out = _copy(sample)
    pts = np.array(sample["points"], dtype=np.float32, copy=True)
    pts[:, :3] = (pts[:, :3].astype(np.float64) @ R.T).astype(np.float32)
    out["points"] = pts
    T = np.asarray(sample["cam_to_ego"], dtype=np.float64)
    out["cam_to_ego"] = np.eye(4)
    out["cam_to_ego"][:3, :3] = R @ T[:3, :3]
    out["cam_to_ego"][:3, 3] = R @ T[:3, 3]
    for e in out["elements"]:
        e.points = e.points @ R[:2, :2].T
    return out


def photometric(image: np.ndarray, rng: np.random.Generator, brightness: float = 0.2,
                contrast: float = 0.2, saturation: float = 0.2) -> np.ndarray:
    """Random brightness / contrast / saturation of a uint8 RGB image (same shape)."""
    if image.dtype != np.uint8 or image.ndim != 3 or image.shape[2] != 3:
        raise InputError("image", "a (h, w, 3) uint8 RGB array", f"{image.dtype} {image.shape}")
    b = rng.uniform(1 - brightness, 1 + brightness)
    c = rng.uniform(1 - contrast, 1 + contrast)
    s = rng.uniform(1 - saturation, 1 + saturation)
    x = image.astype(np.float32) * b
    x = (x - x.mean()) * c + x.mean()
    grey = cv2.cvtColor(np.clip(x, 0, 255).astype(np.uint8), cv2.COLOR_RGB2GRAY).astype(np.float32)[..., None]
    x = grey + (x - grey) * s
    return np.clip(x + 0.5, 0, 255).astype(np.uint8)


def white_balance(image: np.ndarray, rng: np.random.Generator, amount: float) -> np.ndarray:
    """``image`` (h, w, 3) uint8 RGB with each channel multiplied by its own gain exp(u),
    u ~ U[-amount, amount]: another white balance, as another camera or light would give
    (a warm cast is R up and B down). ``amount`` 0 returns the image and draws nothing."""
    if amount <= 0:
        return image
    return scale_channels(image, np.exp(rng.uniform(-amount, amount, 3)))


def scale_channels(image: np.ndarray, gains) -> np.ndarray:
    """``image`` (h, w, 3) uint8 RGB with channel c multiplied by ``gains[c]``, rounded and
    clipped to 0-255: a white balance (``white_balance`` draws the gains at random)."""
    if image.dtype != np.uint8 or image.ndim != 3 or image.shape[2] != 3:
        raise InputError("image", "a (h, w, 3) uint8 RGB array", f"{image.dtype} {image.shape}")
    return np.clip(image.astype(np.float32) * np.asarray(gains, np.float32) + 0.5, 0, 255).astype(np.uint8)


def perturb_intensity(points: np.ndarray, rng: np.random.Generator, gain: float = 0.0, texture: float = 0.0,
                      texture_m: float = 1.0) -> np.ndarray:
    """A copy of ``points`` (N, >=4, ego frame) whose intensity (column 3) is multiplied by a
    frame gain exp(u), u ~ U[-gain, gain], and by exp(texture * f(x, y)), f a unit normal
    field on a lattice of ``texture_m`` metres (random phase) read bilinearly at each point,
    so nearby points share their factor; rounded and clipped to the integer 0-255 scale of
    nuScenes. Nothing is drawn for a term that is 0."""
    if texture_m <= 0:
        raise InputError("intensity_texture_m", "a correlation length > 0 metres", str(texture_m))
    out = points.copy()
    if len(out) == 0 or (gain <= 0 and texture <= 0):
        return out
    log_factor = np.zeros(len(out))
    if gain > 0:
        log_factor += rng.uniform(-gain, gain)
    if texture > 0:
        u = out[:, 0] / texture_m + rng.uniform(0, 1)
        v = out[:, 1] / texture_m + rng.uniform(0, 1)
        i0, j0 = np.floor(u).astype(np.int64), np.floor(v).astype(np.int64)
        lo_i, lo_j = int(i0.min()), int(j0.min())
        field = rng.standard_normal((int(i0.max()) - lo_i + 2, int(j0.max()) - lo_j + 2))
        a, b = i0 - lo_i, j0 - lo_j
        fu, fv = u - i0, v - j0
        f = (field[a, b] * (1 - fu) * (1 - fv) + field[a + 1, b] * fu * (1 - fv)
             + field[a, b + 1] * (1 - fu) * fv + field[a + 1, b + 1] * fu * fv)
        log_factor += texture * f
    out[:, 3] = np.clip(np.round(out[:, 3] * np.exp(log_factor)), 0, 255)
    return out


def augment(sample: dict, rng: np.random.Generator, cfg: AugmentConfig | None = None) -> dict:
    """A randomly augmented copy of ``sample`` (mirror, yaw, photometric per ``cfg``).

    The draws are made in a fixed order, so one ``rng`` state gives one result."""
    cfg = cfg or AugmentConfig()
    if not cfg.enabled:
        return sample
    do_mirror = rng.random() < cfg.mirror_prob
    yaw = np.radians(rng.uniform(-cfg.yaw_deg, cfg.yaw_deg)) if cfg.yaw_deg > 0 else 0.0
    out = mirror(sample) if do_mirror else _copy(sample)
    if yaw != 0.0:
        out = rotate_yaw(out, yaw)
    out["image"] = photometric(out["image"], rng, cfg.brightness, cfg.contrast, cfg.saturation)
    if cfg.white_balance > 0:
        out["image"] = white_balance(out["image"], rng, cfg.white_balance)
    if cfg.intensity_gain > 0 or cfg.intensity_texture > 0:
        out["points"] = perturb_intensity(out["points"], rng, cfg.intensity_gain, cfg.intensity_texture,
                                          cfg.intensity_texture_m)
    out["mirrored"] = bool(do_mirror) ^ bool(sample.get("mirrored", False))
    out["yaw"] = float(yaw) + float(sample.get("yaw", 0.0))
    return out
