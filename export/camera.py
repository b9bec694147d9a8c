"""Camera branch: RGB (+ sparse LiDAR depth) -> context, depth distribution, LSS lift into BEV.

Data-level fusion: with ``config.depth_prior`` the trunk's first conv takes a 4th
channel, the sparse LiDAR depth scaled to clip(depth_m / depth_prior_scale, 0, 1)
(0 = no LiDAR return; the network input is metres, the scaling happens in the graph).
The paper's alternatives (its Table V): ``depth_prior_values="bin"`` puts the centre of
each return's depth bin there instead of its depth; ``depth_prior_input="encoder"`` runs
the RGB image and the scaled depth through a small conv encoder each (3x3 conv + BN +
ReLU) and feeds the trunk their concatenation instead of a 4-channel image.
"""
from __future__ import annotations

import torch
import torch.nn.functional as F
from torch import Tensor, nn

from superfusion.runtime.config import ModelConfig
from superfusion.runtime.errors import ConfigError

from .backbones import ASPP, EfficientNetLite0, ResNet, conv_bn_relu
from .pooling import lift_splat


class MLPView(nn.Module):
    """HDMapNet's view transformer (no depth, no calibration in the graph): the context
    map pooled to a small front view (h_v, w_v), each channel's front view mapped to a
    coarse BEV (H/4, W/4) by a shared two-layer MLP over positions, then upsampled to
    the BEV grid. For one fixed front camera the MLP learns the rig's geometry itself."""

    def __init__(self, view_size: tuple[int, int], bev_shape: tuple[int, int]):
        super().__init__()
        self.view_size = (int(view_size[0]), int(view_size[1]))
        H, W = bev_shape
        self.coarse = (-(-H // 4), -(-W // 4))
        n_in, n_out = self.view_size[0] * self.view_size[1], self.coarse[0] * self.coarse[1]
        self.mlp = nn.Sequential(nn.Linear(n_in, n_out), nn.ReLU(inplace=True), nn.Linear(n_out, n_out))
        self.size = (H, W)

    def forward(self, ctx: Tensor) -> Tensor:
        B, C = ctx.shape[:2]
        v = F.adaptive_avg_pool2d(ctx, self.view_size).flatten(2)  # (B, C, h_v * w_v)
        bev = self.mlp(v).reshape(B, C, *self.coarse)
        return F.interpolate(bev, size=self.size, mode="bilinear", align_corners=False)


def make_trunk(cfg: ModelConfig, in_channels: int) -> ResNet | EfficientNetLite0:
    """The camera trunk ``cfg.camera_backbone`` names: a ResNet (``camera_width``,
    ``camera_dilated``) or EfficientNet-Lite0 (fixed widths), each with ``.strides``,
    ``.channels`` and a forward returning the stage outputs at strides 4, 8, 16, 32. An
    EfficientNet-Lite0 built inside ``export.imagenet.imagenet_init()`` (training from
    scratch) takes the ImageNet weights of the ``imagenet`` extra."""
    if cfg.camera_backbone == "efficientnet-lite0":
        from .imagenet import init_active, load_efficientnet_lite0

        trunk = EfficientNetLite0(in_channels)
        if init_active():
            load_efficientnet_lite0(trunk)
        return trunk
    return ResNet(cfg.camera_backbone, in_channels, cfg.camera_width, cfg.camera_dilated)


class CameraBranch(nn.Module):
    """image (B, 3, h, w) normalised, sparse depth (B, 1, h, w) metres ->
    (camera BEV (B, C_F, H, W), depth logits (B, D + 1, h_f, w_f) or None with the MLP
    view, image tokens or None).

    Context F comes from the trunk stage at ``feature_stride`` (1x1 conv to C_F); the
    depth head (ASPP or a 3x3 conv on the last stage, upsampled and joined with that
    stage) predicts D bins + 1 invalid class; softmax over D + 1, invalid dropped,
    outer product D x F sum-pooled into the BEV cells (``pooling.lift_splat``)."""

    def __init__(self, cfg: ModelConfig):
        super().__init__()
        self.cfg = cfg
        self.depth_prior = cfg.depth_prior
        self.scale = float(cfg.depth_prior_scale)
        self.prior_bins = cfg.depth_prior and cfg.depth_prior_values == "bin"
        self.depth_min, self.depth_step = float(cfg.depth_min), float(cfg.depth_step)
        encoders = cfg.depth_prior and cfg.depth_prior_input == "encoder"
        c_enc = cfg.depth_encoder_channels
        self.rgb_encoder = conv_bn_relu(3, c_enc, 3) if encoders else None
        self.depth_encoder = conv_bn_relu(1, c_enc, 3) if encoders else None
        c_in = 2 * c_enc if encoders else 4 if cfg.depth_prior else 3
        self.trunk = make_trunk(cfg, c_in)
        if cfg.feature_stride not in self.trunk.strides:
            raise ConfigError(f"feature_stride: expected one of the trunk's strides {self.trunk.strides}, "
                              f"got {cfg.feature_stride}")
        self.feature_stage = self.trunk.strides.index(cfg.feature_stride)
        c_feat, c_deep = self.trunk.channels[self.feature_stage], self.trunk.channels[-1]
        self.context = nn.Conv2d(c_feat, cfg.context_channels, 1)
        a = cfg.aspp_channels
        self.view = MLPView(cfg.mlp_view_size, cfg.bev_shape) if cfg.camera_view == "mlp" else None
        if self.view is not None:  # the deepest stage joins the context (no depth head uses it)
            self.deep_context = nn.Conv2d(c_deep, cfg.context_channels, 1)
        else:
            self.depth_deep = ASPP(c_deep, a) if cfg.depth_head == "aspp" else conv_bn_relu(c_deep, a, 3)
            self.depth_out = nn.Sequential(conv_bn_relu(a + c_feat, a, 3), nn.Conv2d(a, cfg.depth_classes, 1))
        # image tokens from the last trunk stage at the token stride (the last stage by default)
        ts = min(cfg.token_stride, cfg.trunk_stride)
        if ts not in self.trunk.strides:
            raise ConfigError(f"token_stride: expected one of the trunk's strides {self.trunk.strides}, got {ts}")
        self.token_stage = len(self.trunk.strides) - 1 - self.trunk.strides[::-1].index(ts)
        self.tokens = (nn.Conv2d(self.trunk.channels[self.token_stage], cfg.pred_channels, 1)
                       if cfg.lidar_prediction and cfg.cross_attention else None)
        self.H, self.W = cfg.bev_shape
        self.D = cfg.n_depth_bins

    def forward(self, image: Tensor, sparse_depth: Tensor, depth_index: Tensor, feature_index: Tensor,
                bounds: Tensor, cell_map: Tensor):
        x = image
        if self.depth_prior:
            d = sparse_depth
            if self.prior_bins:  # the centre of the depth bin of each return (0 stays 0: no return)
                k = torch.floor((d - self.depth_min) / self.depth_step).clamp(0.0, float(self.D - 1))
                d = (self.depth_min + (k + 0.5) * self.depth_step) * (d > 0).to(d.dtype)
            prior = (d / self.scale).clamp(0.0, 1.0)
            if self.rgb_encoder is not None and self.depth_encoder is not None:
                x = torch.cat([self.rgb_encoder(image), self.depth_encoder(prior)], dim=1)
            else:
                x = torch.cat([image, prior], dim=1)
        feats = self.trunk(x)
        f, deep = feats[self.feature_stage], feats[-1]
        ctx = self.context(f)
        tokens = self.tokens(feats[self.token_stage]) if self.tokens is not None else None
        if self.view is not None:  # HDMapNet's MLP view transformer: no depth distribution
            deep_ctx = F.interpolate(self.deep_context(deep), size=ctx.shape[-2:], mode="bilinear", align_corners=False)
            return self.view(ctx + deep_ctx), None, tokens
        d = self.depth_deep(deep)
        if d.shape[-2:] != f.shape[-2:]:
            d = F.interpolate(d, size=f.shape[-2:], mode="bilinear", align_corners=False)
        depth_logits = self.depth_out(torch.cat([d, f], dim=1))
        prob = depth_logits.softmax(dim=1)[:, : self.D]
        bev = lift_splat(prob, ctx, depth_index, feature_index, bounds, cell_map, self.H, self.W)
        return bev, depth_logits, tokens
