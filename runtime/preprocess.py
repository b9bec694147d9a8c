"""Preprocessing shared by training and inference (one code path: parity by construction).

Everything here is numpy/opencv; the network (export/) and the ONNX engine (runtime/)
both call these functions on a ``Frame``. ``preprocessing="public"`` (a model's
``ModelConfig.preprocessing``) gives the authors' conventions instead (``runtime.public``:
Pillow's bicubic resize of the whole image, their intrinsics scaling and depth channel).
"""
from __future__ import annotations

import cv2
import numpy as np

from . import kernels, public
from .config import PREPROCESSINGS
from .errors import InputError
from .geometry import invert_transform, transform_points
from .types import Calibration, Frame

IMAGENET_MEAN = np.array([0.485, 0.456, 0.406], dtype=np.float32)
IMAGENET_STD = np.array([0.229, 0.224, 0.225], dtype=np.float32)


def one_thread_numpy_blas() -> None:
    """Run numpy's BLAS (OpenBLAS) on one thread in this process. Preprocessing's matrix
    products are (N, 3) x (3, 3): extra BLAS threads only spin-wait, and on a loaded 2-core
    machine they doubled to quadrupled the CPU time of ``Engine.prepare`` (bench/README.md).
    The results are the same for any thread count (OpenBLAS splits the rows, not the sums).
    Torch's own BLAS (MKL) and the inference backends' threads are left as they are."""
    from threadpoolctl import ThreadpoolController

    ThreadpoolController().select(internal_api="openblas").limit(limits=1)


def resize_intrinsics(K: np.ndarray, src_size: tuple[int, int], dst_size: tuple[int, int]) -> np.ndarray:
    """Intrinsics (3, 3) of an image resized (no crop) from src (w, h) to dst (w, h) pixels.

    Pixel centres are kept aligned: u' = (u + 0.5) * sx - 0.5, as ``cv2.resize`` samples.
    """
    sx = dst_size[0] / src_size[0]
    sy = dst_size[1] / src_size[1]
    S = np.array([[sx, 0, 0.5 * sx - 0.5], [0, sy, 0.5 * sy - 0.5], [0, 0, 1]])
    return S @ np.asarray(K, dtype=np.float64)


def resize_image(image: np.ndarray, size: tuple[int, int]) -> np.ndarray:
    """RGB uint8 image resized to ``size`` = (width, height) pixels (area filter when shrinking)."""
    if image.shape[1] == size[0] and image.shape[0] == size[1]:
        return image
    shrink = size[0] < image.shape[1]
    return cv2.resize(image, size, interpolation=cv2.INTER_AREA if shrink else cv2.INTER_LINEAR)


def crop_rows(size: tuple[int, int], crop: tuple[float, float]) -> tuple[int, int]:
    """Source rows [r0, r1) kept by a (top, bottom) crop in fractions of the height."""
    H = int(size[1])
    r0 = int(round(crop[0] * H))
    r1 = max(int(round(crop[1] * H)), r0 + 1)
    return r0, min(r1, H)


def _preprocessing(preprocessing: str, crop: tuple[float, float]) -> bool:
    """True for the authors' conventions; the value and the crop checked."""
    if preprocessing not in PREPROCESSINGS:
        raise InputError("preprocessing", f"one of {PREPROCESSINGS}", repr(preprocessing))
    if preprocessing == "public" and tuple(crop) != (0.0, 1.0):
        raise InputError("image_crop", "(0, 1) with the public preprocessing (it resizes the whole image)",
                         str(tuple(crop)))
    return preprocessing == "public"


def network_image(image: np.ndarray, K: np.ndarray, size: tuple[int, int],
                  crop: tuple[float, float] = (0.0, 1.0), preprocessing: str = "project"
                  ) -> tuple[np.ndarray, np.ndarray]:
    """The network's view of a camera image: rows ``crop`` (fractions of the height, top and
    bottom) kept, then resized (no further crop) to ``size`` = (w, h). Returns the image
    (h, w, 3) uint8 and its intrinsics (3, 3). ``preprocessing="public"``: the authors'
    resize of the whole image (``runtime.public.network_image``)."""
    if _preprocessing(preprocessing, crop):
        return public.network_image(image, K, size)
    src = (image.shape[1], image.shape[0])
    K = np.asarray(K, dtype=np.float64)
    if tuple(crop) != (0.0, 1.0):
        r0, r1 = crop_rows(src, crop)
        image = image[r0:r1]
        K = K.copy()
        K[1, 2] -= r0
        src = (src[0], r1 - r0)
    return resize_image(image, size), resize_intrinsics(K, src, size)


def ground_row(K: np.ndarray, cam_to_ego: np.ndarray, distance_m: float) -> float:
    """The image row (pixels from the top, for intrinsics ``K``) of the ground (ego z = 0)
    ``distance_m`` straight ahead of the ego origin; -inf when that point is behind the camera."""
    uv, depth = project_to_image(np.array([[float(distance_m), 0.0, 0.0]]), K, cam_to_ego)
    return float(uv[0, 1]) if depth[0] > 0 else -np.inf


def blur_above_ground_row(image: np.ndarray, K: np.ndarray, cam_to_ego: np.ndarray, distance_m: float,
                          sigma: float) -> np.ndarray:
    """``image`` (h, w, 3) uint8 with the rows above ``ground_row(K, cam_to_ego, distance_m)``
    replaced by the Gaussian blur (``sigma`` pixels) of the whole image: what lies above the
    far end of the map (sky, buildings, far traffic) keeps its colours and light and loses
    its structure. ``sigma`` 0 (or a row at the top) returns ``image`` itself."""
    if sigma <= 0:
        return image
    cut = int(np.clip(np.ceil(ground_row(K, cam_to_ego, distance_m)), 0, image.shape[0]))
    if cut == 0:
        return image
    out = image.copy()
    out[:cut] = cv2.GaussianBlur(image, (0, 0), float(sigma))[:cut]
    return out


def _normalize_lut() -> np.ndarray:
    """(1, 256, 3) float32: the normalised value of each uint8 level per channel, computed
    with the same float32 operations as the formula, so a lookup equals it bit for bit."""
    levels = np.repeat(np.arange(256, dtype=np.float32)[:, None], 3, axis=1)
    return ((levels / 255.0 - IMAGENET_MEAN) / IMAGENET_STD).astype(np.float32)[None]


_NORMALIZE_LUT = _normalize_lut()


def normalize_image(image: np.ndarray) -> np.ndarray:
    """uint8 (H, W, 3) RGB -> float32 (3, H, W), ImageNet mean/std: ((x / 255) - mean) / std
    in float32, as one table lookup per pixel (cv2.LUT)."""
    image = np.asarray(image)
    if image.dtype != np.uint8 or image.ndim != 3 or image.shape[2] != 3:
        raise InputError("image", "an RGB uint8 array (H, W, 3)", f"{image.dtype} {image.shape}")
    x = cv2.LUT(np.ascontiguousarray(image), _NORMALIZE_LUT)
    return np.ascontiguousarray(x.transpose(2, 0, 1))


def points_in_ego(frame: Frame) -> np.ndarray:
    """The frame's points (N, 5) float32 with xyz in the ego frame."""
    pts = np.asarray(frame.points, dtype=np.float32)
    if frame.points_frame == "ego" or len(pts) == 0:
        return pts
    return transform_points(frame.calibration.lidar_to_ego, pts).astype(np.float32)


def project_to_image(points_ego: np.ndarray, K: np.ndarray, cam_to_ego: np.ndarray):
    """Project ego points (N, >=3) through a camera.

    Returns (uv (N, 2) float pixels, depth (N,) metres along the optical axis)."""
    cam = transform_points(invert_transform(cam_to_ego), np.asarray(points_ego, dtype=np.float64)[:, :3])
    depth = cam[:, 2]
    with np.errstate(divide="ignore", invalid="ignore"):
        uvw = cam @ np.asarray(K, dtype=np.float64).T
        uv = uvw[:, :2] / uvw[:, 2:3]
    return uv, depth


def sparse_depth_image(
    points_ego: np.ndarray,
    K: np.ndarray,
    cam_to_ego: np.ndarray,
    size: tuple[int, int],
    min_depth: float = 0.5,
    max_depth: float = 200.0,
) -> np.ndarray:
    """Sparse depth (H, W) float32 metres, 0 where no point: LiDAR projected into an image
    of ``size`` = (w, h) with intrinsics ``K`` (for that size); the nearest point wins."""
    w, h = size
    out = np.zeros((h, w), dtype=np.float32)
    if len(points_ego) == 0:
        return out
    T_ce = invert_transform(cam_to_ego)
    pts = np.asarray(points_ego)
    p = pts[:, :3]
    P = np.asarray(K, dtype=np.float64) @ T_ce[:3, :]  # the projection, for the first cut
    if kernels.available() and p.dtype in (np.float32, np.float64):
        # the same first cut, compiled (one pass, no temporaries), for float64 points too
        p = pts[kernels.compiled().image_candidates(np.ascontiguousarray(pts), P, min_depth, max_depth, w, h), :3]
    elif p.dtype == np.float32:
        # a cheap first cut in float32: in front and within 2 pixels of the image (float32
        # errors stay far below these margins); the exact float64 tests below decide
        P = P.astype(np.float32)
        with np.errstate(divide="ignore", invalid="ignore", over="ignore"):  # NaN / inf points fail the tests
            q = p @ P[:, :3].T + P[:, 3]
            qz = q[:, 2]
            near = (qz > min_depth - 0.05) & (qz < max_depth + 0.05)
            near &= (q[:, 0] > -2.0 * qz) & (q[:, 0] < (w + 2.0) * qz)
            near &= (q[:, 1] > -2.0 * qz) & (q[:, 1] < (h + 2.0) * qz)
        p = p[near]
    p = p.astype(np.float64)
    # depth first (one dot product a point), then project only the points in front: the
    # same arithmetic per kept point as projecting them all, at a third of the cost
    z = p @ T_ce[2, :3] + T_ce[2, 3]
    front = np.flatnonzero((z > min_depth - 1e-3) & (z < max_depth + 1e-3))  # exact test below
    uv, depth = project_to_image(p[front], K, cam_to_ego)
    ok = (depth > min_depth) & (depth < max_depth) & np.isfinite(uv).all(axis=1)
    u = np.floor(uv[ok, 0] + 0.5).astype(np.int64)
    v = np.floor(uv[ok, 1] + 0.5).astype(np.int64)
    d = depth[ok]
    if kernels.available():  # the nearest per pixel in one compiled pass, the same image
        return kernels.compiled().nearest_depth(u, v, d, w, h)
    inside = (u >= 0) & (u < w) & (v >= 0) & (v < h)
    u, v, d = u[inside], v[inside], d[inside]
    # nearest wins: write far-to-near so the last write per pixel is the nearest
    order = np.argsort(-d, kind="stable")
    out[v[order], u[order]] = d[order]
    return out


def camera_inputs(frame: Frame, size: tuple[int, int], crop: tuple[float, float] = (0.0, 1.0),
                  preprocessing: str = "project"):
    """Cropped and resized image (``network_image``), its intrinsics and the sparse depth of
    a frame at ``size`` = (w, h); ``preprocessing="public"``: the authors' image and depth
    channel (``runtime.public``).

    Returns (image uint8 (h, w, 3), K (3, 3), sparse depth (h, w) metres)."""
    calib: Calibration = frame.calibration
    img, K = network_image(frame.image, calib.intrinsics, size, crop, preprocessing)
    if preprocessing == "public":
        return img, K, public.depth_image(points_in_ego(frame), K, calib.cam_to_ego, size)
    depth = sparse_depth_image(points_in_ego(frame), K, calib.cam_to_ego, size)
    return img, K, depth


#: test-time sensor ablations (``ablate``)
ABLATIONS = ("camera", "lidar")


def ablate(frame: Frame, sensor: str | None) -> Frame:
    """A copy of ``frame`` without one sensor, for modality checks: ``"camera"`` gives an
    all-black image (same size), ``"lidar"`` no points (so no sparse depth either);
    ``None`` returns the frame unchanged."""
    import dataclasses

    if sensor is None:
        return frame
    if sensor == "camera":
        return dataclasses.replace(frame, image=np.zeros_like(frame.image))
    if sensor == "lidar":
        return dataclasses.replace(frame, points=np.zeros((0, 5), np.float32))
    raise InputError("ablate", f"one of {ABLATIONS}", repr(sensor))
