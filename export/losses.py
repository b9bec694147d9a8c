"""Training losses (paper weights: depth 1, segmentation 1, instance 1, direction 0.2).

- Segmentation: softmax cross-entropy over the classes, background included (the paper's choice;
  ``seg_loss="bce"`` gives the public code's BCE-with-logits on the one-hot with
  pos_weight 2.13 instead).
- Instance embedding: discriminative loss (De Brabandere et al.) with delta_v 0.5,
  delta_d 3.0, alpha = beta = 1, and a 0.001 pull of the centres to the origin. The
  pull term hinges at delta_v around each instance's mean embedding; the push term
  hinges at delta_d between the means of two instances of the same frame.
- Direction: soft cross-entropy against the two-hot target (0.5 on the forward and the
  backward bin), on line pixels only (where the GT has a direction).
- Depth: multi-class focal loss (gamma 2, alpha 0.25) over the D + 1 depth classes at
  the feature resolution; target ``n_depth_bins`` = invalid / out of range is a class,
  target < 0 is ignored.
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import torch
import torch.nn.functional as F
from torch import Tensor, nn


@dataclass
class LossConfig:
    depth_weight: float = 1.0
    seg_weight: float = 1.0
    instance_weight: float = 1.0
    direction_weight: float = 0.2
    seg_loss: str = "ce"  # "ce" (paper) or "bce" (public code, pos_weight 2.13)
    bce_pos_weight: float = 2.13
    # per-class weights of the CE loss, one per class of runtime.types.CLASSES (background
    # first); None = unweighted as the paper. The default recipe's are the class table's
    # (runtime.types.CLASS_LOSS_WEIGHTS: rare ped crossings weigh more).
    seg_class_weights: tuple[float, ...] | None = None
    delta_v: float = 0.5
    delta_d: float = 3.0
    alpha: float = 1.0  # pull (variance) term weight
    beta: float = 1.0  # push (distance) term weight
    gamma_reg: float = 0.001
    focal_gamma: float = 2.0
    focal_alpha: float = 0.25


#: how a loss term's data-dependent denominator (a count of valid pixels, a sum of class
#: weights) is taken: as is in one process; under data-parallel training the mean over the
#: ranks (``set_denominator_reducer``), so that the gradient DDP averages equals that of one
#: process on the whole global batch
_DEN = None


def set_denominator_reducer(fn) -> None:
    """Install (or with None remove) the function applied to every count-normalised loss
    term's denominator (``export.distributed`` sets the all-reduce mean)."""
    global _DEN
    _DEN = fn


def _den(x: Tensor) -> Tensor:
    return x if _DEN is None else _DEN(x)


def segmentation_loss(logits: Tensor, semantic: Tensor, kind: str = "ce", pos_weight: float = 2.13,
                      class_weights: tuple[float, ...] | None = None) -> Tensor:
    """logits (B, C, H, W), semantic (B, H, W) int64 class ids; ``class_weights``
    (C values) weight the CE terms per target class (a weighted mean)."""
    if kind == "ce":
        if class_weights is None:
            return F.cross_entropy(logits, semantic)
        if len(class_weights) != logits.shape[1]:
            raise ValueError(f"seg_class_weights: expected {logits.shape[1]} values, got {len(class_weights)}")
        w = logits.new_tensor(class_weights)
        if _DEN is None:
            return F.cross_entropy(logits, semantic, weight=w)
        # the weighted mean with its denominator (the targets' weights) taken over all ranks
        num = F.cross_entropy(logits, semantic, weight=w, reduction="sum")
        return num / _den(w[semantic].sum().detach())
    if kind == "bce":
        target = F.one_hot(semantic, logits.shape[1]).permute(0, 3, 1, 2).to(logits.dtype)
        return F.binary_cross_entropy_with_logits(logits, target, pos_weight=logits.new_tensor(pos_weight))
    raise ValueError(f"seg_loss: expected 'ce' or 'bce', got {kind!r}")


def discriminative_loss(embedding: Tensor, instance: Tensor, delta_v: float = 0.5, delta_d: float = 3.0,
                        gamma_reg: float = 0.001) -> tuple[Tensor, Tensor, Tensor]:
    """(pull, push, reg) averaged over the frames of the batch.

    embedding (B, E, H, W); instance (B, H, W) int64, 0 = no instance."""
    B, E = embedding.shape[:2]
    zero = embedding.sum() * 0.0
    pull, push, reg = [zero], [zero], [zero]
    for b in range(B):
        ids = instance[b].reshape(-1)
        fg = ids > 0
        if not bool(fg.any()):
            continue
        e = embedding[b].reshape(E, -1)[:, fg].t()  # (n, E)
        _, inv = torch.unique(ids[fg], return_inverse=True)
        K = int(inv.max()) + 1
        onehot = F.one_hot(inv, K).to(e.dtype)  # (n, K)
        counts = onehot.sum(0)
        mu = (onehot.t() @ e) / counts[:, None]  # (K, E)
        d = (e - mu[inv]).norm(dim=1)
        per_inst = (onehot * F.relu(d - delta_v).pow(2)[:, None]).sum(0) / counts
        pull.append(per_inst.mean())
        if K > 1:
            dist = torch.cdist(mu[None], mu[None])[0]
            off = ~torch.eye(K, dtype=torch.bool, device=e.device)
            push.append(F.relu(delta_d - dist[off]).pow(2).mean())
        reg.append(mu.norm(dim=1).mean() * gamma_reg)
    n = max(B, 1)
    return torch.stack(pull).sum() / n, torch.stack(push).sum() / n, torch.stack(reg).sum() / n


def direction_loss(logits: Tensor, two_hot: Tensor, mask: Tensor) -> Tensor:
    """Soft cross-entropy over the 37 bins on pixels where ``mask`` (B, H, W) is true."""
    ce = -(two_hot * F.log_softmax(logits, dim=1)).sum(1)
    m = mask.to(ce.dtype)
    return (ce * m).sum() / _den(m.sum()).clamp(min=1.0)


def depth_focal_loss(logits: Tensor, target: Tensor, gamma: float = 2.0, alpha: float = 0.25) -> Tensor:
    """Focal loss; logits (B, D + 1, h, w), target (B, h, w) int64 (< 0 ignored)."""
    valid = target >= 0
    t = target.clamp(min=0)
    logp = F.log_softmax(logits, dim=1).gather(1, t[:, None])[:, 0]
    loss = -alpha * (1 - logp.exp()).pow(gamma) * logp
    v = valid.to(loss.dtype)
    return (loss * v).sum() / _den(v.sum()).clamp(min=1.0)


class SuperFusionLoss(nn.Module):
    """Weighted sum of the terms; returns (total, {term: value})."""

    def __init__(self, cfg: LossConfig | None = None, depth_supervision: bool = True):
        super().__init__()
        self.cfg = cfg or LossConfig()
        self.depth_supervision = depth_supervision

    def forward(self, outputs: dict[str, Tensor], targets: dict[str, Tensor]):
        c = self.cfg
        terms = {"seg": segmentation_loss(outputs["semantic"], targets["semantic"], c.seg_loss, c.bce_pos_weight,
                                           c.seg_class_weights)}
        pull, push, reg = discriminative_loss(outputs["embedding"], targets["instance"], c.delta_v, c.delta_d, c.gamma_reg)
        terms["instance"] = c.alpha * pull + c.beta * push + reg
        terms["direction"] = direction_loss(outputs["direction"], targets["direction"], targets["direction_mask"])
        total = c.seg_weight * terms["seg"] + c.instance_weight * terms["instance"] + c.direction_weight * terms["direction"]
        if self.depth_supervision and "depth" in outputs and "depth" in targets:
            terms["depth"] = depth_focal_loss(outputs["depth"], targets["depth"], c.focal_gamma, c.focal_alpha)
            total = total + c.depth_weight * terms["depth"]
        return total, {k: float(v.detach()) for k, v in terms.items()}


def network_targets(gts, depth_targets=None) -> dict[str, Tensor]:
    """GTRasters of a batch (and (h_f, w_f) depth classes) -> the loss's target tensors."""
    t = {
        "semantic": torch.from_numpy(np.stack([g.semantic for g in gts]).astype(np.int64)),
        "instance": torch.from_numpy(np.stack([g.instance for g in gts]).astype(np.int64)),
        "direction": torch.from_numpy(np.stack([g.direction_two_hot() for g in gts])),
        "direction_mask": torch.from_numpy(np.stack([g.direction[0] > 0 for g in gts])),
    }
    if depth_targets is not None:
        t["depth"] = torch.from_numpy(np.stack(depth_targets).astype(np.int64))
    return t
