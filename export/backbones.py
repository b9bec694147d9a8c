"""Plain-torch ResNet trunks and a DeepLabV3-style ASPP head (torchvision is not usable here).

All convolutions use "same" padding, so a stride-s stage maps a size n to ceil(n / s).
"""
from __future__ import annotations

import torch
import torch.nn.functional as F
from torch import Tensor, nn


def conv_bn_relu(cin: int, cout: int, k: int = 3, stride: int = 1, dilation: int = 1, relu: bool = True) -> nn.Sequential:
    """k x k conv (same padding, no bias) + BatchNorm (+ ReLU)."""
    layers = [nn.Conv2d(cin, cout, k, stride, padding=dilation * (k // 2), dilation=dilation, bias=False),
              nn.BatchNorm2d(cout)]
    if relu:
        layers.append(nn.ReLU(inplace=True))
    return nn.Sequential(*layers)


class BasicBlock(nn.Module):
    expansion = 1

    def __init__(self, cin: int, width: int, stride: int = 1, dilation: int = 1):
        super().__init__()
        cout = width * self.expansion
        self.body = nn.Sequential(conv_bn_relu(cin, width, 3, stride, dilation),
                                  conv_bn_relu(width, cout, 3, 1, dilation, relu=False))
        self.skip = (conv_bn_relu(cin, cout, 1, stride, relu=False)
                     if stride != 1 or cin != cout else nn.Identity())

    def forward(self, x: Tensor) -> Tensor:
        return F.relu(self.body(x) + self.skip(x))


class Bottleneck(nn.Module):
    expansion = 4

    def __init__(self, cin: int, width: int, stride: int = 1, dilation: int = 1):
        super().__init__()
        cout = width * self.expansion
        self.body = nn.Sequential(conv_bn_relu(cin, width, 1), conv_bn_relu(width, width, 3, stride, dilation),
                                  conv_bn_relu(width, cout, 1, relu=False))
        self.skip = (conv_bn_relu(cin, cout, 1, stride, relu=False)
                     if stride != 1 or cin != cout else nn.Identity())

    def forward(self, x: Tensor) -> Tensor:
        return F.relu(self.body(x) + self.skip(x))


RESNETS = {
    "resnet18": (BasicBlock, (2, 2, 2, 2)),
    "resnet34": (BasicBlock, (3, 4, 6, 3)),
    "resnet50": (Bottleneck, (3, 4, 6, 3)),
    "resnet101": (Bottleneck, (3, 4, 23, 3)),
}


def make_stage(block, cin: int, width: int, blocks: int, stride: int, dilation: int = 1,
               first_dilation: int | None = None) -> tuple[nn.Sequential, int]:
    """``blocks`` blocks; the first (stride, ``first_dilation``, default ``dilation``) changes
    the width, the others keep it at ``dilation``."""
    layers = [block(cin, width, stride, dilation if first_dilation is None else first_dilation)]
    cout = width * block.expansion
    layers += [block(cout, width, 1, dilation) for _ in range(blocks - 1)]
    return nn.Sequential(*layers), cout


class ResNet(nn.Module):
    """ResNet trunk returning the four stage outputs (strides 4, 8, 16, 32; with
    ``dilated`` the last two keep stride 8 and dilate by 2 and 4, as DeepLabV3). With
    ``torchvision_dilation`` the first block of each dilated stage keeps the previous
    stage's dilation (1 in the third stage, 2 in the fourth), as torchvision's
    ``replace_stride_with_dilation`` builds it (the authors' trunk)."""

    def __init__(self, name: str = "resnet18", in_channels: int = 3, width: int = 64, dilated: bool = False,
                 torchvision_dilation: bool = False):
        super().__init__()
        block, counts = RESNETS[name]
        self.stem = nn.Sequential(conv_bn_relu(in_channels, width, 7, 2), nn.MaxPool2d(3, 2, 1))
        strides = (1, 2, 1, 1) if dilated else (1, 2, 2, 2)
        dilations = (1, 1, 2, 4) if dilated else (1, 1, 1, 1)
        stages, cin, self.channels, self.strides = [], width, [], []
        total = 4
        for i, (n, s, d) in enumerate(zip(counts, strides, dilations)):
            first = dilations[i - 1] if torchvision_dilation and i > 0 else d
            stage, cin = make_stage(block, cin, width * 2 ** i, n, s, d, first)
            stages.append(stage)
            total *= s
            self.channels.append(cin)
            self.strides.append(total)
        self.stages = nn.ModuleList(stages)

    def forward(self, x: Tensor) -> list[Tensor]:
        x = self.stem(x)
        outs = []
        for stage in self.stages:
            x = stage(x)
            outs.append(x)
        return outs


class PooledBatchNorm(nn.BatchNorm2d):
    """BatchNorm over a (B, C, 1, 1) pooled map: with one sample a batch has one value per
    channel and no statistics, so a training step of batch 1 normalises with the running
    statistics (and leaves them as they are); larger batches train as plain BatchNorm."""

    def forward(self, x: Tensor) -> Tensor:
        if self.training and x.shape[0] * x.shape[2] * x.shape[3] == 1:
            return F.batch_norm(x, self.running_mean, self.running_var, self.weight, self.bias, False, 0.0, self.eps)
        return super().forward(x)


class ASPP(nn.Module):
    """DeepLabV3 atrous spatial pyramid pooling (1x1, three 3x3 atrous, image pooling).
    ``pool_bn``: a BatchNorm after the pooling branch's conv, and ``dropout`` after the
    projection while training, as torchvision's DeepLabV3 (the authors' depth head)."""

    def __init__(self, cin: int, cout: int = 256, rates: tuple[int, ...] = (12, 24, 36), pool_bn: bool = False,
                 dropout: float = 0.0):
        super().__init__()
        self.branches = nn.ModuleList([conv_bn_relu(cin, cout, 1)] + [conv_bn_relu(cin, cout, 3, 1, r) for r in rates])
        pool: list[nn.Module] = [nn.AdaptiveAvgPool2d(1), nn.Conv2d(cin, cout, 1, bias=False)]
        if pool_bn:
            pool.append(PooledBatchNorm(cout))
        self.pool = nn.Sequential(*pool, nn.ReLU(inplace=True))
        self.project = conv_bn_relu(cout * (len(rates) + 2), cout, 1)
        if dropout:
            self.project.append(nn.Dropout(dropout))

    def forward(self, x: Tensor) -> Tensor:
        outs = [b(x) for b in self.branches]
        outs.append(self.pool(x).expand(-1, -1, x.shape[2], x.shape[3]))
        return self.project(torch.cat(outs, dim=1))
