"""BEV-level fusion: a learned flow field warps the camera BEV onto the LiDAR BEV.

flow = conv3x3(conv1x1+BN+ReLU(concat(camera BEV, LiDAR BEV))) in BEV pixels
(channel 0 along W / x, channel 1 along H / y), zero-initialised so that the warp
starts as the identity; the camera BEV is resampled at (cell centre + flow) with
``grid_sample`` (bilinear, zeros padding, align_corners=False: ORT's fast CPU path).
"""
from __future__ import annotations

import torch
import torch.nn.functional as F
from torch import Tensor, nn

from .backbones import conv_bn_relu


def base_grid(H: int, W: int) -> Tensor:
    """(1, H, W, 2) normalised [x, y] coordinates of the cell centres (align_corners=False)."""
    ys = (2 * torch.arange(H, dtype=torch.float32) + 1) / H - 1
    xs = (2 * torch.arange(W, dtype=torch.float32) + 1) / W - 1
    gy, gx = torch.meshgrid(ys, xs, indexing="ij")
    return torch.stack([gx, gy], dim=-1)[None]


class BEVAlign(nn.Module):
    def __init__(self, c_camera: int, c_lidar: int, H: int, W: int, hidden: int = 128):
        super().__init__()
        self.hidden = conv_bn_relu(c_camera + c_lidar, hidden, 1)
        self.flow = nn.Conv2d(hidden, 2, 3, padding=1)
        nn.init.zeros_(self.flow.weight)
        assert self.flow.bias is not None
        nn.init.zeros_(self.flow.bias)
        self.register_buffer("grid", base_grid(H, W), persistent=False)
        self.register_buffer("to_norm", torch.tensor([2.0 / W, 2.0 / H]), persistent=False)

    def forward(self, camera_bev: Tensor, lidar_bev: Tensor) -> Tensor:
        """Camera BEV (B, C, H, W) resampled onto the LiDAR BEV's cells."""
        flow = self.flow(self.hidden(torch.cat([camera_bev, lidar_bev], dim=1)))
        g = self.grid + flow.permute(0, 2, 3, 1) * self.to_norm
        return F.grid_sample(camera_bev, g, mode="bilinear", padding_mode="zeros", align_corners=False)
