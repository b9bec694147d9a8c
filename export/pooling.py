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

Scatter-add export (``POOLING = "scatter-add"``, ``superfusion export --pooling
scatter-add``, recorded as ``superfusion.pooling`` in the ONNX metadata): for runtimes
that fuse scatters (OpenVINO, TensorRT) each segment sum is instead one
``ScatterElements(reduction=add)`` of the float32 rows into (U, C) (flattened to rank 1:
``scatter_segment_sum``), never ``ScatterND``.
The inputs stay the same; the row -> segment ids are built in the graph from ``bounds``
by a cumulative count (a ScatterElements add of ones at the inner bounds, then an
int64 CumSum: exact integers). onnxruntime's ScatterElements adds the updates in index
order on one thread, so with the rows sorted every segment is a sequential float32 sum
of its own rows, the same on any thread count (tests/test_pooling_scatter.py). float32,
not float64: the runtimes it is for have no float64, and the sum of one segment's rows
(hundreds at most, not the M of a prefix) has no prefix to cancel, so it stays at
float32 rounding (as OpenVINO's EmbeddingBag rewrite of the default graph).
Its cost is the index tensor ScatterElements needs, M x C int64.
"""
from __future__ import annotations

import contextlib
from collections.abc import Iterator

import torch
from torch import Tensor, nn

#: under autograd, segment sums by float32 ``index_add`` (True) or by the prefix path
#: (False: what training ran before; ``bench/bench_train.py`` times both)
AUTOGRAD_INDEX_ADD = True

#: the pooling formulations: the race-free prefix segment sums (the default), or one
#: ScatterElements add per pooling step (module docstring)
POOLINGS = ("segment-sum", "scatter-add")
#: the formulation in effect outside autograd (eager inference and export); set it with
#: ``pooling_mode``
POOLING = "segment-sum"


@contextlib.contextmanager
def pooling_mode(mode: str) -> Iterator[None]:
    """Run the enclosed code (an export, an eager forward) with ``POOLING = mode``."""
    global POOLING
    if mode not in POOLINGS:
        raise ValueError(f"pooling: expected one of {', '.join(POOLINGS)}, got {mode!r}")
    before, POOLING = POOLING, mode
    try:
        yield
    finally:
        POOLING = before


def _exporting() -> bool:
    return bool(torch.compiler.is_exporting() or torch.onnx.is_in_onnx_export())


def segment_sum(values: Tensor, bounds: Tensor) -> Tensor:
    """Sums (U, C) float64 of the row segments values[bounds[k]:bounds[k+1]] of (M, C) rows
    (float32 under autograd and under ``POOLING = "scatter-add"``).

    ``bounds`` (U + 1,) int64 is non-decreasing with bounds[0] = 0 and bounds[-1] = M."""
    if AUTOGRAD_INDEX_ADD and not _exporting() and torch.is_grad_enabled() and values.requires_grad:
        counts = bounds[1:] - bounds[:-1]
        ids = torch.repeat_interleave(torch.arange(len(counts), device=values.device), counts,
                                      output_size=values.shape[0])
        v = values.to(torch.float32)
        return v.new_zeros((len(counts), values.shape[1])).index_add_(0, ids, v)
    if POOLING == "scatter-add":
        return scatter_segment_sum(values, bounds)
    v = values.to(torch.float64)
    if _exporting():
        prefix = torch.cumsum(v, dim=0)  # ONNX CumSum along axis 0: the fast layout in onnxruntime
    else:
        # the same sequential sums, bit for bit, computed along contiguous memory (3x faster in eager)
        prefix = torch.cumsum(v.t().contiguous(), dim=1).t()
    prefix = torch.cat([prefix.new_zeros((1, values.shape[1])), prefix], dim=0)
    at = prefix.index_select(0, bounds)
    return at[1:] - at[:-1]


def segment_ids(bounds: Tensor, n_rows: int) -> Tensor:
    """(M,) int64: the segment of each row, row r in [bounds[k], bounds[k + 1]) -> k.

    k is the number of inner bounds (bounds[1:-1]) at or before r, so: one at each inner
    bound (a ScatterElements add into M + 1 slots: repeated bounds of empty segments add
    up, bounds equal to M land in the extra slot), then a running count (int64 CumSum)."""
    inner = bounds[1:-1]
    marks = bounds.new_zeros(n_rows + 1).scatter_add(0, inner, torch.ones_like(inner))
    return torch.cumsum(marks[:n_rows], dim=0)


def scatter_segment_sum(values: Tensor, bounds: Tensor) -> Tensor:
    """``segment_sum`` as one scatter-add of the float32 rows into (U, C) (module docstring):
    ONNX ScatterElements(reduction=add), each segment summed in row order.

    Flattened: element (r, c) adds into k * C + c of a (U * C,) vector, then a reshape. The
    same sums, bit for bit, as a 2-D scatter along axis 0 with (M, C) indices, but
    onnxruntime's kernel runs a rank-1 scatter ~4x faster (13 vs 57 ms on the `long`
    frustum, 44.5k x 64 rows, 1 thread)."""
    M, C = values.shape[0], values.shape[1]
    ids = segment_ids(bounds, M)
    flat = (ids.unsqueeze(1) * C + torch.arange(C, device=values.device)).reshape(-1)
    v = values.to(torch.float32).reshape(-1)
    U = bounds.shape[0] - 1
    return v.new_zeros(U * C).scatter_add(0, flat, v).reshape(U, C)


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


def pillar_mean(point_features: Tensor, bounds: Tensor, cell_map: Tensor, batch: int, H: int, W: int,
                float32_in_order: bool = False) -> Tensor:
    """Mean of the (sorted) per-point features (N, C) per pillar, placed on the (B, C, H, W)
    grid (zeros in empty cells). ``bounds`` / ``cell_map`` from ``runtime.pillars``.

    ``float32_in_order``: each sum a float32 one in row order and the count in float32, in
    every mode (a scatter-add, as ``POOLING = "scatter-add"`` exports it; an index_add under
    autograd): the authors' ``scatter_mean`` bit for bit, for the public architecture."""
    if float32_in_order:
        seg = (segment_sum(point_features, bounds) if point_features.requires_grad and torch.is_grad_enabled()
               else scatter_segment_sum(point_features, bounds))
        counts = (bounds[1:] - bounds[:-1]).clamp(min=1).to(torch.float32)
        return segments_to_grid((seg / counts.unsqueeze(1)).to(point_features.dtype), cell_map, batch, H, W)
    seg = segment_sum(point_features, bounds)
    # float64 counts, except for float32 scatter-add sums (a graph without float64)
    counts = (bounds[1:] - bounds[:-1]).clamp(min=1).to(
        torch.float32 if seg.dtype == torch.float32 and POOLING == "scatter-add" else torch.float64)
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
