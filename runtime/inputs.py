"""Sensor data -> the network's input arrays (numpy only).

The one preprocessing path shared by training (``export.data``), the ONNX export's
parity checks and the ONNX engine (``runtime.engine``). A sample is (image uint8
(h, w, 3) at ``config.image_size``, the intrinsics K (3, 3) for that size, cam_to_ego
(4, 4), points (N, 5) [x, y, z, intensity, dt] in the ego frame).
"""
from __future__ import annotations

import numpy as np

from .config import ModelConfig
from .errors import InputError
from .frustum import FrustumCache, batch_frustum, frustum_index
from .pillars import batch_pillars, pillarize
from .preprocess import normalize_image, sparse_depth_image


def network_inputs(samples, config: ModelConfig, cache: FrustumCache | None = None) -> dict[str, np.ndarray]:
    """Batch of samples [(image, K, cam_to_ego, points_ego), ...] -> dict of arrays named
    as ``SuperFusion.INPUTS`` (float32 / int64)."""
    w, h = config.image_size
    images, depths, fr, pi = [], [], [], []
    for image, K, cam_to_ego, points in samples:
        if image.shape[:2] != (h, w):
            raise InputError("image", f"(h, w) = {(h, w)} (resize with runtime.preprocess.camera_inputs)",
                             str(image.shape[:2]))
        images.append(normalize_image(image))
        depths.append(sparse_depth_image(points, K, cam_to_ego, (w, h))[None])
        fr.append(cache(K, cam_to_ego) if cache is not None else frustum_index(K, cam_to_ego, config))
        pi.append(pillarize(points, config))
    out = {"image": np.stack(images), "sparse_depth": np.stack(depths)}
    out.update(batch_pillars(pi).arrays())
    out.update(batch_frustum(fr, config).arrays())
    return out
