"""Loss terms: values on hand-made cases, masks, and the paper's weighting."""
import numpy as np
import pytest
import torch
import torch.nn.functional as F

from superfusion.datasets.rasterize import rasterize
from superfusion.export.losses import (
    LossConfig,
    SuperFusionLoss,
    depth_focal_loss,
    direction_loss,
    discriminative_loss,
    network_targets,
    segmentation_loss,
)
from superfusion.runtime.grid import BEVGrid
from superfusion.runtime.types import MapElement


def test_segmentation_ce_and_bce_variants():
    logits = torch.randn(2, 4, 5, 6)
    target = torch.randint(0, 4, (2, 5, 6))
    assert torch.isclose(segmentation_loss(logits, target), F.cross_entropy(logits, target))
    onehot = F.one_hot(target, 4).permute(0, 3, 1, 2).float()
    big = onehot * 20 - 10  # confident and right
    assert segmentation_loss(big, target, "bce") < 1e-3
    assert segmentation_loss(-big, target, "bce") > 5
    with pytest.raises(ValueError, match="seg_loss"):
        segmentation_loss(logits, target, "dice")


def test_segmentation_class_weights_raise_the_cost_of_missing_a_rare_class():
    target = torch.zeros(1, 4, 4, dtype=torch.long)
    target[0, 0, 0] = 2  # one ped-crossing pixel, the rest background
    logits = torch.zeros(1, 4, 4, 4)
    logits[:, 0] = 5.0  # predicts background everywhere
    plain = segmentation_loss(logits, target)
    weighted = segmentation_loss(logits, target, class_weights=(1.0, 2.0, 4.0, 2.0))
    assert weighted > plain * 2  # the missed ped pixel weighs 4x in a weighted mean
    same = segmentation_loss(logits, target, class_weights=(1.0, 1.0, 1.0, 1.0))
    assert torch.isclose(same, plain)
    with pytest.raises(ValueError, match="seg_class_weights"):
        segmentation_loss(logits, target, class_weights=(1.0, 2.0))


def _two_instances(emb_a, emb_b, spread=0.0):
    E = len(emb_a)
    inst = torch.zeros(1, 4, 4, dtype=torch.long)
    inst[0, :2] = 1
    inst[0, 2:3] = 2
    emb = torch.zeros(1, E, 4, 4)
    emb[0, :, :2] = torch.tensor(emb_a)[:, None, None]
    emb[0, :, 2:3] = torch.tensor(emb_b)[:, None, None]
    emb[0, 0, 0, 0] += spread
    return emb, inst


def test_discriminative_loss_pull_push_terms():
    # tight clusters, centres 4 apart (> delta_d = 3): no pull, no push
    emb, inst = _two_instances([2.0, 0.0], [-2.0, 0.0])
    pull, push, reg = discriminative_loss(emb, inst)
    assert pull == 0 and push == 0 and reg > 0
    # centres 1 apart: push = relu(3 - 1)^2 = 4 for the (symmetric) pair
    emb, inst = _two_instances([0.5, 0.0], [-0.5, 0.0])
    assert torch.isclose(discriminative_loss(emb, inst)[1], torch.tensor(4.0))
    # one pixel far from its instance mean: pull > 0, and background pixels never count
    emb, inst = _two_instances([2.0, 0.0], [-2.0, 0.0], spread=4.0)
    pull = discriminative_loss(emb, inst)[0]
    assert pull > 0
    emb2 = emb.clone()
    emb2[0, :, 3] = 100.0  # row 3 is background
    assert torch.isclose(discriminative_loss(emb2, inst)[0], pull)
    # no instance at all: zero, with a gradient path
    e = torch.randn(1, 16, 4, 4, requires_grad=True)
    total = sum(discriminative_loss(e, torch.zeros(1, 4, 4, dtype=torch.long)))
    assert total == 0
    total.backward()


def test_direction_loss_prefers_the_two_hot_and_ignores_background():
    g = BEVGrid(1.0)
    gt = rasterize([MapElement(1, [[0, 0.2], [89, 0.2]])], g)
    t = network_targets([gt])
    two_hot, mask = t["direction"], t["direction_mask"]
    assert mask.sum() > 0 and torch.allclose(two_hot.sum(1), torch.ones(1, *g.shape))
    good = torch.log(two_hot.clamp(min=1e-6))
    bad = torch.zeros_like(good)
    assert direction_loss(good, two_hot, mask) < direction_loss(bad, two_hot, mask)
    # the minimum of the soft cross-entropy is the target's entropy, log 2 for two bins
    assert abs(float(direction_loss(good, two_hot, mask)) - np.log(2)) < 1e-3
    noisy = good.clone()
    noisy[:, :, ~mask[0]] = torch.randn_like(noisy[:, :, ~mask[0]]) * 10
    assert torch.isclose(direction_loss(noisy, two_hot, mask), direction_loss(good, two_hot, mask))


def test_depth_focal_loss_reduces_to_ce_and_ignores_negative_targets():
    logits = torch.randn(2, 89, 3, 4)
    target = torch.randint(0, 89, (2, 3, 4))
    ce = F.cross_entropy(logits, target)
    assert torch.isclose(depth_focal_loss(logits, target, gamma=0.0, alpha=1.0), ce)
    assert depth_focal_loss(logits, target) < ce  # down-weighted
    ign = target.clone()
    ign[0] = -1
    assert torch.isclose(depth_focal_loss(logits, ign, 0.0, 1.0), F.cross_entropy(logits[1:], target[1:]))


def test_total_loss_uses_paper_weights_and_the_depth_switch():
    g = BEVGrid(1.0)
    gt = rasterize([MapElement(1, [[0, 0.2], [89, 0.2]]), MapElement(3, [[0, 5.0], [89, 5.0]])], g)
    H, W = g.shape
    t = network_targets([gt], [np.full((2, 3), 88)])
    out = {"semantic": torch.randn(1, 4, H, W), "embedding": torch.randn(1, 16, H, W),
           "direction": torch.randn(1, 37, H, W), "depth": torch.randn(1, 89, 2, 3)}
    total, terms = SuperFusionLoss()(out, t)
    assert set(terms) == {"seg", "instance", "direction", "depth"}
    expect = terms["seg"] + terms["instance"] + 0.2 * terms["direction"] + terms["depth"]
    assert abs(float(total) - expect) < 1e-4
    total2, terms2 = SuperFusionLoss(LossConfig(), depth_supervision=False)(out, t)
    assert "depth" not in terms2 and abs(float(total2) - (expect - terms["depth"])) < 1e-4
