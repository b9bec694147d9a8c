"""The public architecture (the authors' network, export/public.py) and the importer of their
checkpoint (export/public_import.py, ``superfusion import-checkpoint``).

What a user relies on: a file in the authors' exact layout (978 entries, the names and shapes
measured from their model) imports strictly into the full-size public network, a wrong file
is refused with every problem named, and the building blocks that replace torch modules of
theirs (max-unpooling, packed multi-head attention, InPlaceABN, torchvision's dilation) give
what those modules give. Parity with their code itself: tests/test_public_parity.py.
"""
from __future__ import annotations

import pytest
import torch
import torch.nn.functional as F
from torch import nn

from superfusion.cli.main import main
from superfusion.export.backbones import ResNet
from superfusion.export.model import build_model, count_parameters
from superfusion.export.public import AbsWeightBatchNorm, PackedAttention, pool_with_argmax, positional_encoding, unpool, up_to
from superfusion.export.public_import import (
    DEAD_PREFIXES,
    convert_state_dict,
    import_checkpoint,
    their_layout,
    their_random_state_dict,
)
from superfusion.export.train import model_from_checkpoint
from superfusion.runtime.config import preset
from superfusion.runtime.errors import ConfigError

#: learnable parameters of the authors' model (their README's construction), measured
THEIR_PARAMETERS = 75_975_506


@pytest.fixture(scope="module")
def full_state():
    return their_random_state_dict(seed=3)


def test_layout_is_their_978_entries(full_state):
    layout = their_layout()
    assert len(layout) == 978 and len(full_state) == 978
    dead = sum(t.numel() for n, t in full_state.items() if n.startswith(DEAD_PREFIXES) and n.endswith(("weight", "bias")))
    model = build_model(preset("public"))
    # every learnable tensor of theirs but the never-used up1_direction is in ours, nothing else
    assert count_parameters(model) == THEIR_PARAMETERS - dead == 74_647_378


def test_full_size_import_is_strict_and_exact(full_state):
    ours = convert_state_dict(full_state)
    model = build_model(preset("public"))
    model.load_state_dict(ours, strict=True)
    sd = model.state_dict()
    # a plain rename keeps the tensor; the PointNet's Conv1d kernel is squeezed
    assert torch.equal(sd["decoder.stem.0.weight"], full_state["bevencode.conv1.weight"])
    assert torch.equal(sd["camera.trunk.stages.2.22.body.2.1.running_var"],
                       full_state["lss.camencode.ddn.model.backbone.layer3.22.bn3.running_var"])
    assert torch.equal(sd["lidar.block2.1.0.weight"], full_state["pp.block2.layers.3.weight"])
    assert torch.equal(sd["lidar.pointnet.0.weight"], full_state["pp.pn.pointnet.0.weight"][..., 0])
    assert torch.equal(sd["prediction.attention.in_proj_weight"], full_state["lidar_pred.multihead_attn.in_proj_weight"])
    assert torch.equal(sd["decoder.direction.up2.1.bias"], full_state["bevencode.up2_direction.4.bias"])
    assert not any("direction.up1" in k for k in sd)


def test_a_wrong_file_is_refused_naming_every_problem(full_state):
    bad = dict(full_state)
    bad.pop("pp.up1.0.weight")
    bad.pop("lidar_pred.bn41.running_mean")
    bad["extra.head.weight"] = torch.zeros(3)
    bad["bevencode.up2.4.weight"] = torch.zeros(3, 128, 1, 1)  # 3 classes instead of 4
    bad["lss.nx"] = torch.tensor([300, 100, 1])  # another grid
    with pytest.raises(ConfigError) as e:
        convert_state_dict(bad)
    msg = str(e.value)
    for part in ("2 missing key(s)", "pp.up1.0.weight", "lidar_pred.bn41.running_mean",
                 "1 unexpected key(s): extra.head.weight",
                 "bevencode.up2.4.weight: expected (4, 128, 1, 1), got (3, 128, 1, 1)", "lss.nx"):
        assert part in msg, (part, msg)
    with pytest.raises(ConfigError, match="public architecture"):
        convert_state_dict(full_state, preset("paper"))


def test_import_checkpoint_command_writes_a_project_checkpoint(tmp_path, capsys):
    """Their training script's file format ({'epoch', 'state_dict', 'optimizer'}) in, an
    ordinary checkpoint out (``model_from_checkpoint`` and ``export`` read it)."""
    cfg = preset("tiny", "public")
    src = tmp_path / "model.pt"
    torch.save({"epoch": 23, "state_dict": their_random_state_dict(cfg, seed=1), "optimizer": {}}, src)
    out = tmp_path / "runs" / "imported" / "model.pt"
    summary = import_checkpoint(src, out, cfg)
    assert summary["imported"] == len(build_model(cfg).state_dict()) and summary["epoch"] == 23
    assert len(summary["dropped"]) == 16  # up1_direction's 12 entries + the 4 derived buffers
    model, got = model_from_checkpoint(out)
    assert got.architecture == got.preprocessing == "public" and got.extra["imported_from"] == "superfusion-public"
    ref = build_model(cfg)
    ref.load_state_dict(convert_state_dict(their_random_state_dict(cfg, seed=1), cfg))
    assert all(torch.equal(a, b) for a, b in zip(model.state_dict().values(), ref.state_dict().values()))
    # the command itself: the full-size layout is expected, so the tiny file is refused clearly
    rc = main(["import-checkpoint", str(src), "--from", "superfusion-public", "--out", str(tmp_path / "x.pt")])
    assert rc == 1 and "mis-shaped" in capsys.readouterr().err
    rc = main(["import-checkpoint", str(tmp_path / "absent.pt"), "--from", "superfusion-public", "--out", str(out)])
    assert rc == 1 and "no file at" in capsys.readouterr().err


def test_import_checkpoint_command_full_size(tmp_path, capsys, full_state):
    src = tmp_path / "model.pt"
    torch.save({"epoch": 5, "state_dict": full_state, "optimizer": {}}, src)
    out = tmp_path / "public.pt"
    assert main(["import-checkpoint", str(src), "--from", "superfusion-public", "--out", str(out)]) == 0
    text = capsys.readouterr().out
    assert "imported 962 tensors (74,647,378 parameters) of 978 entries" in text and "their epoch 5" in text
    model, cfg = model_from_checkpoint(out)
    assert cfg.preset == "public" and cfg.max_points == 81920


# ---- building blocks against the torch modules they stand for ------------------------
def test_pool_and_unpool_equal_max_pool_with_indices_and_max_unpool():
    torch.manual_seed(0)
    x = F.relu(torch.randn(2, 5, 12, 18))  # many all-zero windows: ties
    x[0, 0, :2, :2] = 1.5  # a tie of equal maxima
    y, first = pool_with_argmax(x)
    ref, idx = F.max_pool2d(x, 2, 2, return_indices=True)
    assert torch.equal(y, ref)
    z = torch.randn_like(y)
    assert torch.equal(unpool(z, first, (12, 18)), F.max_unpool2d(z, idx, 2, 2, output_size=(12, 18)))
    # an odd size: the row / column the pooling left out stays zero
    x = torch.randn(1, 3, 7, 9)
    y, first = pool_with_argmax(x)
    ref, idx = F.max_pool2d(x, 2, 2, return_indices=True)
    z = torch.randn_like(y)
    assert torch.equal(unpool(z, first, (7, 9)), F.max_unpool2d(z, idx, 2, 2, output_size=(7, 9)))


def test_packed_attention_equals_multihead_attention():
    torch.manual_seed(0)
    mha = nn.MultiheadAttention(32, 4, dropout=0.3, batch_first=True).eval()
    ours = PackedAttention(32, 4).eval()
    ours.load_state_dict(mha.state_dict())
    q, kv = torch.randn(2, 50, 32), torch.randn(2, 21, 32)
    ref, _ = mha(q, kv, kv)
    assert (ours(q, kv) - ref).abs().max() < 1e-6


def test_abs_weight_batch_norm_is_inplace_abn():
    torch.manual_seed(0)
    bn = AbsWeightBatchNorm(6).eval()
    with torch.no_grad():
        bn.weight.copy_(torch.randn(6))
        bn.running_mean.copy_(torch.randn(6))
    x = torch.randn(2, 6, 4, 5)
    want = F.leaky_relu(F.batch_norm(x, bn.running_mean, bn.running_var, bn.weight.abs() + bn.eps, bn.bias,
                                     False, 0.0, bn.eps), 0.01)
    assert torch.equal(bn(x), want)


def test_torchvision_dilation_first_block_keeps_the_previous_dilation():
    net = ResNet("resnet50", 3, 8, dilated=True, torchvision_dilation=True)
    dil = [[blk.body[1][0].dilation[0] for blk in stage] for stage in net.stages]
    assert dil == [[1] * 3, [1] * 4, [1] + [2] * 5, [2, 4, 4]]
    plain = ResNet("resnet50", 3, 8, dilated=True)
    assert [[blk.body[1][0].dilation[0] for blk in stage] for stage in plain.stages][2:] == [[2] * 6, [4] * 3]
    assert net.strides == [4, 8, 8, 8]


def test_positional_encoding_halves():
    pe = positional_encoding(8, 3, 5)
    # channel 0: sin(column), channel 1: cos(column), constant down the rows; 4 / 5: the row
    cols, rows = torch.arange(5.0), torch.arange(3.0)
    assert torch.allclose(pe[0], cols.sin().expand(3, 5)) and torch.allclose(pe[1], cols.cos().expand(3, 5))
    assert torch.allclose(pe[4], rows.sin()[:, None].expand(3, 5)) and torch.allclose(pe[5], rows.cos()[:, None].expand(3, 5))
    with pytest.raises(ValueError, match="multiple of 4"):
        positional_encoding(6, 2, 2)


def test_public_variant_trains_at_batch_one():
    """A fine-tuning step of the public network at batch 1 (the ASPP's pooled BatchNorm has
    one value per channel: it normalises with its running statistics)."""
    import numpy as np

    from superfusion.export.toy import toy_sample
    from superfusion.runtime.inputs import network_inputs

    cfg = preset("tiny", "public")
    s = toy_sample(cfg, 1)
    feeds = network_inputs([(s.image, s.K, s.cam_to_ego, s.points)], cfg)
    assert feeds["point_features"].shape[1] == cfg.point_columns == 16
    model = build_model(cfg).train()
    out = model(*[torch.from_numpy(np.ascontiguousarray(feeds[k])) for k in model.INPUTS])
    sum(v.float().square().mean() for v in out.values()).backward()
    assert model.camera.trunk.stem[0][0].weight.grad is not None


def test_exported_upsampling_keeps_constants_exact_on_onnxruntime(tmp_path):
    """The pillar backbone's upsampling exported as a + w (b - a): torch's values within a
    few ulps, and a constant region exactly constant in onnxruntime (its Resize moved
    constants by ulps, which broke the max-unpooling's exact ties elsewhere than torch)."""
    import numpy as np
    import onnxruntime as ort

    class Up(nn.Module):
        def forward(self, x):
            return up_to(x, (37, 150))

    x = torch.randn(1, 8, 10, 38)
    x[:, :, 2:8, 5:30] = 0.3712345  # a constant block, as the empty part of the BEV
    path = tmp_path / "up.onnx"
    torch.onnx.export(Up().eval(), (x,), str(path), input_names=["x"], dynamo=True, verbose=False)
    so = ort.SessionOptions()
    so.intra_op_num_threads = 2
    (got,) = ort.InferenceSession(str(path), so, providers=["CPUExecutionProvider"]).run(None, {"x": x.numpy()})
    ref = F.interpolate(x, size=(37, 150), mode="bilinear", align_corners=True).numpy()
    assert np.abs(got - ref).max() <= 4 * np.finfo(np.float32).eps * np.abs(ref).max()
    # output rows / columns whose both taps lie inside the constant block
    rows = [i for i in range(37) if 2 <= int(i * 9 / 36) and int(i * 9 / 36) + 1 < 8]
    cols = [j for j in range(150) if 5 <= int(j * 37 / 149) and int(j * 37 / 149) + 1 < 30]
    inner = got[:, :, rows][:, :, :, cols]
    assert inner.size > 1000 and np.all(inner == np.float32(0.3712345))
    assert torch.equal(up_to(x, (37, 150)), F.interpolate(x, size=(37, 150), mode="bilinear", align_corners=True))
