"""The authors' released SuperFusion network (``architecture="public"``), module by module.

Their network (github haomo-ai/SuperFusion, measured on random weights; see
docs/public-model.md) differs from this project's ``paper`` preset in a dozen places. This
file re-implements what their forward computes, with the same input contract as every
other variant (``export.model.SuperFusion.INPUTS``), so that one ONNX graph, the runtime,
the service and the trainer take it unchanged, and ``superfusion import-checkpoint`` maps
their state dict onto it (``export.public_import``). What each module does differently:

- camera trunk: a torchvision-style dilated ResNet (the FIRST block of the dilated stages
  keeps the previous dilation: 1 in layer3, 2 in layer4); the 4th input channel is the
  sparse depth in raw metres (no scaling, no clip);
- depth head: DeepLabV3's head (ASPP with a BatchNorm in its pooling branch, dropout 0.5
  after the projection while training, 3x3 conv + BN + ReLU, 1x1 conv to D + 1 bins) on the
  stride-8 trunk output, its logits upsampled (bilinear) to the stride-4 feature grid;
- context: layer1 (stride 4) through a 1x1 conv (no bias) + BN + ReLU;
- LiDAR: the PointNet's output multiplied by the point mask (the 16th input column), then
  the mean per pillar; HDMapNet's pillar backbone (three conv blocks of 2 / 3 / 3 convs at
  strides 1 / 2 / 2, each upsampled to full size with align_corners=True and convolved,
  concatenated, two 3x3 convs and a biased 1x1). Their grid is the transpose of ours
  (x rows, y columns): the backbone runs on the transposed grid with their kernels as they
  are, and the pillar means are float32 sums in point order, so that this part gives their
  numbers bit for bit (any other order of the sums moves values by ~1e-5, and the
  prediction block's max-unpooling turns such moves at near-tied windows into jumps);
- LiDAR prediction: six biased convs (BN + ReLU but the last), 2x2 max-pooling whose argmax
  positions the decoder's max-unpooling reuses, no residual; at the 1/4 bottleneck a 2D
  sine/cosine positional encoding is added to the BEV features (queries AND the features
  concatenated after the attention) and to the 1x1-projected image tokens (keys AND values),
  then multi-head attention (packed projections, dropout 0.3 on the weights while training);
- BEV alignment: 1x1 conv -> BatchNorm with |weight| + eps and leaky ReLU 0.01 (InPlaceABN)
  -> 3x3 conv to a 2-channel flow in BEV pixels; grid_sample with align_corners=True;
- decoder: upsampling with align_corners=True, concatenation [skip, upsampled]; the
  direction head reuses the embedding head's first up-block (their ``up1_direction`` is
  never used, so it is not built here).
"""
from __future__ import annotations

import math

import torch
import torch.nn.functional as F
from torch import Tensor, nn

from superfusion.runtime.config import ModelConfig

from .backbones import ASPP, ResNet, conv_bn_relu
from .pooling import _exporting, lift_splat, pillar_mean


def conv_bias_bn_relu(cin: int, cout: int, k: int = 3) -> nn.Sequential:
    """k x k conv WITH a bias (the authors' LiDAR prediction block) + BN + ReLU."""
    return nn.Sequential(nn.Conv2d(cin, cout, k, padding=k // 2), nn.BatchNorm2d(cout), nn.ReLU(inplace=True))


def _linear_taps(n_in: int, n_out: int) -> tuple[Tensor, Tensor, Tensor]:
    """Per output index of an align_corners=True linear resize n_in -> n_out: the two input
    indices and the weight of the second, at torch's float32 sampling positions."""
    scale = torch.tensor((n_in - 1) / (n_out - 1) if n_out > 1 else 0.0, dtype=torch.float32)
    src = scale * torch.arange(n_out, dtype=torch.float32)
    i0 = src.floor().to(torch.int64).clamp(max=n_in - 1)
    return i0, (i0 + 1).clamp(max=n_in - 1), (src - i0.to(torch.float32)).clamp(0.0, 1.0)


def up_to(x: Tensor, size: tuple[int, int]) -> Tensor:
    """Bilinear upsampling with align_corners=True (theirs: nn.Upsample(scale_factor); the
    same sampling positions whenever the size is an exact multiple).

    Exported, it is two separable steps a + w (b - a) (gathers and elementwise ops) instead
    of an ONNX Resize: the same values to a few float32 ulps, but a constant region stays
    exactly constant on every backend (as it mostly is in torch's kernel). That matters: the
    prediction block's max-unpooling follows: in the empty part of the LiDAR BEV most 2x2
    windows are exact ties, which torch breaks to the window's first entry; onnxruntime's
    Resize moved such constants by 1-2 ulps, so its ties fell elsewhere, and the exported
    full-size model agreed with torch on 61 % of the semantic argmax (98 % this way, as
    close as torch itself at 1 against 2 threads; docs/public-model.md)."""
    if not _exporting():
        return F.interpolate(x, size=size, mode="bilinear", align_corners=True)
    for axis, n_out in ((2, size[0]), (3, size[1])):
        i0, i1, w = _linear_taps(x.shape[axis], n_out)
        a, b = x.index_select(axis, i0), x.index_select(axis, i1)
        shape = [1, 1, 1, 1]
        shape[axis] = n_out
        x = a + (b - a) * w.view(shape)
    return x


def positional_encoding(channels: int, h: int, w: int) -> Tensor:
    """(channels, h, w): the first half of the channels encode the column (x) index, the
    second half the row (y) index, each as interleaved sin / cos of index * 10000^(-2i/c')
    with c' = channels / 2 (integer positions, no normalisation), in float32 as theirs."""
    if channels % 4:
        raise ValueError(f"positional_encoding: channels must be a multiple of 4, got {channels}")
    half = channels // 2
    div = torch.exp(torch.arange(0.0, half, 2) * -(math.log(10000.0) / half))
    cols = torch.arange(0.0, w).unsqueeze(1) * div  # (w, half / 2)
    rows = torch.arange(0.0, h).unsqueeze(1) * div  # (h, half / 2)
    pe = torch.zeros(channels, h, w)
    pe[0:half:2] = cols.sin().t().unsqueeze(1).expand(-1, h, -1)
    pe[1:half:2] = cols.cos().t().unsqueeze(1).expand(-1, h, -1)
    pe[half::2] = rows.sin().t().unsqueeze(2).expand(-1, -1, w)
    pe[half + 1::2] = rows.cos().t().unsqueeze(2).expand(-1, -1, w)
    return pe


class AbsWeightBatchNorm(nn.BatchNorm2d):
    """InPlaceABN as the authors use it: BatchNorm whose scale is |weight| + eps, then a
    leaky ReLU (slope 0.01). The same parameter names as BatchNorm2d."""

    def forward(self, x: Tensor) -> Tensor:
        assert self.weight is not None and self.bias is not None
        train = self.training or self.running_mean is None
        momentum = 0.0 if self.momentum is None else self.momentum
        if self.training and self.num_batches_tracked is not None:
            self.num_batches_tracked.add_(1)
        y = F.batch_norm(x, self.running_mean, self.running_var, self.weight.abs() + self.eps, self.bias,
                         train, momentum, self.eps)
        return F.leaky_relu(y, 0.01)


class PublicCamera(nn.Module):
    """image (B, 3, h, w) normalised + sparse depth (B, 1, h, w) metres -> (camera BEV
    (B, C_F, H, W), depth logits (B, D + 1, h/4, w/4), image tokens (B, P, h/8, w/8))."""

    def __init__(self, cfg: ModelConfig):
        super().__init__()
        self.trunk = ResNet(cfg.camera_backbone, 4, cfg.camera_width, dilated=True, torchvision_dilation=True)
        c_feat, c_deep, a = self.trunk.channels[0], self.trunk.channels[-1], cfg.aspp_channels
        self.context = conv_bn_relu(c_feat, cfg.context_channels, 1)
        self.depth_deep = ASPP(c_deep, a, pool_bn=True, dropout=0.5)
        self.depth_out = nn.Sequential(conv_bn_relu(a, a, 3), nn.Conv2d(a, cfg.depth_classes, 1))
        self.tokens = nn.Conv2d(c_deep, cfg.pred_channels, 1)
        # the CameraBranch attributes the project's variants have and this one does not
        self.view = self.rgb_encoder = self.depth_encoder = None
        self.H, self.W = cfg.bev_shape
        self.D = cfg.n_depth_bins

    def forward(self, image: Tensor, sparse_depth: Tensor, depth_index: Tensor, feature_index: Tensor,
                bounds: Tensor, cell_map: Tensor):
        feats = self.trunk(torch.cat([image, sparse_depth], dim=1))
        f, deep = feats[0], feats[-1]
        logits = F.interpolate(self.depth_out(self.depth_deep(deep)), size=f.shape[-2:], mode="bilinear",
                               align_corners=False)
        prob = logits.softmax(dim=1)[:, : self.D]
        bev = lift_splat(prob, self.context(f), depth_index, feature_index, bounds, cell_map, self.H, self.W)
        return bev, logits, self.tokens(deep)


class PublicPillars(nn.Module):
    """(N, 16) sorted point features (15 + the mask) -> LiDAR BEV (B, lidar_out_channels, H, W)."""

    def __init__(self, cfg: ModelConfig):
        super().__init__()
        cp = cfg.pillar_channels
        c1, c2, c3 = cfg.lidar_channels
        self.n_features = cfg.point_features
        self.pointnet = nn.Sequential(nn.Linear(cfg.point_features, cp, bias=False), nn.BatchNorm1d(cp),
                                      nn.ReLU(inplace=True))
        self.block1 = nn.Sequential(conv_bn_relu(cp, c1), conv_bn_relu(c1, c1))
        self.block2 = nn.Sequential(conv_bn_relu(c1, c2, stride=2), conv_bn_relu(c2, c2), conv_bn_relu(c2, c2))
        self.block3 = nn.Sequential(conv_bn_relu(c2, c3, stride=2), conv_bn_relu(c3, c3), conv_bn_relu(c3, c3))
        self.up1, self.up2, self.up3 = conv_bn_relu(c1, c1), conv_bn_relu(c2, c2), conv_bn_relu(c3, c3)
        self.out = nn.Sequential(conv_bn_relu(c1 + c2 + c3, c3), conv_bn_relu(c3, c2),
                                 nn.Conv2d(c2, cfg.lidar_out_channels, 1))
        self.H, self.W = cfg.bev_shape

    def forward(self, point_features: Tensor, bounds: Tensor, cell_map: Tensor, batch: int) -> Tensor:
        feats, mask = point_features[:, : self.n_features], point_features[:, self.n_features:]
        lin, bn, act = self.pointnet
        if self.training and feats.shape[0] == 1 and isinstance(bn, nn.BatchNorm1d):  # one point: running stats
            p = act(F.batch_norm(lin(feats), bn.running_mean, bn.running_var, bn.weight, bn.bias, False, 0.0, bn.eps))
        else:
            p = self.pointnet(feats)
        # their grid is the transpose of ours (x rows, y columns): the backbone runs there, on
        # their kernels as they are, which gives their convolutions' float32 sums exactly
        grid = pillar_mean(p * mask, bounds, cell_map, batch, self.H, self.W, float32_in_order=True)
        x1 = self.block1(grid.transpose(-1, -2))
        x2 = self.block2(x1)
        x3 = self.block3(x2)
        size = (self.W, self.H)
        y = torch.cat([self.up1(x1), self.up2(up_to(x2, size)), self.up3(up_to(x3, size))], dim=1)
        return self.out(y).transpose(-1, -2)


def pool_with_argmax(x: Tensor) -> tuple[Tensor, Tensor]:
    """2x2 max-pooling (stride 2, floor) and a mask of each window's first maximum, in the
    window's row-major order (where torch's max_pool2d puts its index), for ``unpool``.

    Max-unpooling is discontinuous: where a window's two largest entries are nearly tied, a
    rounding difference upstream moves the unpooled value by a pixel. So the inputs of this
    block are made their float32 numbers bit for bit (``PublicPillars``), and the argmax is
    exact, as theirs."""
    B, C, H, W = x.shape
    h, w = H // 2, W // 2
    y = F.max_pool2d(x, 2, 2)
    win = x[:, :, : 2 * h, : 2 * w].reshape(B, C, h, 2, w, 2).permute(0, 1, 2, 4, 3, 5).reshape(B, C, h, w, 4)
    hit = (win == y.unsqueeze(-1)).to(x.dtype)
    first = hit * (torch.cumsum(hit, dim=-1) == 1).to(x.dtype)
    return y, first


def unpool(x: Tensor, first: Tensor, size: tuple[int, int]) -> Tensor:
    """Max-unpooling: each value back at its window's argmax, zeros elsewhere (and in the
    row / column that a floor-mode pooling of an odd size left out)."""
    B, C, h, w = x.shape
    y = (x.unsqueeze(-1) * first).reshape(B, C, h, w, 2, 2).permute(0, 1, 2, 4, 3, 5).reshape(B, C, 2 * h, 2 * w)
    H, W = size
    return F.pad(y, (0, W - 2 * w, 0, H - 2 * h)) if (H, W) != (2 * h, 2 * w) else y


class PackedAttention(nn.Module):
    """Multi-head attention with nn.MultiheadAttention's packed parameters (``in_proj_weight``
    (3C, C), ``in_proj_bias``, ``out_proj``), queries (B, Nq, C), keys = values (B, Nk, C);
    dropout on the attention weights while training."""

    def __init__(self, channels: int, heads: int, dropout: float = 0.3):
        super().__init__()
        self.heads, self.dropout = heads, dropout
        self.in_proj_weight = nn.Parameter(torch.empty(3 * channels, channels))
        self.in_proj_bias = nn.Parameter(torch.zeros(3 * channels))
        self.out_proj = nn.Linear(channels, channels)
        nn.init.xavier_uniform_(self.in_proj_weight)
        nn.init.zeros_(self.out_proj.bias)

    def forward(self, q: Tensor, kv: Tensor) -> Tensor:
        B, Nq, C = q.shape
        Nk = kv.shape[1]
        h, d = self.heads, C // self.heads
        wq, wk, wv = self.in_proj_weight.chunk(3)
        bq, bk, bv = self.in_proj_bias.chunk(3)
        Q = F.linear(q, wq, bq).reshape(B, Nq, h, d).transpose(1, 2)
        K = F.linear(kv, wk, bk).reshape(B, Nk, h, d).transpose(1, 2)
        V = F.linear(kv, wv, bv).reshape(B, Nk, h, d).transpose(1, 2)
        att = ((Q * (1.0 / math.sqrt(d))) @ K.transpose(-1, -2)).softmax(dim=-1)
        att = F.dropout(att, self.dropout, self.training)
        return self.out_proj((att @ V).transpose(1, 2).reshape(B, Nq, C))


class PublicPrediction(nn.Module):
    """The authors' image-guided LiDAR BEV prediction (see the module docstring)."""

    pos_bev: Tensor
    pos_img: Tensor

    def __init__(self, cfg: ModelConfig):
        super().__init__()
        cin, P = cfg.lidar_out_channels, cfg.pred_channels
        self.enc1, self.enc2, self.enc3 = conv_bias_bn_relu(cin, P), conv_bias_bn_relu(P, P), conv_bias_bn_relu(P, P)
        H, W = cfg.bev_shape
        self.sizes = [(H, W), (H // 2, W // 2), (H // 4, W // 4)]
        hb, wb = self.sizes[2]
        ht, wt = cfg.token_size
        self.register_buffer("pos_bev", positional_encoding(P, hb, wb)[None], persistent=False)
        self.register_buffer("pos_img", positional_encoding(P, ht, wt)[None], persistent=False)
        self.use_attention = True  # always (BEVPrediction's switch)
        self.attention = PackedAttention(P, cfg.attention_heads)
        self.post = conv_bias_bn_relu(P, P, 1)
        self.fuse = conv_bias_bn_relu(2 * P, P, 3)
        self.dec1, self.dec2 = conv_bias_bn_relu(P, P), conv_bias_bn_relu(P, P)
        self.out = nn.Conv2d(P, cin, 3, padding=1)

    def forward(self, lidar_bev: Tensor, tokens: Tensor | None) -> Tensor:
        if tokens is None:
            raise ValueError("PublicPrediction: the cross-attention needs the image tokens")
        x1 = self.enc1(lidar_bev)
        p1, m1 = pool_with_argmax(x1)
        x2 = self.enc2(p1)
        p2, m2 = pool_with_argmax(x2)
        b = self.enc3(p2) + self.pos_bev
        B, P, hb, wb = b.shape
        kv = (tokens + self.pos_img).flatten(2).transpose(1, 2)
        a = self.attention(b.flatten(2).transpose(1, 2), kv)
        a = self.post(a.transpose(1, 2).reshape(B, P, hb, wb))
        y = self.dec1(self.fuse(torch.cat([b, a], dim=1)))
        y = self.dec2(unpool(y, m2, x2.shape[-2:]))
        return self.out(unpool(y, m1, x1.shape[-2:]))


class PublicAlign(nn.Module):
    """The authors' BEV alignment: flow from [camera, LiDAR] in BEV pixels (channel 0 along
    W / x, channel 1 along H / y), the camera BEV resampled with align_corners=True."""

    grid: Tensor
    to_norm: Tensor

    def __init__(self, c_camera: int, c_lidar: int, H: int, W: int, hidden: int = 128):
        super().__init__()
        self.hidden = nn.Sequential(nn.Conv2d(c_camera + c_lidar, hidden, 1, bias=False), AbsWeightBatchNorm(hidden))
        self.flow = nn.Conv2d(hidden, 2, 3, padding=1, bias=False)
        nn.init.zeros_(self.flow.weight)
        ys = torch.linspace(-1.0, 1.0, H).view(-1, 1).expand(H, W)
        xs = torch.linspace(-1.0, 1.0, W).view(1, -1).expand(H, W)
        self.register_buffer("grid", torch.stack([xs, ys], dim=-1)[None].contiguous(), persistent=False)
        self.register_buffer("to_norm", torch.tensor([2.0 / (W - 1), 2.0 / (H - 1)]), persistent=False)

    def forward(self, camera_bev: Tensor, lidar_bev: Tensor) -> Tensor:
        flow = self.flow(self.hidden(torch.cat([camera_bev, lidar_bev], dim=1)))
        g = self.grid + flow.permute(0, 2, 3, 1) * self.to_norm
        return F.grid_sample(camera_bev, g, mode="bilinear", padding_mode="zeros", align_corners=True)
