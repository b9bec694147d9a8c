"""LiDAR branch: PointPillars (dynamic voxelisation) and the image-guided BEV prediction.

Points arrive as per-point features sorted by pillar (``runtime.pillars``); a PointNet
(linear + BN + ReLU) encodes each point, the mean per pillar (``pooling.pillar_mean``,
no scatter) forms the pillar BEV, and a three-stage 2D backbone (strides 1, 2, 2; each
stage projected, upsampled to full size and summed) gives the LiDAR BEV.

``BEVPrediction`` (feature-level fusion): encoder to a 1/4 bottleneck (with
``pred_full_resolution`` off, the first conv has stride 2 instead of conv + max-pool and
the last conv runs at 1/2 before the upsampling: 4x fewer FLOPs in those two), cross-attention
with Q = BEV tokens and K = V = image tokens (2D sine positional encodings added to both),
1x1 conv on the result, concatenated with the bottleneck, 3x3 conv, decoder back to full
size; its output is added to the input LiDAR BEV (a residual, which keeps the near-range
detail that max-unpooling keeps in the published design).
"""
from __future__ import annotations

import math

import torch
import torch.nn.functional as F
from torch import Tensor, nn

from superfusion.runtime.config import ModelConfig

from .backbones import conv_bn_relu
from .pooling import pillar_mean


class PointPillars(nn.Module):
    """(N, 15) sorted point features -> LiDAR BEV (B, lidar_out_channels, H, W)."""

    def __init__(self, cfg: ModelConfig):
        super().__init__()
        cp = cfg.pillar_channels
        c1, c2, c3 = cfg.lidar_channels
        co = cfg.lidar_out_channels
        self.pointnet = nn.Sequential(nn.Linear(cfg.point_features, cp, bias=False), nn.BatchNorm1d(cp), nn.ReLU(inplace=True))
        self.block1 = nn.Sequential(conv_bn_relu(cp, c1), conv_bn_relu(c1, c1))
        self.block2 = nn.Sequential(conv_bn_relu(c1, c2, stride=2), conv_bn_relu(c2, c2))
        self.block3 = nn.Sequential(conv_bn_relu(c2, c3, stride=2), conv_bn_relu(c3, c3))
        self.lateral = nn.ModuleList([conv_bn_relu(c, co, 1) for c in (c1, c2, c3)])
        self.out = conv_bn_relu(co, co, 3)
        self.H, self.W = cfg.bev_shape

    def forward(self, point_features: Tensor, bounds: Tensor, cell_map: Tensor, batch: int) -> Tensor:
        lin, bn, act = self.pointnet
        if self.training and point_features.shape[0] == 1 and type(bn) is nn.BatchNorm1d:
            # BatchNorm cannot take batch statistics of one point: use the running ones (a
            # synchronised BatchNorm, data-parallel training, takes them over every rank's points)
            p = act(F.batch_norm(lin(point_features), bn.running_mean, bn.running_var, bn.weight, bn.bias,
                                 False, 0.0, bn.eps))
        else:
            p = self.pointnet(point_features)
        x = pillar_mean(p, bounds, cell_map, batch, self.H, self.W)
        x1 = self.block1(x)
        x2 = self.block2(x1)
        x3 = self.block3(x2)
        y = self.lateral[0](x1)
        for lat, xi in ((self.lateral[1], x2), (self.lateral[2], x3)):
            y = y + F.interpolate(lat(xi), size=(self.H, self.W), mode="bilinear", align_corners=False)
        return self.out(y)


def sine_position(h: int, w: int, channels: int, temperature: float = 10000.0) -> Tensor:
    """2D sine positional encoding (channels, h, w): half the channels encode y, half x,
    each as interleaved sin / cos of (position + 0.5) / size * 2 pi at geometric frequencies."""
    c = channels // 2
    i = torch.arange(c, dtype=torch.float64)
    freq = temperature ** (2 * torch.div(i, 2, rounding_mode="floor") / c)
    ys = (torch.arange(h, dtype=torch.float64) + 0.5) / h * 2 * math.pi
    xs = (torch.arange(w, dtype=torch.float64) + 0.5) / w * 2 * math.pi

    def enc(t):
        a = t[:, None] / freq[None]
        return torch.where(i.long()[None] % 2 == 0, a.sin(), a.cos())  # (n, c)

    py = enc(ys)[:, None, :].expand(h, w, c)
    px = enc(xs)[None, :, :].expand(h, w, c)
    return torch.cat([py, px], dim=-1).permute(2, 0, 1).float().contiguous()


class CrossAttention(nn.Module):
    """Multi-head attention, queries (B, Nq, C), keys = values (B, Nk, C) (+ their pos. enc.)."""

    def __init__(self, channels: int, heads: int):
        super().__init__()
        self.heads = heads
        self.q = nn.Linear(channels, channels)
        self.k = nn.Linear(channels, channels)
        self.v = nn.Linear(channels, channels)
        self.proj = nn.Linear(channels, channels)

    def forward(self, q: Tensor, kv: Tensor, q_pos: Tensor, k_pos: Tensor) -> Tensor:
        B, Nq, C = q.shape
        Nk = kv.shape[1]
        h, d = self.heads, C // self.heads
        Q = self.q(q + q_pos).reshape(B, Nq, h, d).transpose(1, 2)
        K = self.k(kv + k_pos).reshape(B, Nk, h, d).transpose(1, 2)
        V = self.v(kv).reshape(B, Nk, h, d).transpose(1, 2)
        att = (Q @ K.transpose(-1, -2) / math.sqrt(d)).softmax(dim=-1)
        return self.proj((att @ V).transpose(1, 2).reshape(B, Nq, C))


class BEVPrediction(nn.Module):
    """Image-guided LiDAR BEV prediction (see module docstring). Shapes from the config."""

    def __init__(self, cfg: ModelConfig):
        super().__init__()
        cin, P = cfg.lidar_out_channels, cfg.pred_channels
        self.full = cfg.pred_full_resolution
        self.enc1 = conv_bn_relu(cin, P, stride=1 if self.full else 2)
        self.enc2 = conv_bn_relu(P, P)
        self.enc3 = conv_bn_relu(P, P)
        self.pool = nn.MaxPool2d(2, 2, ceil_mode=True)
        H, W = cfg.bev_shape
        self.sizes = [(H, W), (-(-H // 2), -(-W // 2)), (-(-H // 4), -(-W // 4))]
        self.use_attention = cfg.cross_attention
        if self.use_attention:
            hb, wb = self.sizes[2]
            ht, wt = cfg.token_size
            self.register_buffer("pos_bev", sine_position(hb, wb, P).flatten(1).t()[None], persistent=False)
            self.register_buffer("pos_img", sine_position(ht, wt, P).flatten(1).t()[None], persistent=False)
            self.attention = CrossAttention(P, cfg.attention_heads)
            self.post = conv_bn_relu(P, P, 1)
            self.fuse = conv_bn_relu(2 * P, P, 3)
        self.dec1 = conv_bn_relu(P, P)
        self.dec2 = conv_bn_relu(P, cin)

    def forward(self, lidar_bev: Tensor, tokens: Tensor | None) -> Tensor:
        x = self.enc1(lidar_bev)
        x = self.enc2(self.pool(x) if self.full else x)  # (B, P, H/2, W/2)
        b = self.enc3(self.pool(x))  # bottleneck (B, P, H/4, W/4)
        if self.use_attention:
            B, P, hb, wb = b.shape
            if tokens is None:
                raise ValueError("BEVPrediction: cross-attention needs the image tokens")
            q = b.flatten(2).transpose(1, 2)
            kv = tokens.flatten(2).transpose(1, 2)
            a = self.attention(q, kv, self.pos_bev, self.pos_img)
            a = self.post(a.transpose(1, 2).reshape(B, P, hb, wb))
            b = self.fuse(torch.cat([a, b], dim=1))
        y = F.interpolate(b, size=self.sizes[1], mode="bilinear", align_corners=False)
        y = self.dec1(y)
        if self.full:
            y = self.dec2(F.interpolate(y, size=self.sizes[0], mode="bilinear", align_corners=False))
        else:
            y = F.interpolate(self.dec2(y), size=self.sizes[0], mode="bilinear", align_corners=False)
        return lidar_bev + y
