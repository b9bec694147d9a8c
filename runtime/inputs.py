"""Sensor data -> the network's input arrays (numpy only).

The one preprocessing path shared by training (``export.data``), the ONNX export's
parity checks and the ONNX engine (``runtime.engine``). A sample is (image uint8
(h, w, 3) at ``config.image_size``, the intrinsics K (3, 3) for that size, cam_to_ego
(4, 4), points (N, 5) [x, y, z, intensity, dt] in the ego frame). With
``config.preprocessing == "public"`` the depth channel, the frustum and the pillars follow
the authors' conventions (``runtime.public``); the image and K must then come from
``network_image(..., preprocessing="public")``. With ``config.horizon_blur`` the rows above the
far end of the map are blurred here (``preprocess.blur_above_ground_row``), so training and
inference see the same image.
"""
from __future__ import annotations

import numpy as np

from . import public
from .config import ModelConfig
from .errors import InputError
from .frustum import FrustumCache, batch_frustum, frustum_index
from .pillars import batch_pillars, pillarize
from .preprocess import blur_above_ground_row, normalize_image, sparse_depth_image


def network_inputs(samples, config: ModelConfig, cache: FrustumCache | None = None) -> dict[str, np.ndarray]:
    """Batch of samples [(image, K, cam_to_ego, points_ego), ...] -> dict of arrays named
    as ``SuperFusion.INPUTS`` (float32 / int64). A sample may carry a fifth item, the
    camera image's size (W0, H0) before the resize: the public preprocessing's frustum is
    then the authors' arithmetic bit for bit (``runtime.frustum.frustum_index``)."""
    w, h = config.image_size
    depth_image = public.depth_image if config.preprocessing == "public" else sparse_depth_image
    images, depths, fr, pi = [], [], [], []
    for image, K, cam_to_ego, points, *rest in samples:
        source_size = tuple(rest[0]) if rest else None
        if image.shape[:2] != (h, w):
            raise InputError("image", f"(h, w) = {(h, w)} (resize with runtime.preprocess.camera_inputs)",
                             str(image.shape[:2]))
        if config.horizon_blur:
            image = blur_above_ground_row(image, K, cam_to_ego, config.x_range[1], config.horizon_blur)
        images.append(normalize_image(image))
        depths.append(depth_image(points, K, cam_to_ego, (w, h))[None])
        fr.append(cache(K, cam_to_ego, source_size) if cache is not None
                  else frustum_index(K, cam_to_ego, config, source_size))
        pi.append(pillarize(points, config))
    out = {"image": np.stack(images), "sparse_depth": np.stack(depths)}
    out.update(batch_pillars(pi).arrays())
    out.update(batch_frustum(fr, config).arrays())
    return out
