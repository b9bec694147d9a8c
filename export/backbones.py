"""Plain-torch ResNet and EfficientNet-Lite0 trunks and a DeepLabV3-style ASPP head (torchvision is not usable here).

All convolutions use "same" padding, so a stride-s stage maps a size n to ceil(n / s) (the
ResNets pad symmetrically, EfficientNet-Lite0 as TensorFlow does: ``SameConv2d``).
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


# ---- EfficientNet-Lite0 (ImageNet weights: export/imagenet.py) ----------------------------

#: BatchNorm epsilon of the ImageNet weights (TensorFlow's 1e-3; torch's default 1e-5 shifts
#: the outputs measurably). The momentum is torch's default: training re-estimates the
#: statistics before validation anyway (export.train.recalibrate_bn).
LITE_BN_EPS = 1e-3

#: EfficientNet-Lite0's seven MBConv stages: (blocks, kernel, stride, expansion, channels).
#: The stem is a stride-2 3x3 conv to 32 channels; the classifier's head a 1x1 conv to 1280.
LITE0_STAGES = ((1, 3, 1, 1, 16), (2, 3, 2, 6, 24), (2, 5, 2, 6, 40), (3, 3, 2, 6, 80),
                (3, 5, 1, 6, 112), (4, 5, 2, 6, 192), (1, 3, 1, 6, 320))
#: the stages that end each of the trunk's outputs (strides 4, 8, 16, 32)
LITE0_OUTPUT_STAGES = (1, 2, 4, 6)

#: the weights were trained on (pixel - 127) / 128 (TensorFlow's EfficientNet-Lite input,
#: the "inception-style" range of its edge models), not on ImageNet's mean / std
LITE_PIXEL_MEAN, LITE_PIXEL_STD = 127.0, 128.0


class SameConv2d(nn.Conv2d):
    """Conv (no bias) with TensorFlow's "same" padding: output size ceil(n / stride), the
    odd pixel of padding at the bottom / right. With stride 2 on an even size the padding
    is asymmetric (k = 3: 0 before, 1 after; k = 5: 1 before, 2 after), which symmetric
    padding would shift by half a pixel; the ImageNet weights were trained with it."""

    def __init__(self, cin: int, cout: int, k: int, stride: int = 1, groups: int = 1):
        super().__init__(cin, cout, k, stride, padding=0, groups=groups, bias=False)
        self.k, self.s = k, stride

    def _pads(self, n: int) -> tuple[int, int]:
        total = max((-(-n // self.s) - 1) * self.s + self.k - n, 0)
        return total // 2, total - total // 2

    def forward(self, x: Tensor) -> Tensor:
        top, bottom = self._pads(int(x.shape[-2]))
        left, right = self._pads(int(x.shape[-1]))
        if top == bottom and left == right:
            return F.conv2d(x, self.weight, None, self.stride, (top, left), 1, self.groups)
        return F.conv2d(F.pad(x, (left, right, top, bottom)), self.weight, None, self.stride, 0, 1, self.groups)


def conv_bn_relu6(cin: int, cout: int, k: int = 1, stride: int = 1, groups: int = 1,
                  relu: bool = True) -> nn.Sequential:
    """"same"-padded conv (no bias) + BatchNorm (eps 1e-3) (+ ReLU6): EfficientNet-Lite's unit."""
    layers: list[nn.Module] = [SameConv2d(cin, cout, k, stride, groups), nn.BatchNorm2d(cout, eps=LITE_BN_EPS)]
    if relu:
        layers.append(nn.ReLU6(inplace=True))
    return nn.Sequential(*layers)


class MBConv(nn.Module):
    """Inverted residual without squeeze-excite (the Lite variant): 1x1 expansion (absent
    at expansion 1), k x k depthwise conv at ``stride``, linear 1x1 projection; the input
    is added back when the stride is 1 and the width unchanged."""

    def __init__(self, cin: int, cout: int, k: int, stride: int, expansion: int):
        super().__init__()
        mid = cin * expansion
        self.expand = conv_bn_relu6(cin, mid) if expansion != 1 else nn.Identity()
        self.depthwise = conv_bn_relu6(mid, mid, k, stride, groups=mid)
        self.project = conv_bn_relu6(mid, cout, relu=False)
        self.residual = stride == 1 and cin == cout

    def forward(self, x: Tensor) -> Tensor:
        y = self.project(self.depthwise(self.expand(x)))
        return x + y if self.residual else y


class LiteInput(nn.Module):
    """Our preprocessed image ((x / 255 - ImageNet mean) / ImageNet std, runtime.preprocess)
    -> the weights' input ((x - 127) / 128): one fixed per-channel affine in the graph.
    Channels past the first three (the depth prior) pass unchanged."""

    scale: Tensor
    shift: Tensor

    def __init__(self, in_channels: int):
        super().__init__()
        from superfusion.runtime.preprocess import IMAGENET_MEAN, IMAGENET_STD

        scale, shift = torch.ones(in_channels), torch.zeros(in_channels)
        mean, std = torch.from_numpy(IMAGENET_MEAN).double(), torch.from_numpy(IMAGENET_STD).double()
        scale[:3] = (255.0 * std / LITE_PIXEL_STD).float()
        shift[:3] = ((255.0 * mean - LITE_PIXEL_MEAN) / LITE_PIXEL_STD).float()
        self.register_buffer("scale", scale.reshape(1, -1, 1, 1), persistent=False)
        self.register_buffer("shift", shift.reshape(1, -1, 1, 1), persistent=False)

    def forward(self, x: Tensor) -> Tensor:
        return x * self.scale + self.shift


class EfficientNetLite0(nn.Module):
    """EfficientNet-Lite0 trunk (ReLU6, no squeeze-excite, TensorFlow "same" padding)
    returning four outputs at strides 4, 8, 16, 32 (24, 40, 112, 320 channels) like
    ``ResNet``. The widths are those of the ImageNet weights (``camera_width`` does not
    apply). Input: our ImageNet-normalised image (``LiteInput`` converts it), plus with
    ``in_channels`` 4 the depth prior, whose stem weights ``load_efficientnet_lite0``
    zeroes. The classifier's 1x1 head to 1280 channels is not part of the trunk
    (``EfficientNetLite0Classifier``)."""

    def __init__(self, in_channels: int = 3):
        super().__init__()
        self.in_channels = in_channels
        self.input = LiteInput(in_channels)
        self.stem = conv_bn_relu6(in_channels, 32, 3, 2)
        stages: list[nn.Sequential] = []
        blocks: list[nn.Module] = []
        cin, total = 32, 2
        self.channels: list[int] = []
        self.strides: list[int] = []
        for i, (n, k, s, e, cout) in enumerate(LITE0_STAGES):
            for j in range(n):
                blocks.append(MBConv(cin, cout, k, s if j == 0 else 1, e))
                cin = cout
            total *= s
            if i in LITE0_OUTPUT_STAGES:
                stages.append(nn.Sequential(*blocks))
                blocks = []
                self.channels.append(cout)
                self.strides.append(total)
        self.stages = nn.ModuleList(stages)

    def blocks(self) -> list[MBConv]:
        """The 16 MBConv blocks in order (the weights' ``_blocks.N``)."""
        return [b for stage in self.stages for b in stage.children() if isinstance(b, MBConv)]

    def forward(self, x: Tensor) -> list[Tensor]:
        x = self.stem(self.input(x))
        outs = []
        for stage in self.stages:
            x = stage(x)
            outs.append(x)
        return outs


class EfficientNetLite0Classifier(nn.Module):
    """The trunk with EfficientNet-Lite0's ImageNet classifier (1x1 conv to 1280 + BN +
    ReLU6, global average, linear to 1000 logits): checks that the weights load and
    classify as their reference forward does (tests/test_camera_trunk.py)."""

    def __init__(self, in_channels: int = 3, classes: int = 1000):
        super().__init__()
        self.trunk = EfficientNetLite0(in_channels)
        self.head = conv_bn_relu6(self.trunk.channels[-1], 1280)
        self.fc = nn.Linear(1280, classes)

    def forward(self, x: Tensor) -> Tensor:
        return self.fc(self.head(self.trunk(x)[-1]).mean(dim=(2, 3)))
