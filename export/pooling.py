"""Race-free BEV pooling: segment sums over pre-sorted rows, then a gather into the grid.

Both pooling steps of the network are "sum (or mean) of many rows per BEV cell":
- camera lift-splat: rows = frustum points, value = depth prob x context feature;
- pillar pooling: rows = LiDAR points, value = PointNet feature (mean per pillar).

A scatter-add with repeated indices exports to ``ScatterND(reduction=add)``, which
onnxruntime computes with a data race on > 1 intra-op thread (docs/design.md). Here
the rows arrive SORTED by cell with segment ``bounds`` (computed in numpy per
calibration / per frame: ``runtime/frustum.py``, ``runtime/pillars.py``), and:

    prefix  = cumsum(rows, float64)          -> CumSum (double): sequential, exact to ~1e-16 rel.
    seg_sum = prefix[bounds[1:]] - prefix[bounds[:-1]]   -> Gather, Sub
    grid    = concat(seg_sum, 0)[cell_map]   -> Gather (every cell reads one row; empty -> zero row)

No scatter at all, so the graph is deterministic and exact on any thread count, and the
same code runs in training (parity by construction). float64 matters: a float32 prefix
over ~500k rows drifts by ~4e-4. Rows are (M, C) with the prefix along M: onnxruntime's
CumSum runs ~3x faster on that layout than on (C, M) (9 vs 33 ms on the `small`
frustum here) while torch eager prefers the other (48 vs 20 ms), so eager mode runs the
prefix on a transposed copy: the same sequential float64 sums, bit for bit (tested by
the ONNX parity tests, which compare eager torch with onnxruntime).

Training is the exception: when gradients flow, the prefix sum's backward (a reversed
cumsum over every row, twice flipped) cost 20 % of a `small` training step here, so
with autograd on the segment sums are a float32 ``index_add`` (deterministic on CPU;
its backward is one gather). Inference, export and the parity tests keep the prefix
path above.
"""
from __future__ import annotations

import torch
from torch import Tensor, nn

#: under autograd, segment sums by float32 ``index_add`` (True) or by the prefix path
#: (False: what training ran before; ``bench/bench_train.py`` times both)
AUTOGRAD_INDEX_ADD = True


def _exporting() -> bool:
    return bool(torch.compiler.is_exporting() or torch.onnx.is_in_onnx_export())


def segment_sum(values: Tensor, bounds: Tensor) -> Tensor:
    """Sums (U, C) float64 of the row segments values[bounds[k]:bounds[k+1]] of (M, C) rows.

    ``bounds`` (U + 1,) int64 is non-decreasing with bounds[0] = 0 and bounds[-1] = M."""
    if AUTOGRAD_INDEX_ADD and not _exporting() and torch.is_grad_enabled() and values.requires_grad:
        counts = bounds[1:] - bounds[:-1]
        ids = torch.repeat_interleave(torch.arange(len(counts), device=values.device), counts,
                                      output_size=values.shape[0])
        v = values.to(torch.float32)
        return v.new_zeros((len(counts), values.shape[1])).index_add_(0, ids, v)
    v = values.to(torch.float64)
    if _exporting():
        prefix = torch.cumsum(v, dim=0)  # ONNX CumSum along axis 0: the fast layout in onnxruntime
    else:
        # the same sequential sums, bit for bit, computed along contiguous memory (3x faster in eager)
        prefix = torch.cumsum(v.t().contiguous(), dim=1).t()
    prefix = torch.cat([prefix.new_zeros((1, values.shape[1])), prefix], dim=0)
    at = prefix.index_select(0, bounds)
    return at[1:] - at[:-1]


def segments_to_grid(segments: Tensor, cell_map: Tensor, batch: int, H: int, W: int) -> Tensor:
    """(U, C) per-segment rows -> (B, C, H, W) grid; ``cell_map`` (B*H*W,) picks each cell's
    segment, value U meaning "empty" (reads an appended zero row)."""
    C = segments.shape[1]
    padded = torch.cat([segments, segments.new_zeros((1, C))], dim=0)
    out = padded.index_select(0, cell_map)
    return out.reshape(batch, H, W, C).permute(0, 3, 1, 2)


def lift_splat(depth: Tensor, context: Tensor, depth_index: Tensor, feature_index: Tensor,
               bounds: Tensor, cell_map: Tensor, H: int, W: int) -> Tensor:
    """Sum-pool the outer product depth (x) context into the BEV grid.

    depth (B, D, h_f, w_f) probabilities, context (B, C, h_f, w_f); the index tensors come
    from ``runtime.frustum.frustum_index`` / ``batch_frustum``. Returns (B, C, H, W)."""
    B, C = context.shape[0], context.shape[1]
    d = depth.reshape(-1).index_select(0, depth_index)
    f = context.permute(0, 2, 3, 1).reshape(-1, C).index_select(0, feature_index)
    seg = segment_sum(f * d.unsqueeze(1), bounds).to(context.dtype)
    return segments_to_grid(seg, cell_map, B, H, W)


def pillar_mean(point_features: Tensor, bounds: Tensor, cell_map: Tensor, batch: int, H: int, W: int) -> Tensor:
    """Mean of the (sorted) per-point features (N, C) per pillar, placed on the (B, C, H, W)
    grid (zeros in empty cells). ``bounds`` / ``cell_map`` from ``runtime.pillars``."""
    seg = segment_sum(point_features, bounds)
    counts = (bounds[1:] - bounds[:-1]).clamp(min=1).to(torch.float64)
    mean = (seg / counts.unsqueeze(1)).to(point_features.dtype)
    return segments_to_grid(mean, cell_map, batch, H, W)


class LiftSplat(nn.Module):
    """``lift_splat`` as a module (BEV size fixed at construction), for export and tests."""

    def __init__(self, H: int, W: int):
        super().__init__()
        self.H, self.W = H, W

    def forward(self, depth, context, depth_index, feature_index, bounds, cell_map):
        return lift_splat(depth, context, depth_index, feature_index, bounds, cell_map, self.H, self.W)


class PillarMean(nn.Module):
    """``pillar_mean`` as a module (BEV size fixed at construction), batch 1."""

    def __init__(self, H: int, W: int, batch: int = 1):
        super().__init__()
        self.H, self.W, self.batch = H, W, batch

    def forward(self, point_features, bounds, cell_map):
        return pillar_mean(point_features, bounds, cell_map, self.batch, self.H, self.W)
