"""BEV decoder: a ResNet-18-style trunk (stem stride 2, stages at 1/2, 1/4, 1/8) and three
heads, semantic / embedding / direction, EACH with its own two up-blocks (the public
implementation's direction head reuses the embedding head's up-block; not here, except in
the public architecture, which also upsamples with align_corners=True and concatenates
[skip, upsampled] as theirs does)."""
from __future__ import annotations

import torch
import torch.nn.functional as F
from torch import Tensor, nn

from superfusion.runtime.config import ModelConfig

from .backbones import BasicBlock, conv_bn_relu, make_stage


class Head(nn.Module):
    """up1: upsample the 1/8 map to the 1/2 skip, concat, two 3x3 convs; up2: upsample
    to full size, 3x3 conv, 1x1 conv to the head's outputs."""

    def __init__(self, c_deep: int, c_skip: int, c_up: int, c_head: int, c_out: int, public: bool = False,
                 first_block: bool = True):
        super().__init__()
        self.public = public
        if first_block:
            self.up1 = nn.Sequential(conv_bn_relu(c_deep + c_skip, c_up), conv_bn_relu(c_up, c_up))
        self.up2 = nn.Sequential(conv_bn_relu(c_up, c_head), nn.Conv2d(c_head, c_out, 1))

    def first(self, deep: Tensor, skip: Tensor) -> Tensor:
        x = F.interpolate(deep, size=skip.shape[-2:], mode="bilinear", align_corners=self.public)
        return self.up1(torch.cat([skip, x] if self.public else [x, skip], dim=1))

    def second(self, x: Tensor, size: tuple[int, int]) -> Tensor:
        return self.up2(F.interpolate(x, size=size, mode="bilinear", align_corners=self.public))

    def forward(self, deep: Tensor, skip: Tensor, size: tuple[int, int]) -> Tensor:
        return self.second(self.first(deep, skip), size)


class BEVDecoder(nn.Module):
    def __init__(self, cfg: ModelConfig, c_in: int):
        super().__init__()
        c1, c2, c3 = cfg.decoder_channels
        self.stem = conv_bn_relu(c_in, c1, cfg.decoder_stem_kernel, stride=2)
        self.layer1, _ = make_stage(BasicBlock, c1, c1, 2, 1)
        self.layer2, _ = make_stage(BasicBlock, c1, c2, 2, 2)
        self.layer3, _ = make_stage(BasicBlock, c2, c3, 2, 2)
        u, h = cfg.head_up_channels, cfg.head_channels
        self.public = cfg.architecture == "public"
        self.semantic = Head(c3, c1, u, h, cfg.num_classes, self.public)
        self.embedding = Head(c3, c1, u, h, cfg.embedding_dim, self.public)
        self.direction = Head(c3, c1, u, h, cfg.direction_bins, self.public, first_block=not self.public)
        self.size = cfg.bev_shape

    def forward(self, x: Tensor) -> tuple[Tensor, Tensor, Tensor]:
        skip = self.layer1(self.stem(x))
        deep = self.layer3(self.layer2(skip))
        if self.public:  # the direction head takes the embedding head's first up-block
            e = self.embedding.first(deep, skip)
            return (self.semantic(deep, skip, self.size), self.embedding.second(e, self.size),
                    self.direction.second(e, self.size))
        return (self.semantic(deep, skip, self.size), self.embedding(deep, skip, self.size),
                self.direction(deep, skip, self.size))
