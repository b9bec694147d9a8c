"""The training loop: per-epoch validation, atomic checkpoints, resume, bf16 on CPU.

``fit`` trains a ``SuperFusion`` network on ``export.data.MapDataset`` items and writes
to ``out``:

- ``checkpoint.pt``: model, optimizer, epoch, step, position in the epoch, RNG states,
  the model config JSON and the training settings (written each epoch and when
  ``max_steps`` stops a run, always as tmp file + ``os.replace``);
- ``best.pt``: the same, for the epoch with the best validation mean IoU ("all");
- ``metrics.jsonl``: one JSON line per epoch (train loss terms, validation loss terms,
  IoU per class per distance interval, lr, wall time); ``val_epoch_N.json`` per epoch.

Precision: ``precision="auto"`` (the default) trains in bfloat16 autocast with
channels-last activations where the CPU has bf16 matrix units (AMX / AVX512-BF16) or on
CUDA, else in float32; the losses, the BEV pooling sums and the optimiser state stay in
float32 (on this project's 2-core Sapphire Rapids a `small` network step ran 3.2x faster
than float32 NCHW: ``bench/bench_train.py``).

Reproducibility: the sample order of epoch e and every augmentation draw are pure
functions of (seed, epoch, index) (see ``export.data``), model init uses the seeded
torch RNG, and the RNG states are checkpointed; so ``resume=True`` after an
interruption continues to the same weights as an uninterrupted run on CPU.

``export`` may not import ``evaluation``, so validation metrics come from a factory
(``make_metrics() -> object with add(pred (H, W), gt (H, W)) and result() -> dict``; under
data-parallel training also ``merge(other)``, which adds another rank's accumulator).

Data-parallel (``torchrun``, see ``export.distributed``): every rank validates its part of
the validation set and the sums are combined (``validate``), so the IoU equals that of one
process on the same weights; rank 0 writes. Every point where the ranks wait for each other
outside a training step is a ``distributed.together`` exchange, so a rank that raises
there (in validation, in writing a checkpoint, in building the cache) stops the others at
once with ``RankFailed``.
"""
from __future__ import annotations

import copy
import json
import math
import random
import time
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Any, Callable

import numpy as np
import torch

from superfusion.runtime.config import ModelConfig
from superfusion.runtime.errors import ConfigError, ModelError
from superfusion.runtime.files import atomic_path
from superfusion.runtime.jsonable import jsonable
from superfusion.runtime.types import CLASS_LOSS_WEIGHTS

from . import distributed as ddp
from .augment import AugmentConfig
from .data import MapDataset, build_cache, make_loader
from .losses import LossConfig, SuperFusionLoss
from .model import build_model

SCHEDULES = ("none", "cosine", "step")
PRECISIONS = ("auto", "fp32", "bf16")


@dataclass
class TrainConfig:
    """Optimisation settings. The defaults are the recipe that learns on the simulated
    data (Adam 2e-3, cosine with warm-up, class-weighted CE, BatchNorm re-estimated
    before validation); ``recipe("paper")`` gives the published one (SGD 0.1, momentum
    0.9 with the public code's dampening 0.9, weight decay 1e-7, clip 5, BCE)."""

    epochs: int = 10
    batch_size: int = 4
    optimizer: str = "adam"  # adam | sgd (paper)
    lr: float = 0.002
    momentum: float = 0.9
    dampening: float = 0.0  # SGD only; the public SuperFusion code uses 0.9
    weight_decay: float = 1e-7
    grad_clip: float = 5.0
    schedule: str = "cosine"  # none | cosine | step (x0.1 at 70 % of the steps)
    warmup_steps: int = 30  # linear warm-up from lr/10 over this many steps
    workers: int = 2
    seed: int = 0
    device: str = "cpu"  # cpu | cuda | auto
    max_steps: int | None = None  # stop (with a checkpoint) after this many steps in all
    time_limit_s: float | None = None  # stop like max_steps once the run has taken this long
    checkpoint_every: int | None = None  # also checkpoint every N steps inside an epoch
    threads: int | None = None  # torch intra-op threads in the main process
    precision: str = "auto"  # auto | fp32 | bf16 (autocast + channels-last)
    bn_recalibrate: int = 20  # before validation, re-estimate BatchNorm statistics over N train batches
    prebuild_cache: bool = True  # fill the sample cache before training (else: lazily, in the workers)
    init_from: str | None = None  # start from this checkpoint's weights (fine-tuning; a fresh optimiser)
    progress: bool = True
    augment: AugmentConfig = field(default_factory=AugmentConfig)
    loss: LossConfig = field(default_factory=lambda: LossConfig(seg_class_weights=DEFAULT_CLASS_WEIGHTS))

    def validate(self) -> "TrainConfig":
        if self.precision not in PRECISIONS:
            raise ConfigError(f"precision: expected one of {PRECISIONS}, got {self.precision!r}")
        if not 0.0 <= self.dampening < 1.0:
            raise ConfigError(f"dampening: expected 0 <= dampening < 1, got {self.dampening}")
        if self.optimizer not in ("sgd", "adam"):
            raise ConfigError(f"optimizer: expected 'sgd' or 'adam', got {self.optimizer!r}")
        if self.schedule not in SCHEDULES:
            raise ConfigError(f"schedule: expected one of {SCHEDULES}, got {self.schedule!r}")
        if self.epochs < 1 or self.batch_size < 1:
            raise ConfigError(f"epochs / batch_size: expected >= 1, got {self.epochs} / {self.batch_size}")
        if not self.lr > 0:
            raise ConfigError(f"lr: expected > 0, got {self.lr}")
        if self.device not in ("cpu", "cuda", "auto"):
            raise ConfigError(f"device: expected cpu, cuda or auto, got {self.device!r}")
        return self

    def to_dict(self) -> dict:
        return asdict(self)


#: CE weights of the default recipe, one per class (runtime.types.CLASS_TABLE says why)
DEFAULT_CLASS_WEIGHTS = CLASS_LOSS_WEIGHTS

#: Named recipes: the TrainConfig fields each one sets (explicit flags override them).
RECIPES = {
    "default": dict(optimizer="adam", lr=0.002, momentum=0.9, dampening=0.0, weight_decay=1e-7, grad_clip=5.0,
                    schedule="cosine", warmup_steps=30, bn_recalibrate=20,
                    loss=dict(seg_loss="ce", seg_class_weights=DEFAULT_CLASS_WEIGHTS)),
    # the paper / public SuperFusion code: SGD 0.1, momentum 0.9 with dampening 0.9, no
    # schedule, BCE with pos_weight 2.13 on the one-hot (the paper's text says CE)
    "paper": dict(optimizer="sgd", lr=0.1, momentum=0.9, dampening=0.9, weight_decay=1e-7, grad_clip=5.0,
                  schedule="none", warmup_steps=0, bn_recalibrate=0,
                  loss=dict(seg_loss="bce", seg_class_weights=None)),
}


def recipe(name: str, **overrides) -> TrainConfig:
    """A TrainConfig of a named recipe (``RECIPES``), with field overrides; ``loss``
    overrides may be a dict of LossConfig fields."""
    if name not in RECIPES:
        raise ConfigError(f"recipe: expected one of {sorted(RECIPES)}, got {name!r}")
    fields = dict(RECIPES[name])
    loss = dict(fields.pop("loss"))
    extra = overrides.pop("loss", None)
    if isinstance(extra, LossConfig):
        extra = asdict(extra)
    loss.update(extra or {})
    fields.update(overrides)
    return TrainConfig(loss=LossConfig(**loss), **fields).validate()


def bf16_supported(device: torch.device) -> bool:
    """Whether bfloat16 autocast runs on fast units here (CUDA, or a CPU with AMX /
    AVX512-BF16); elsewhere bf16 on CPU is emulated and slower than float32."""
    if device.type == "cuda":
        return torch.cuda.is_bf16_supported()
    cpu = getattr(torch, "cpu", None)
    checks = ("_is_amx_tile_supported", "_is_avx512_bf16_supported")
    return any(bool(getattr(cpu, c, lambda: False)()) for c in checks)


def resolve_precision(name: str, device: torch.device) -> str:
    if name == "auto":
        return "bf16" if bf16_supported(device) else "fp32"
    return name


def resolve_device(name: str) -> torch.device:
    if name == "auto":
        return torch.device("cuda" if torch.cuda.is_available() else "cpu")
    if name == "cuda" and not torch.cuda.is_available():
        raise ConfigError("device: 'cuda' asked for but torch sees no CUDA device (use --device cpu or auto)")
    return torch.device(name)


def seed_everything(seed: int) -> None:
    random.seed(seed)
    np.random.seed(seed % (2 ** 32))
    torch.manual_seed(seed)


def lr_factor(schedule: str, step: int, total: int, warmup: int = 0) -> float:
    """Multiplier of the base lr at optimisation step ``step`` (0-based) of ``total``."""
    f = 1.0
    if warmup > 0 and step < warmup:
        f = 0.1 + 0.9 * step / warmup
    p = min(step / max(total, 1), 1.0)
    if schedule == "cosine":
        f *= 0.5 * (1.0 + math.cos(math.pi * p))
    elif schedule == "step":
        f *= 0.1 if p >= 0.7 else 1.0
    return f


def rng_state() -> dict:
    return {"python": random.getstate(), "numpy": np.random.get_state(), "torch": torch.get_rng_state(),
            "cuda": torch.cuda.get_rng_state_all() if torch.cuda.is_available() else []}


def set_rng_state(s: dict) -> None:
    random.setstate(s["python"])
    np.random.set_state(s["numpy"])
    torch.set_rng_state(s["torch"])
    if s.get("cuda") and torch.cuda.is_available():
        torch.cuda.set_rng_state_all(s["cuda"])


def save_atomic(obj, path: Path) -> None:
    """torch.save to a temporary file next to ``path``, then rename it over ``path``."""
    with atomic_path(path) as tmp:
        torch.save(obj, tmp)


def load_checkpoint(path: str | Path, map_location: "str | torch.device" = "cpu") -> dict:
    path = Path(path)
    if not path.is_file():
        raise ModelError(f"checkpoint not found: {path}")
    try:
        return torch.load(path, map_location=map_location, weights_only=False)
    except Exception as e:  # noqa: BLE001 - any unpickling failure means a bad file
        raise ModelError(f"checkpoint {path} is not readable: {e}") from None


def trained_model(path: str | Path, map_location="cpu"):
    """(model in eval mode, the checkpoint dict) from a checkpoint written by ``fit`` (or
    ``import-checkpoint``); a ModelError when it lacks the config or the weights."""
    ck = load_checkpoint(path, map_location)
    if "config" not in ck or "model" not in ck:
        raise ModelError(f"checkpoint {path}: expected 'config' and 'model' entries, found {sorted(ck)}")
    model = build_model(ModelConfig.from_json(ck["config"]))
    model.load_state_dict(ck["model"])
    return model.eval(), ck


def model_from_checkpoint(path: str | Path, map_location="cpu"):
    """(model in eval mode, ModelConfig) from a checkpoint written by ``fit``."""
    model, _ = trained_model(path, map_location)
    return model, model.cfg


def markdown_iou(result: dict) -> str:
    """IoU result ({class: {interval: iou}}) as a Markdown table (percent)."""
    names = list(next(iter(result.values())).keys())
    lines = ["| class | " + " | ".join(f"{n} m" if n != "all" else "all" for n in names) + " |",
             "|---|" + "---:|" * len(names)]
    for cls, row in result.items():
        cells = ["n/a" if not np.isfinite(row[n]) else f"{100 * row[n]:.1f}" for n in names]
        lines.append(f"| {cls} | " + " | ".join(cells) + " |")
    return "\n".join(lines)


_IMAGE_INPUTS = ("image", "sparse_depth")


def _to(batch: dict, device: torch.device, channels_last: bool = False) -> dict:
    out = {k: v.to(device, non_blocking=True) for k, v in batch.items()}
    if channels_last:
        for k in _IMAGE_INPUTS:
            if k in out and out[k].dim() == 4:
                out[k] = out[k].contiguous(memory_format=torch.channels_last)
    return out


class Precision:
    """The forward-pass context of a precision: ``with p: out = model(...)``, then
    ``p.outputs(out)`` gives float32 outputs for the losses and metrics."""

    def __init__(self, name: str, device: torch.device):
        self.name, self.device = name, device
        self.channels_last = name == "bf16"
        self._ctx = None

    def __enter__(self):
        self._ctx = torch.autocast(self.device.type, dtype=torch.bfloat16, enabled=self.name == "bf16")
        return self._ctx.__enter__()

    def __exit__(self, *exc):
        assert self._ctx is not None
        return self._ctx.__exit__(*exc)

    def inputs(self, batch: dict) -> dict:
        return _to(batch, self.device, self.channels_last)

    @staticmethod
    def outputs(out: dict) -> dict:
        return {k: v.float() for k, v in out.items()}

    def prepare(self, model: torch.nn.Module) -> torch.nn.Module:
        return model.to(memory_format=torch.channels_last) if self.channels_last else model  # type: ignore[call-overload]


def _silent(*_a, **_k) -> None:
    """The log of the ranks other than 0."""


def recalibrate_bn(model, loader, batches: int, device, precision: "Precision | None" = None) -> int:
    """Re-estimate every BatchNorm's running mean / var as the plain average over
    ``batches`` batches (train-mode forward, no gradients, weights untouched).

    With few, fast-moving SGD steps the exponential running averages lag the weights and
    eval-mode outputs drift far from train-mode ones; this puts them back in step.
    Returns the number of batches used."""
    bns = [m for m in model.modules() if isinstance(m, torch.nn.modules.batchnorm._BatchNorm)]
    if not bns or batches <= 0:
        return 0
    saved = [m.momentum for m in bns]
    for m in bns:
        m.reset_running_stats()
        m.momentum = None  # cumulative average
    model.train()
    n = 0
    prec = precision or Precision("fp32", torch.device(device))
    with torch.no_grad():
        for inputs, _, _ in loader:
            with prec:
                model(**prec.inputs(inputs))
            n += 1
            if n >= batches:
                break
    for m, mom in zip(bns, saved):
        m.momentum = mom
    return n


def _val_batches(model, loader, criterion, device, metrics, progress: bool, prec: "Precision") -> list:
    """The validation pass over ``loader``: per batch (loss terms, samples); predictions go
    into ``metrics`` (if not None)."""
    from tqdm import tqdm

    model.eval()
    batches = []
    with torch.no_grad():
        for inputs, targets, meta in tqdm(loader, desc="val", leave=False, disable=not progress):
            with prec:
                out = model(**prec.inputs(inputs))
            out = prec.outputs(out)
            total, terms = criterion(out, _to(targets, device))
            terms["total"] = float(total)
            batches.append((terms, len(meta["tokens"])))
            if metrics is not None:
                pred = out["semantic"].argmax(1).cpu().numpy()
                for p, g in zip(pred, meta["gt_semantic"]):
                    metrics.add(p, g)
    return batches


def _val_result(batches: list, metrics) -> dict:
    """Mean loss terms (each batch weighted by its samples, summed in batch order), samples,
    and the metrics' result."""
    sums: dict[str, float] = {}
    n = 0
    for terms, k in batches:
        for name, v in terms.items():
            sums[name] = sums.get(name, 0.0) + v * k
        n += k
    res = {"loss": {k: v / max(n, 1) for k, v in sums.items()}, "samples": n}
    if metrics is not None:
        res["iou"] = metrics.result()
    return res


def evaluate(model, loader, criterion, device, make_metrics: Callable | None, progress: bool = False,
             precision: "Precision | None" = None) -> dict:
    """Validation pass: mean loss terms and (with ``make_metrics``) the IoU result."""
    prec = precision or Precision("fp32", torch.device(device))
    metrics = make_metrics() if make_metrics is not None else None
    return _val_result(_val_batches(model, loader, criterion, device, metrics, progress, prec), metrics)


def val_part(n: int, batch: int, info: "ddp.DistInfo") -> range:
    """The validation samples of this rank: a contiguous run of WHOLE batches of the
    one-process order (``batch`` samples each, the last one possibly fewer), the batches
    shared out as evenly as possible (empty on the last ranks when there are fewer batches
    than ranks)."""
    mine = np.array_split(np.arange(-(-n // batch)), info.world)[info.rank]
    if not len(mine):
        return range(0)
    return range(int(mine[0]) * batch, min((int(mine[-1]) + 1) * batch, n))


def validate(model, val_set: MapDataset, criterion, device, make_metrics: Callable | None, cfg: TrainConfig,
             precision: "Precision", info: "ddp.DistInfo") -> dict:
    """``evaluate`` on ``val_set`` in batches of ``cfg.batch_size``. Data-parallel, every
    rank evaluates its run of whole batches (``val_part``) with no collective inside (the
    count-normalised loss terms take their denominators in the batch, as in one process),
    then the per-batch loss terms and the metric accumulators of all ranks are combined
    (``metrics.merge``) in one exchange that every rank enters (also one without a batch,
    and one whose part raised: the others then raise ``distributed.RankFailed``). The batches
    are those of one process, so the result is one process's on the same weights: the IoU
    counts exactly, the loss terms too (summed in the same batch order)."""
    if not info.enabled:
        vl = make_loader(val_set, cfg.batch_size, 0, False, cfg.workers, cfg.seed)
        return evaluate(model, vl, criterion, device, make_metrics, cfg.progress, precision)
    mine = val_part(len(val_set), cfg.batch_size, info)

    def run() -> tuple[list, object]:
        metrics = make_metrics() if make_metrics is not None else None
        if not mine:
            return [], metrics
        sub = copy.copy(val_set)  # the same cache, this rank's samples
        sub.tokens = [val_set.tokens[i] for i in mine]
        vl = make_loader(sub, cfg.batch_size, 0, False, cfg.workers, cfg.seed)
        with ddp.local_losses():
            return _val_batches(model, vl, criterion, device, metrics, cfg.progress and info.main, precision), metrics

    batches: list = []
    metrics = make_metrics() if make_metrics is not None else None
    for part_batches, part_metrics in ddp.together(run, info, "validation"):  # in rank = batch order
        batches += part_batches
        if metrics is not None:
            metrics.merge(part_metrics)
    return _val_result(batches, metrics)


def _write_epoch(out: Path, record: dict, state: dict, is_best: bool) -> None:
    """metrics.jsonl, val_epoch_N.json, checkpoint.pt (and best.pt) at the end of an epoch."""
    with open(out / "metrics.jsonl", "a") as f:
        f.write(json.dumps(jsonable(record)) + "\n")
    (out / f"val_epoch_{record['epoch']}.json").write_text(json.dumps(jsonable(record), indent=2))
    save_atomic(state, out / "checkpoint.pt")
    if is_best:
        save_atomic(state, out / "best.pt")


def fit(model_cfg: ModelConfig, train_set: MapDataset, val_set: MapDataset | None, out: str | Path,
        cfg: TrainConfig | None = None, make_metrics: Callable | None = None, resume: bool = False,
        log: Callable[[str], None] = print) -> dict:
    """Train (or resume) and return a summary: epochs, steps, last and best validation,
    wall time. See the module docstring for the files written to ``out``. Launched by
    ``torchrun`` (WORLD_SIZE > 1) it trains data-parallel (``export.distributed``): the
    batch is the global one, every rank validates its part of ``val_set``, rank 0 writes."""
    cfg = (cfg or TrainConfig()).validate()
    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    if cfg.threads:
        torch.set_num_threads(int(cfg.threads))
    device = resolve_device(cfg.device)
    info = ddp.from_env()
    if info.enabled and device.type == "cuda":
        device = torch.device("cuda", info.local_rank)
        torch.cuda.set_device(device)
    if info.enabled and cfg.batch_size < info.world:
        raise ConfigError(f"--batch-size {cfg.batch_size} is the global batch: it must be at least the "
                          f"{info.world} processes")
    tail = len(train_set) % cfg.batch_size
    if info.enabled and 0 < tail < info.world:
        raise ConfigError(f"--batch-size {cfg.batch_size}: the last global batch of the {len(train_set)} training "
                          f"samples would have {tail}, fewer than the {info.world} processes (a process without a "
                          f"sample cannot take the step with the others); expected a batch size that divides "
                          f"{len(train_set)} or leaves at least {info.world} samples over")
    if info.enabled and val_set is not None and make_metrics is not None \
            and not callable(getattr(make_metrics(), "merge", None)):
        raise ConfigError("make_metrics: data-parallel validation combines the ranks' metrics; expected an "
                          "object with a merge(other) method (as evaluation.iou.IoUAccumulator)")
    backend = ddp.setup(info, device)
    try:
        return _fit(model_cfg, train_set, val_set, out, cfg, make_metrics, resume, log, device, info, backend)
    finally:
        ddp.teardown(info)


@dataclass
class _Run:
    """One training run as ``_fit`` carries it from step to step: its fixed parts (the
    configurations, this process, the output folder) and its moving ones (the network,
    the optimiser, the global step, the best validation mean IoU so far)."""

    model_cfg: ModelConfig
    cfg: TrainConfig
    info: Any  # distributed.DistInfo: this process's rank in the run
    device: torch.device
    log: Callable[..., None]
    out: Path
    prec: Precision
    model: Any
    opt: Any
    criterion: Any
    net: Any = None  # the model, or its DistributedDataParallel wrapper
    step: int = 0
    best: float = -1.0
    t0: float = 0.0
    steps_per_epoch: int = 0

    @property
    def main(self) -> bool:
        return bool(self.info.main)

    @property
    def ck_path(self) -> Path:
        return self.out / "checkpoint.pt"

    def checkpoint(self, epoch: int, step_in_epoch: int) -> dict:
        return {"model": self.model.state_dict(), "optimizer": self.opt.state_dict(), "epoch": epoch,
                "step": self.step, "step_in_epoch": step_in_epoch, "rng": rng_state(),
                "config": self.model_cfg.to_json(), "train_config": jsonable(self.cfg.to_dict()), "best": self.best,
                "precision": self.prec.name}

    def on_main(self, fn, *args) -> Callable[[], None]:
        """``fn(*args)`` on rank 0, nothing elsewhere (for ``distributed.together``)."""
        return lambda: fn(*args) if self.main else None

    def save(self, epoch: int, step_in_epoch: int) -> None:
        """The resumable checkpoint written by rank 0, the others waiting for it."""
        state = self.checkpoint(epoch, step_in_epoch)
        ddp.together(self.on_main(save_atomic, state, self.ck_path), self.info, f"checkpoint at step {self.step}")


def _fit(model_cfg, train_set, val_set, out: Path, cfg: TrainConfig, make_metrics, resume: bool, log, device,
         info, backend) -> dict:
    if not info.main:
        log = _silent
    run = _start_run(model_cfg, out, cfg, log, device, info)
    start_epoch, skip = _resume(run) if resume else (0, 0)
    if cfg.init_from and not resume:
        _init_weights(run, Path(cfg.init_from))
    run.net = _parallel(run, backend)
    # the cache first (all workers busy with it, one progress bar), then the epochs
    run.t0 = time.time()
    _fill_cache(run, train_set, val_set)
    run.steps_per_epoch = -(-len(train_set) // cfg.batch_size)
    summary = {"out": str(out), "epochs": cfg.epochs, "steps_per_epoch": run.steps_per_epoch, "device": str(device),
               "precision": run.prec.name}
    if run.prec.name == "bf16" and not bf16_supported(device):
        log("warning: this CPU has no bf16 matrix units (AMX / AVX512-BF16): bf16 autocast is emulated here, "
            "about 10x slower than fp32 (bench/bench_train.py: 39.5 vs 4.2 s a long-preset step on a 2-core "
            "AMD EPYC)")
    log(f"precision {run.prec.name}" + (" (autocast, channels-last)" if run.prec.name == "bf16" else "")
        + f", {cfg.optimizer} lr {cfg.lr}, schedule {cfg.schedule}, batch {cfg.batch_size}")
    last_val = None
    for epoch in range(start_epoch, cfg.epochs):
        t_epoch = time.time()
        train_terms, k_in_epoch, stopped, timed_out = _train_epoch(run, train_set, epoch, skip)
        skip = 0
        partial = stopped and k_in_epoch < run.steps_per_epoch
        if partial and not timed_out:  # --max-steps: checkpoint only (a time limit validates too)
            run.save(epoch, k_in_epoch)
            log(f"stopped at step {run.step}; resumable checkpoint {run.ck_path}")
            summary.update(stopped_at_step=run.step, train=train_terms)
            break
        record = {"epoch": epoch + 1, "partial": partial, "step": run.step, "lr": run.opt.param_groups[0]["lr"],
                  "train": train_terms, "train_time_s": time.time() - t_epoch}
        last_val, is_best = _close_epoch(run, epoch, record, train_set, val_set, make_metrics, t_epoch, last_val)
        state = run.checkpoint(epoch, k_in_epoch) if partial else run.checkpoint(epoch + 1, 0)
        ddp.together(run.on_main(_write_epoch, out, record, state, is_best), info, f"writing epoch {epoch + 1}")
        if stopped:
            summary.update(stopped_at_step=run.step)
            break
    summary.update(step=run.step, best_mean_iou=run.best if run.best >= 0 else None, last_val=last_val,
                   wall_s=time.time() - run.t0)
    return summary


def _start_run(model_cfg, out: Path, cfg: TrainConfig, log, device, info) -> _Run:
    """The seeded network (BatchNorm synchronised across processes when data-parallel, in
    the run's precision), its optimiser and the loss."""
    prec = Precision(resolve_precision(cfg.precision, device), device)
    seed_everything(cfg.seed)
    model = build_model(model_cfg).to(device)
    if info.enabled:
        model = ddp.convert_sync_batchnorm(model, device)
    model = prec.prepare(model)
    if cfg.optimizer == "adam":
        opt = torch.optim.Adam(model.parameters(), lr=cfg.lr, weight_decay=cfg.weight_decay)
    else:
        opt = torch.optim.SGD(model.parameters(), lr=cfg.lr, momentum=cfg.momentum, dampening=cfg.dampening,
                              weight_decay=cfg.weight_decay)
    criterion = SuperFusionLoss(cfg.loss, depth_supervision=model_cfg.depth_supervision)
    return _Run(model_cfg, cfg, info, device, log, out, prec, model, opt, criterion)


def _config_diff(saved: ModelConfig, current: ModelConfig, ignore: tuple[str, ...] = ()) -> list[str]:
    """The model-config fields (sorted) in which a checkpoint's config differs from this run's,
    leaving out ``ignore``: what --resume and --init-from refuse a checkpoint for."""
    a = {k: v for k, v in saved.to_dict().items() if k not in ignore}
    b = {k: v for k, v in current.to_dict().items() if k not in ignore}
    return sorted(k for k in set(a) | set(b) if a.get(k) != b.get(k))


def _resume(run: _Run) -> tuple[int, int]:
    """The run's network, optimiser, step, best IoU and random state from its checkpoint
    (which must be of the same model config and precision); returns the epoch to start and
    the steps of it already done."""
    ck_path, prec, cfg = run.ck_path, run.prec, run.cfg
    if not ck_path.is_file():
        raise ModelError(f"--resume: no checkpoint at {ck_path}")
    ck = load_checkpoint(ck_path, run.device)
    saved = ModelConfig.from_json(ck["config"])
    diff = _config_diff(saved, run.model_cfg)
    if diff:
        raise ConfigError(f"--resume: {ck_path} was trained with another model config "
                          f"({saved.preset}/{saved.variant}, differs in {', '.join(diff)}); use a new --out")
    run.model.load_state_dict(ck["model"])
    run.opt.load_state_dict(ck["optimizer"])
    if ck.get("precision", prec.name) != prec.name:  # (checkpoints before this field: not checked)
        raise ConfigError(f"--resume: {ck_path} was trained in {ck['precision']}, this run would train in "
                          f"{prec.name} (--precision {cfg.precision} on this machine); pass --precision "
                          f"{ck['precision']} to continue the same run")
    start_epoch, run.step, skip, run.best = ck["epoch"], ck["step"], ck["step_in_epoch"], ck.get("best", -1.0)
    set_rng_state(ck["rng"])
    run.log(f"resumed from {ck_path}: epoch {start_epoch + 1}, step {run.step} ({skip} steps into the epoch)")
    return start_epoch, skip


def _init_weights(run: _Run, ck_path: Path) -> None:
    """Fine-tuning: the network's weights (and BatchNorm statistics) from another run's
    checkpoint of the same model config; the optimiser, schedule and step start afresh."""
    if not ck_path.is_file():
        raise ModelError(f"--init-from: no checkpoint at {ck_path}")
    ck = load_checkpoint(ck_path, run.device)
    diff = _config_diff(ModelConfig.from_json(ck["config"]), run.model_cfg, ignore=("extra",))
    if diff:
        raise ConfigError(f"--init-from: {ck_path} is of another model config (differs in {', '.join(diff)}); "
                          "expected the preset, variant and settings of this run")
    run.model.load_state_dict(ck["model"])
    run.log(f"weights from {ck_path} (its step {ck.get('step')}); optimiser and schedule start afresh")


def _parallel(run: _Run, backend):
    """The network the steps call: the model itself, or wrapped for data-parallel training."""
    info, cfg = run.info, run.cfg
    if not info.enabled:
        return run.model
    from torch.nn.parallel import DistributedDataParallel

    net = DistributedDataParallel(run.model, device_ids=[run.device.index] if run.device.type == "cuda" else None)
    per = -(-cfg.batch_size // info.world)
    run.log(f"data-parallel: {info.world} processes ({backend}), global batch {cfg.batch_size} "
            f"(up to {per} per process), learning rate {cfg.lr} for that global batch (no scaling: "
            "the steps are those of one process on the same batch); BatchNorm synchronised")
    return net


def _fill_cache(run: _Run, train_set, val_set) -> None:
    """The sample cache built on rank 0 (all workers busy with it, one progress bar) while
    the other processes wait."""
    cfg = run.cfg

    def fill_cache() -> None:
        for ds in (train_set, val_set):
            if run.main and ds is not None and cfg.prebuild_cache:
                built = build_cache(ds, cfg.workers, cfg.progress)
                if built:
                    run.log(f"cached {built} samples in {ds.folder} ({time.time() - run.t0:.0f} s)")

    ddp.together(fill_cache, run.info, "building the sample cache")  # the others wait for rank 0 here


def _train_epoch(run: _Run, train_set, epoch: int, skip: int) -> tuple[dict[str, float], int, bool, bool]:
    """The steps of one epoch (from step ``skip`` of it), stopping at --max-steps or the time
    limit, with the periodic resumable checkpoints; returns the mean loss terms, the steps of
    the epoch done, whether the run stopped early and whether by the time limit."""
    from tqdm import tqdm

    cfg, info, opt, prec = run.cfg, run.info, run.opt, run.prec
    run.model.train()
    loader = make_loader(train_set, cfg.batch_size, epoch, True, cfg.workers, cfg.seed, skip_batches=skip,
                         shard=info)
    sums: dict[str, float] = {}
    n = 0
    bar = tqdm(loader, desc=f"epoch {epoch + 1}/{cfg.epochs}", total=run.steps_per_epoch, initial=skip,
               disable=not (cfg.progress and run.main), dynamic_ncols=True)
    k_in_epoch = skip
    stopped = timed_out = False
    for inputs, targets, meta in bar:
        for g in opt.param_groups:
            g["lr"] = cfg.lr * lr_factor(cfg.schedule, run.step, run.steps_per_epoch * cfg.epochs, cfg.warmup_steps)
        with prec:
            outputs = run.net(**prec.inputs(inputs))
        total, terms = run.criterion(prec.outputs(outputs), _to(targets, run.device))
        opt.zero_grad(set_to_none=True)
        terms = ddp.mean_terms(terms, info)
        if ddp.all_finite(total, info):
            total.backward()
            gnorm = float(torch.nn.utils.clip_grad_norm_(run.model.parameters(), cfg.grad_clip))
            opt.step()
        else:
            gnorm = float("nan")
            run.log(f"warning: non-finite loss at step {run.step} ({terms}); step skipped")
        terms["total"] = float(total.detach())
        for name, v in terms.items():
            sums[name] = sums.get(name, 0.0) + v
        n += 1
        run.step += 1
        k_in_epoch += 1
        bar.set_postfix({k: f"{v:.3f}" for k, v in terms.items()} | {"gn": f"{gnorm:.2f}"}, refresh=False)
        if cfg.max_steps is not None and run.step >= cfg.max_steps:
            stopped = True
            break
        if cfg.time_limit_s and ddp.any_rank(time.time() - run.t0 > cfg.time_limit_s, info):
            run.log(f"time limit of {cfg.time_limit_s:.0f} s reached at step {run.step}")
            stopped = timed_out = True
            break
        if cfg.checkpoint_every and run.step % cfg.checkpoint_every == 0 and k_in_epoch < run.steps_per_epoch:
            run.save(epoch, k_in_epoch)
    bar.close()
    return {k: v / max(n, 1) for k, v in sums.items()}, k_in_epoch, stopped, timed_out


def _close_epoch(run: _Run, epoch: int, record: dict, train_set, val_set, make_metrics, t_epoch: float,
                 last_val: dict | None) -> tuple[dict | None, bool]:
    """The end of an epoch: BatchNorm re-estimated (when asked), validation and the time into
    ``record``, the log line, the best IoU so far; returns the latest validation and whether
    this epoch is the best."""
    cfg, device, prec, info, log = run.cfg, run.device, run.prec, run.info, run.log
    if cfg.bn_recalibrate > 0:  # every rank (synchronised BatchNorm), on its shards
        rl = make_loader(train_set, cfg.batch_size, epoch, True, cfg.workers, cfg.seed, shard=info)
        t_bn = time.time()
        used = recalibrate_bn(run.model, rl, cfg.bn_recalibrate, device, prec)
        record["bn_recalibrated_batches"] = used
        log(f"BatchNorm statistics re-estimated over {used} train batches ({time.time() - t_bn:.0f} s)")
    if val_set is not None:  # every rank, on its part (no rank waits alone in a collective)
        last_val = validate(run.model, val_set, run.criterion, device, make_metrics, cfg, prec, info)
        record["val"] = last_val
        if "iou" in last_val:
            log(f"epoch {epoch + 1} validation IoU (%), {last_val['samples']} samples:\n"
                + markdown_iou(last_val["iou"]))
            miou = last_val["iou"].get("mean", {}).get("all", float("nan"))
            record["mean_iou_all"] = miou
    record["time_s"] = time.time() - t_epoch
    log(f"epoch {epoch + 1}: train " + ", ".join(f"{k} {v:.4f}" for k, v in record["train"].items())
        + (f"; val total {last_val['loss']['total']:.4f}" if last_val else "")
        + f" ({record['time_s']:.0f} s)")
    miou = record.get("mean_iou_all")
    miou = float("nan") if miou is None else float(miou)
    is_best = math.isfinite(miou) and miou > run.best
    if is_best:
        run.best = float(miou)
    return last_val, is_best
