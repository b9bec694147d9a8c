"""Data-parallel training across processes and machines: torch.distributed's
DistributedDataParallel, launched by ``torchrun``.

    torchrun --nproc_per_node 2 $(which superfusion) train --preset tiny ...
    torchrun --nnodes 2 --node_rank R --rdzv_backend c10d --rdzv_endpoint HOST:29500 \
        --nproc_per_node 8 $(which superfusion) train ...

``--batch-size`` is the GLOBAL batch: each of the W processes takes its share of every
global batch of the one-process data order (``shard_batches``), so a W-process run sees the
same samples per step as a one-process run, the learning rate needs no scaling, and a
checkpoint written by any world size resumes under any other (the step counts global
batches). Gradients are averaged by DDP; BatchNorm statistics are taken over the global
batch (torch's SyncBatchNorm on GPUs; on CPU, where torch's needs a GPU, ``SyncBatchNormCPU``
all-reduces the same sums); the loss terms normalised by data-dependent counts take their
denominators over all ranks (``losses.set_denominator_reducer``). The result equals one
process on the same global batch up to float summation order. Backends: NCCL on GPUs,
gloo on CPU.

Every collective is entered by every rank, or by none. Validation runs on every rank, each
on its run of whole batches of the one-process order (``train.validate``), with no
collective inside (the loss terms take their denominators in the batch there,
``local_losses``); the per-batch loss terms and the metric accumulators are then exchanged
in one ``together`` call, so the figures are one process's. Rank 0 alone logs and writes
checkpoints (atomically), inside ``together`` as well. ``together`` is also how a failure
travels: a rank whose part raises says so in the exchange, and every other rank raises
``RankFailed`` at once instead of waiting in a collective for the timeout below. A rank
that fails inside a training step (where DDP and the synchronised BatchNorm hold
collectives) or gets SIGTERM is taken down by torchrun's elastic agent (SIGTERM, then
SIGKILL 30 s later for a rank stuck in a collective), or at last by the collective timeout.
"""
from __future__ import annotations

import datetime
import os
from contextlib import contextmanager
from dataclasses import dataclass
from typing import Any, Callable, Iterator

import numpy as np
import torch
import torch.distributed as dist
from torch import nn

COLLECTIVE_TIMEOUT = datetime.timedelta(minutes=10)


@dataclass(frozen=True)
class DistInfo:
    rank: int = 0
    world: int = 1
    local_rank: int = 0

    @property
    def main(self) -> bool:
        return self.rank == 0

    @property
    def enabled(self) -> bool:
        return self.world > 1


def from_env() -> DistInfo:
    """The process's place in a ``torchrun`` launch (WORLD_SIZE / RANK / LOCAL_RANK), or a
    one-process run."""
    world = int(os.environ.get("WORLD_SIZE", "1"))
    if world <= 1:
        return DistInfo()
    return DistInfo(int(os.environ["RANK"]), world, int(os.environ.get("LOCAL_RANK", "0")))


def setup(info: DistInfo, device: torch.device) -> str | None:
    """Join the process group (NCCL on CUDA, gloo otherwise) and make the loss terms take
    their denominators over all ranks. Returns the backend (None for one process)."""
    if not info.enabled:
        return None
    from .losses import set_denominator_reducer

    global _REDUCER
    backend = "nccl" if device.type == "cuda" else "gloo"
    if not dist.is_initialized():
        dist.init_process_group(backend, timeout=COLLECTIVE_TIMEOUT)
    world = info.world

    def mean_over_ranks(x: torch.Tensor) -> torch.Tensor:
        y = x.detach().clone().float()
        dist.all_reduce(y)
        return (y / world).to(x.dtype)

    _REDUCER = mean_over_ranks
    set_denominator_reducer(mean_over_ranks)
    return backend


#: the denominator reducer ``setup`` installed (None: one process)
_REDUCER: Callable | None = None


def teardown(info: DistInfo) -> None:
    global _REDUCER
    from .losses import set_denominator_reducer

    _REDUCER = None
    set_denominator_reducer(None)
    if info.enabled and dist.is_initialized():
        dist.destroy_process_group()


def shard_batches(order: np.ndarray, batch: int, info: DistInfo, skip_batches: int = 0) -> list[list[int]]:
    """This rank's index lists, one per step: every global batch of ``order`` (``batch``
    samples, the last one possibly fewer) split into ``world`` contiguous parts, as evenly
    as possible; the first ``skip_batches`` global batches skipped (resume)."""
    n_steps = -(-len(order) // batch)
    out = []
    for k in range(skip_batches, n_steps):
        part = np.array_split(order[k * batch:(k + 1) * batch], info.world)[info.rank]
        out.append([int(i) for i in part])
    return out


class SyncBatchNormCPU(nn.modules.batchnorm._BatchNorm):
    """BatchNorm whose training statistics are over every rank's batch (all-reduced sums,
    differentiable), for CPU process groups (torch's SyncBatchNorm needs a GPU). Inputs
    (N, C) or (N, C, ...); evaluation uses the running statistics as usual."""

    group: Any = None  # this layer's own process group (``convert_sync_batchnorm``)

    def _check_input_dim(self, input):
        if input.dim() < 2:
            raise ValueError(f"expected at least 2D input (got {input.dim()}D input)")

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        if not (self.training and dist.is_initialized() and dist.get_world_size() > 1):
            return super().forward(x)
        from torch.distributed.nn.functional import all_reduce

        dims = [0] + list(range(2, x.dim()))
        xf = x.float()
        cnt = torch.tensor([float(xf.numel() // max(xf.shape[1], 1))], dtype=torch.float32)
        stats = torch.cat([xf.sum(dims), (xf * xf).sum(dims), cnt])
        # each layer on its own process group: the backward all-reduces of different layers
        # may run in a different order on different ranks (their autograd graphs differ in
        # the data-dependent loss terms), and on one shared group they would pair up wrongly
        stats = all_reduce(stats, group=self.group or dist.group.WORLD)
        C = xf.shape[1]
        n = stats[-1].clamp(min=1.0)
        mean = stats[:C] / n
        var = (stats[C:2 * C] / n - mean * mean).clamp(min=0.0)
        if self.track_running_stats and self.running_mean is not None and self.running_var is not None:
            with torch.no_grad():
                if self.num_batches_tracked is not None:
                    self.num_batches_tracked.add_(1)
                if self.momentum is None:  # cumulative average, as nn.BatchNorm
                    m = 1.0 / float(self.num_batches_tracked) if self.num_batches_tracked is not None else 0.0
                else:
                    m = self.momentum
                unbiased = var * (n / (n - 1.0).clamp(min=1.0))
                self.running_mean.mul_(1 - m).add_(mean.detach() * m)
                self.running_var.mul_(1 - m).add_(unbiased.detach() * m)
        shape = [1, C] + [1] * (x.dim() - 2)
        y = (xf - mean.view(shape)) / torch.sqrt(var.view(shape) + self.eps)
        if self.affine:
            y = y * self.weight.view(shape) + self.bias.view(shape)
        return y.to(x.dtype)


def convert_sync_batchnorm(model: nn.Module, device: torch.device) -> nn.Module:
    """Every BatchNorm of ``model`` taking its statistics over all ranks."""
    if device.type == "cuda":
        return nn.SyncBatchNorm.convert_sync_batchnorm(model)

    def swap(mod: nn.Module) -> nn.Module:
        if isinstance(mod, nn.modules.batchnorm._BatchNorm) and not isinstance(mod, SyncBatchNormCPU):
            new = SyncBatchNormCPU(mod.num_features, mod.eps, mod.momentum, mod.affine, mod.track_running_stats)
            new.load_state_dict(mod.state_dict())
            if dist.is_initialized():  # every rank creates the groups in the same (module) order
                new.group = dist.new_group(list(range(dist.get_world_size())))
            new.train(mod.training)
            return new
        for name, child in list(mod.named_children()):
            setattr(mod, name, swap(child))
        return mod

    return swap(model)


def all_finite(x: torch.Tensor, info: DistInfo) -> bool:
    """Whether ``x`` is finite on every rank (so that all ranks skip a bad step together)."""
    ok = torch.tensor([1.0 if bool(torch.isfinite(x)) else 0.0])
    if info.enabled:
        dist.all_reduce(ok, op=dist.ReduceOp.MIN)
    return bool(ok.item() > 0)


def mean_terms(terms: dict[str, float], info: DistInfo) -> dict[str, float]:
    """The logged loss terms averaged over the ranks."""
    if not info.enabled or not terms:
        return terms
    keys = sorted(terms)
    t = torch.tensor([terms[k] for k in keys], dtype=torch.float64)
    dist.all_reduce(t)
    return {k: float(v) / info.world for k, v in zip(keys, t.tolist())}


def any_rank(flag: bool, info: DistInfo) -> bool:
    """Whether ``flag`` holds on any rank (so that all ranks stop together)."""
    if not info.enabled:
        return flag
    t = torch.tensor([1.0 if flag else 0.0])
    dist.all_reduce(t, op=dist.ReduceOp.MAX)
    return bool(t.item() > 0)


def barrier(info: DistInfo) -> None:
    if info.enabled:
        dist.barrier()


class RankFailed(RuntimeError):
    """Another rank failed in a part of the run that every rank enters (``together``)."""


@contextmanager
def local_losses() -> Iterator[None]:
    """The loss terms take their count denominators on this rank alone inside this block
    (no collective in the criterion: for validation, where ranks run different numbers of
    batches)."""
    from .losses import set_denominator_reducer

    set_denominator_reducer(None)
    try:
        yield
    finally:
        set_denominator_reducer(_REDUCER)


def together(fn: Callable[[], Any], info: DistInfo, what: str) -> list:
    """Run ``fn()`` on this rank, then exchange the results: every rank gets the list of all
    ranks' results in rank order (one process: ``[fn()]``). ``fn`` must enter no collective
    and return something picklable. Where ``fn`` raised on some rank, that rank raises its
    own exception after the exchange and every other rank ``RankFailed`` naming it and its
    error, so that no rank is left waiting in a collective that the failed one never enters."""
    if not info.enabled:
        return [fn()]
    err: Exception | None = None
    try:
        mine: tuple = ("ok", fn())
    except Exception as e:  # noqa: BLE001 - passed on to the other ranks, then raised again
        err = e
        mine = ("error", f"{type(e).__name__}: {e}")
    got: list = [None] * info.world
    try:
        dist.all_gather_object(got, mine)
    except Exception:
        if err is not None:
            raise err from None
        raise
    if err is not None:
        raise err
    failed = [f"rank {r}: {g[1]}" for r, g in enumerate(got) if g[0] == "error"]
    if failed:
        raise RankFailed(f"{what} failed on " + "; ".join(failed) + f" (rank {info.rank} stops too; "
                         "the traceback is in the failed rank's log)")
    return [g[1] for g in got]

