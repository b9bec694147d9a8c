"""The SuperFusion network and its factory from a ``ModelConfig``.

``forward`` takes plain tensors only (so one ONNX graph covers everything, pooling
included); names are ``SuperFusion.INPUTS``:

- image (B, 3, h, w) float32, ImageNet-normalised (``runtime.preprocess.normalize_image``)
- sparse_depth (B, 1, h, w) float32 metres, 0 = no LiDAR return
- point_features (N, 15), pillar_bounds (P + 1,), pillar_cell_map (B*H*W,)  (``runtime.pillars``)
- frustum_depth_index (M,), frustum_feature_index (M,), frustum_bounds (U + 1,),
  frustum_cell_map (B*H*W,)  (``runtime.frustum``; per calibration, so any rig works)

and returns a dict of logits: semantic (B, 4, H, W), embedding (B, 16, H, W),
direction (B, 37, H, W) and, with a camera, depth (B, D + 1, h_f, w_f). Inputs a
variant does not use are accepted and ignored.
"""
from __future__ import annotations

import torch
from torch import Tensor, nn

from superfusion.runtime.config import ModelConfig, preset

from .align import BEVAlign
from .backbones import conv_bn_relu
from .camera import CameraBranch
from .decoder import BEVDecoder
from .lidar import BEVPrediction, PointPillars
from .public import PublicAlign, PublicCamera, PublicPillars, PublicPrediction

OUTPUTS = ("semantic", "embedding", "direction", "depth")


class DynamicFuser(nn.Module):
    """BEVFusion-PKU's dynamic fusion: a 3x3 conv + BN + ReLU over the concatenated BEVs
    (static fusion), then each channel scaled by a sigmoid gate computed from the global
    average of the fused map (adaptive feature selection)."""

    def __init__(self, channels: int):
        super().__init__()
        self.static = conv_bn_relu(channels, channels, 3)
        self.gate = nn.Conv2d(channels, channels, 1)

    def forward(self, x: Tensor) -> Tensor:
        f = self.static(x)
        return f * torch.sigmoid(self.gate(f.mean(dim=(2, 3), keepdim=True)))


class SuperFusion(nn.Module):
    INPUTS = ("image", "sparse_depth", "point_features", "pillar_bounds", "pillar_cell_map",
              "frustum_depth_index", "frustum_feature_index", "frustum_bounds", "frustum_cell_map")

    def __init__(self, cfg: ModelConfig):
        super().__init__()
        self.cfg = cfg.validate()
        public = cfg.architecture == "public"  # the authors' network (export/public.py)
        c_bev = 0
        self.camera: nn.Module | None = (PublicCamera(cfg) if public else CameraBranch(cfg)) if cfg.use_camera else None
        c_bev += cfg.context_channels if cfg.use_camera else 0
        self.lidar: nn.Module | None = (PublicPillars(cfg) if public else PointPillars(cfg)) if cfg.use_lidar else None
        c_bev += cfg.lidar_out_channels if cfg.use_lidar else 0
        self.prediction: nn.Module | None = ((PublicPrediction(cfg) if public else BEVPrediction(cfg))
                                             if cfg.lidar_prediction else None)
        H, W = cfg.bev_shape
        align = PublicAlign if public else BEVAlign
        self.align = (align(cfg.context_channels, cfg.lidar_out_channels, H, W,
                            hidden=cfg.lidar_out_channels) if cfg.bev_alignment else None)
        # BEVFusion's ConvFuser: a 3x3 conv + BN + ReLU over the concatenated BEVs
        # (or BEVFusion-PKU's dynamic fuser, the paper's DynamicAlign)
        self.fuser = (conv_bn_relu(c_bev, c_bev, 3) if cfg.fuser == "conv"
                      else DynamicFuser(c_bev) if cfg.fuser == "dynamic" else None)
        self.decoder = BEVDecoder(cfg, c_bev)

    def forward(self, image: Tensor, sparse_depth: Tensor, point_features: Tensor, pillar_bounds: Tensor,
                pillar_cell_map: Tensor, frustum_depth_index: Tensor, frustum_feature_index: Tensor,
                frustum_bounds: Tensor, frustum_cell_map: Tensor) -> dict[str, Tensor]:
        B = image.shape[0]
        out: dict[str, Tensor] = {}
        parts = []
        cam = tokens = None
        if self.camera is not None:
            cam, depth, tokens = self.camera(image, sparse_depth, frustum_depth_index, frustum_feature_index,
                                             frustum_bounds, frustum_cell_map)
            if depth is not None:
                out["depth"] = depth
        if self.lidar is not None:
            lid = self.lidar(point_features, pillar_bounds, pillar_cell_map, B)
            if self.prediction is not None:
                lid = self.prediction(lid, tokens)
            if cam is not None and self.align is not None:
                cam = self.align(cam, lid)
            parts = [p for p in (cam, lid) if p is not None]
        else:
            assert cam is not None  # validated: at least one sensor
            parts = [cam]
        fused = parts[0] if len(parts) == 1 else torch.cat(parts, dim=1)
        if self.fuser is not None:
            fused = self.fuser(fused)
        out["semantic"], out["embedding"], out["direction"] = self.decoder(fused)
        return out


class ExportWrapper(nn.Module):
    """The model with a tuple output (semantic, embedding, direction[, depth]) for ONNX."""

    def __init__(self, model: SuperFusion):
        super().__init__()
        self.model = model

    def forward(self, image: Tensor, sparse_depth: Tensor, point_features: Tensor, pillar_bounds: Tensor,
                pillar_cell_map: Tensor, frustum_depth_index: Tensor, frustum_feature_index: Tensor,
                frustum_bounds: Tensor, frustum_cell_map: Tensor):
        out = self.model(image, sparse_depth, point_features, pillar_bounds, pillar_cell_map,
                         frustum_depth_index, frustum_feature_index, frustum_bounds, frustum_cell_map)
        return tuple(out[k] for k in OUTPUTS if k in out)


def build_model(cfg: ModelConfig | str, variant: str = "superfusion") -> SuperFusion:
    """A freshly initialised network from a config or a preset name (with a variant)."""
    if isinstance(cfg, str):
        cfg = preset(cfg, variant)
    return SuperFusion(cfg)


def count_parameters(model: nn.Module) -> int:
    return sum(p.numel() for p in model.parameters())
