"""Sensor data -> the network's input tensors (the numpy work is all in runtime/).

``network_inputs`` is torch-free and is what the ONNX runtime feeds too; ``to_tensors``
only wraps the arrays. A sample is (image uint8 (h, w, 3) at ``config.image_size``, the
intrinsics K (3, 3) for that size, cam_to_ego (4, 4), points (N, 5) in the ego frame).
"""
from __future__ import annotations

import numpy as np

from superfusion.runtime.config import ModelConfig
from superfusion.runtime.errors import InputError
from superfusion.runtime.frustum import FrustumCache, batch_frustum, frustum_index
from superfusion.runtime.pillars import batch_pillars, pillarize
from superfusion.runtime.preprocess import normalize_image, sparse_depth_image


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


def to_tensors(arrays: dict[str, np.ndarray]):
    """dict of arrays -> dict of torch tensors (shared memory)."""
    import torch

    return {k: torch.from_numpy(np.ascontiguousarray(v)) for k, v in arrays.items()}
