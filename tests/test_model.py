"""The network: presets and switches build and run forward + backward with the expected
shapes, gradients reach every enabled module, batching is per-sample, a tiny model
overfits a few toy scenes, and supervising the depth head raises its accuracy."""
import dataclasses

import numpy as np
import pytest
import torch

from superfusion.export.inputs import network_inputs, to_tensors
from superfusion.export.losses import SuperFusionLoss, network_targets
from superfusion.export.model import SuperFusion, build_model, count_parameters
from superfusion.export.toy import toy_sample
from superfusion.runtime.config import VARIANTS, ModelConfig, preset
from superfusion.runtime.errors import ConfigError

# one thread: on a shared, oversubscribed CPU two threads were 10x slower (barrier stalls)
torch.set_num_threads(1)


def _batch(cfg, seeds, **kw):
    ss = [toy_sample(cfg, s, **kw) for s in seeds]
    x = to_tensors(network_inputs([(s.image, s.K, s.cam_to_ego, s.points) for s in ss], cfg))
    y = network_targets([s.gt for s in ss], [s.depth_target for s in ss])
    return x, y


def _check_shapes(cfg, out, B):
    H, W = cfg.bev_shape
    assert out["semantic"].shape == (B, 4, H, W)
    assert out["embedding"].shape == (B, 16, H, W)
    assert out["direction"].shape == (B, 37, H, W)
    if cfg.use_camera and cfg.camera_view == "lss":
        assert out["depth"].shape == (B, 89, *cfg.feature_size)
    else:
        assert "depth" not in out


# ---- configuration -------------------------------------------------------------------
@pytest.mark.parametrize("name", ["paper", "small", "long", "tiny"])
def test_presets_round_trip_through_json(name):
    for variant in VARIANTS:
        cfg = preset(name, variant)
        again = ModelConfig.from_json(cfg.to_json())
        assert again == cfg and again.bev_shape == cfg.bev_shape
    assert preset(name).n_depth_bins == 88 and preset(name).depth_classes == 89


def test_paper_preset_sizes():
    cfg = preset("paper")
    assert cfg.bev_shape == (200, 600) and cfg.image_size == (704, 256) and cfg.feature_size == (64, 176)


def test_fusion_baselines_are_the_papers_comparisons():
    h = preset("tiny", "hdmapnet_fusion")
    assert h.camera_view == "mlp" and h.fuser == "concat" and h.use_lidar and not h.depth_supervision
    b = preset("tiny", "bevfusion")
    assert b.camera_view == "lss" and b.fuser == "conv" and not b.depth_supervision and not b.bev_alignment
    s = preset("tiny")
    assert s.camera_view == "lss" and s.fuser == "concat"
    m = build_model(h)
    assert m.camera.view is not None and not hasattr(m.camera, "depth_out")
    with pytest.raises(ConfigError, match="camera_view"):
        preset("tiny", camera_view="mlp")  # superfusion's depth supervision needs LSS
    with pytest.raises(ConfigError, match="fuser"):
        preset("tiny", fuser="attention")


def test_long_preset_sees_the_far_road_in_rows_and_tokens():
    from superfusion.runtime.preprocess import network_image

    cfg = preset("long")
    small = preset("small")
    # CAM_FRONT (1600x900, fy 1266, horizon at row 491.5, 1.5 m up): rows of the 30-90 m road
    img = np.zeros((900, 1600, 3), np.uint8)
    K = np.array([[1266.4, 0, 816.3], [0, 1266.4, 491.5], [0, 0, 1.0]])
    rows = {}
    far = preset("long", image_crop=(0.5, 0.75))  # the factor study's far band (docs/training.md)
    for name, c in (("long", cfg), ("small", small), ("far", far)):
        out, Kn = network_image(img, K, c.image_size, c.image_crop)
        assert out.shape == (c.image_size[1], c.image_size[0], 3)
        v = lambda d: Kn[1, 1] * 1.5 / d + Kn[1, 2]  # noqa: E731 - image row of flat ground d m ahead
        rows[name] = v(30.0) - v(90.0)
    assert rows["long"] >= 12 and rows["long"] / cfg.feature_stride >= 3
    assert rows["small"] < 7
    # the band from 2 degrees above the horizon down to the ground about 10 m ahead: 1.7x the far
    # rows of the long crop at the same input size (so the same cost), losing the nearer ground
    assert 1.65 < rows["far"] / rows["long"] < 1.8 and far.image_size == cfg.image_size
    _, Kf = network_image(img, K, far.image_size, far.image_crop)
    assert 9.5 < Kf[1, 1] * 1.5 / (far.image_size[1] - Kf[1, 2]) < 11.5  # the ground in the bottom row
    assert cfg.token_size == (14, 22) and small.token_size == (4, 11)
    # the crop keeps the ray geometry: a pixel's ray is the same before and after
    _, Kn = network_image(img, K, cfg.image_size, cfg.image_crop)
    u, v = 500.0, 600.0
    ray = np.linalg.solve(K, [u, v, 1.0])
    p = Kn @ ray
    r0 = round(0.445 * 900)
    assert np.allclose(p[:2] / p[2], [(u + 0.5) * 352 / 1600 - 0.5, (v - r0 + 0.5) * 224 / (round(0.875 * 900) - r0) - 0.5])
    with pytest.raises(ConfigError, match="image_crop"):
        preset("long", image_crop=(0.5, 0.4))
    with pytest.raises(ConfigError, match="token_stride"):
        preset("long", token_stride=12)


def test_config_errors_name_the_field():
    with pytest.raises(ConfigError, match="variant"):
        preset("tiny", "fusion_magic")
    with pytest.raises(ConfigError, match="preset"):
        preset("huge")
    with pytest.raises(ConfigError, match="unknown field"):
        ModelConfig.from_dict({**preset("tiny").to_dict(), "colour": "red"})
    with pytest.raises(ConfigError, match="bev_alignment"):
        preset("tiny", "camera_only", bev_alignment=True)
    with pytest.raises(ConfigError, match="image_size"):
        preset("tiny", image_size=[100, 64])


def test_variants_set_the_paper_switches():
    c = preset("tiny", "concat")
    assert c.use_camera and c.use_lidar and not (c.depth_prior or c.depth_supervision or c.lidar_prediction or c.bev_alignment)
    assert not preset("tiny", "camera_only").use_lidar and not preset("tiny", "lidar_only").use_camera
    n = preset("tiny", "no_cross_attention")
    assert n.lidar_prediction and not n.cross_attention


# ---- build, forward, backward ----------------------------------------------------------
def _modules_that_must_learn(model: SuperFusion):
    mods = {"decoder.semantic": model.decoder.semantic, "decoder.embedding": model.decoder.embedding,
            "decoder.direction": model.decoder.direction, "decoder.trunk": model.decoder.layer1}
    if model.camera is not None:
        mods.update({"camera.trunk": model.camera.trunk, "camera.context": model.camera.context})
        if model.camera.view is not None:
            mods["camera.mlp_view"] = model.camera.view
        else:
            mods["camera.depth"] = model.camera.depth_out
        if model.camera.tokens is not None:
            mods["camera.tokens"] = model.camera.tokens
        if model.camera.depth_encoder is not None:
            mods["camera.depth_encoder"] = model.camera.depth_encoder
            mods["camera.rgb_encoder"] = model.camera.rgb_encoder
    if model.lidar is not None:
        mods.update({"lidar.pointnet": model.lidar.pointnet, "lidar.backbone": model.lidar.block3})
    if model.prediction is not None:
        mods["prediction.encoder"] = model.prediction.enc1
        if model.prediction.use_attention:
            mods["prediction.attention"] = model.prediction.attention
    if model.align is not None:
        mods["align.flow"] = model.align.flow
    if model.fuser is not None:
        mods["fuser"] = model.fuser
    return mods


@pytest.mark.parametrize("variant", VARIANTS)
def test_tiny_variants_forward_backward_and_gradients(variant):
    cfg = preset("tiny", variant)
    model = build_model(cfg)
    x, y = _batch(cfg, [0, 1], n_points=4000)
    out = model(**x)
    _check_shapes(cfg, out, 2)
    loss, terms = SuperFusionLoss(depth_supervision=cfg.depth_supervision)(out, y)
    assert ("depth" in terms) == cfg.depth_supervision
    loss.backward()
    for name, mod in _modules_that_must_learn(model).items():
        grads = [p.grad for p in mod.parameters()]
        assert all(g is not None for g in grads), f"{variant}: {name} has parameters outside the graph"
        assert any(float(g.abs().sum()) > 0 for g in grads), f"{variant}: no gradient reaches {name}"
    # the disabled parts really are absent
    assert (model.camera is None) == (not cfg.use_camera) and (model.lidar is None) == (not cfg.use_lidar)
    assert (model.align is None) == (not cfg.bev_alignment)
    stem_in = (2 * cfg.depth_encoder_channels if cfg.depth_prior and cfg.depth_prior_input == "encoder"
               else 4 if cfg.depth_prior else 3)
    assert (model.camera is None or model.camera.trunk.stem[0][0].in_channels == stem_in)


def test_module_alternatives_swap_one_module_of_superfusion():
    """The paper's Table V rows: each is the full model with one module replaced."""
    full = preset("tiny")
    for variant, changed in [("align_conv", {"bev_alignment": False, "fuser": "conv"}),
                             ("align_dynamic", {"bev_alignment": False, "fuser": "dynamic"}),
                             ("depth_channel_bin", {"depth_prior_values": "bin"}),
                             ("depth_encoder", {"depth_prior_input": "encoder"}),
                             ("depth_encoder_bin", {"depth_prior_input": "encoder", "depth_prior_values": "bin"})]:
        cfg = preset("tiny", variant)
        diff = {k: v for k, v in cfg.to_dict().items() if k != "variant" and v != full.to_dict()[k]}
        assert diff == changed, variant
    with pytest.raises(ConfigError, match="depth_prior_values"):
        preset("tiny", depth_prior_values="log")
    with pytest.raises(ConfigError, match="fuser"):
        preset("tiny", fuser="attention")


def test_binned_depth_prior_is_the_bin_centre_and_keeps_no_return_at_zero():
    cfg = preset("tiny", "depth_channel_bin")
    cam = build_model(cfg).camera
    seen = {}
    cam.trunk.register_forward_pre_hook(lambda m, a: seen.setdefault("x", a[0]))
    d = torch.tensor([0.0, 1.0, 2.0, 2.99, 17.4, 89.9, 200.0]).reshape(1, 1, 1, 7).expand(1, 1, 8, 7)
    H, W = cfg.image_size[1], cfg.image_size[0]
    sparse = torch.zeros(1, 1, H, W)
    sparse[..., :8, :7] = d
    with torch.no_grad():
        try:
            cam(torch.zeros(1, 3, H, W), sparse, *[torch.zeros(1, dtype=torch.int64)] * 2,
                torch.zeros(2, dtype=torch.int64), torch.zeros(1, dtype=torch.int64))
        except Exception:  # noqa: BLE001 - only the trunk's input is checked here
            pass
    got = seen["x"][0, 3, 0, :7] * cfg.depth_prior_scale
    want = torch.tensor([0.0, 2.5, 2.5, 2.5, 17.5, 89.5, 89.5])
    assert torch.allclose(got, want, atol=1e-4)


def test_sizes_follow_the_config_not_one_input_size():
    cfg = preset("tiny", image_size=[160, 96], resolution=1.5, feature_stride=16)
    model = build_model(cfg)
    x, y = _batch(cfg, [0], n_points=2000)
    out = model(**x)
    assert cfg.bev_shape == (20, 60) and cfg.feature_size == (6, 10)
    _check_shapes(cfg, out, 1)
    SuperFusionLoss()(out, y)[0].backward()


@pytest.mark.parametrize("n_points", [0, 1])
def test_training_step_with_no_or_one_lidar_point(n_points):
    cfg = preset("tiny")
    model = build_model(cfg)
    s = toy_sample(cfg, 0)
    pts = np.array([[20.0, 0.3, 0.0, 0.5, 0.0]] * n_points, np.float32).reshape(-1, 5)
    x = to_tensors(network_inputs([(s.image, s.K, s.cam_to_ego, pts)], cfg))
    assert x["point_features"].shape[0] == n_points
    loss, _ = SuperFusionLoss()(model(**x), network_targets([s.gt], [s.depth_target]))
    loss.backward()
    assert torch.isfinite(loss)


def test_alignment_starts_as_identity_and_then_learns():
    cfg = preset("tiny")
    model = build_model(cfg)
    cam = torch.randn(1, cfg.context_channels, *cfg.bev_shape)
    lid = torch.randn(1, cfg.lidar_out_channels, *cfg.bev_shape)
    assert torch.allclose(model.align(cam, lid), cam, atol=1e-4)  # float32 grid round trip
    x, y = _batch(cfg, [0, 1], n_points=4000)
    opt = torch.optim.SGD(model.parameters(), lr=0.1)
    for _ in range(2):
        opt.zero_grad()
        SuperFusionLoss()(model(**x), y)[0].backward()
        opt.step()
    assert float(model.align.flow.weight.abs().sum()) > 0
    assert any(float(p.grad.abs().sum()) > 0 for p in model.align.hidden.parameters())


def test_batch_equals_per_sample_in_eval_mode():
    cfg = preset("tiny")
    model = build_model(cfg).eval()
    x2, _ = _batch(cfg, [3, 4], n_points=3000)
    with torch.no_grad():
        both = model(**x2)
        for b, seed in enumerate([3, 4]):
            x1, _ = _batch(cfg, [seed], n_points=3000)
            one = model(**x1)
            for k in one:
                assert torch.allclose(both[k][b:b + 1], one[k], atol=1e-4), k


def test_small_preset_forward_backward():
    cfg = preset("small")
    model = build_model(cfg)
    assert 1e6 < count_parameters(model) < 20e6
    x, y = _batch(cfg, [0], n_points=10000)
    out = model(**x)
    _check_shapes(cfg, out, 1)
    SuperFusionLoss()(out, y)[0].backward()
    assert model.camera.trunk.stem[0][0].weight.grad.abs().sum() > 0


@pytest.mark.slow
def test_paper_preset_forward_backward_with_the_published_shapes():
    """ResNet-101 dilated at 704x256, 600x200 BEV, batch 1: the published shapes (a forward
    without gradients); then one training step's forward and backward at the paper's
    widths on half the image and BEV sizes: gradients reach every module (a backward at
    full size only took minutes more on one core, with the same graph)."""
    torch.manual_seed(0)
    cfg = preset("paper")
    model = build_model(cfg).eval()
    assert model.camera.trunk.channels[-1] == 2048 and model.camera.trunk.strides == [4, 8, 8, 8]
    with torch.no_grad():
        _check_shapes(cfg, model(**_batch(cfg, [0], n_points=20000)[0]), 1)
    cfg = dataclasses.replace(cfg, image_size=(352, 128), resolution=0.3)
    model = build_model(cfg).train()
    x, y = _batch(cfg, [0], n_points=20000)
    out = model(**x)
    _check_shapes(cfg, out, 1)
    loss, terms = SuperFusionLoss()(out, y)
    assert set(terms) >= {"seg", "instance", "direction", "depth"}
    loss.backward()
    for name, mod in _modules_that_must_learn(model).items():
        grads = [p.grad for p in mod.parameters()]
        assert all(g is not None for g in grads), f"paper: {name} has parameters outside the graph"
        assert any(float(g.abs().sum()) > 0 for g in grads), f"paper: no gradient reaches {name}"


# ---- learning -------------------------------------------------------------------------
def _iou(pred, gt, classes=(1, 2, 3)):
    out = {}
    for c in classes:
        u = ((pred == c) | (gt == c)).sum()
        if u:
            out[c] = float(((pred == c) & (gt == c)).sum()) / float(u)
    return out


def _settle_and_eval(model, x):
    """Refresh BN running statistics on the batch (no grad), then predict in eval mode."""
    model.train()
    with torch.no_grad():
        for _ in range(5):
            model(**x)
    model.eval()
    with torch.no_grad():
        return model(**x)


def test_tiny_model_overfits_a_handful_of_toy_scenes():
    torch.manual_seed(0)
    cfg = preset("tiny")
    model = build_model(cfg)
    # 3 m lines (3 px on the 1 m tiny grid) so that thin-line aliasing does not dominate
    x, y = _batch(cfg, [0, 1, 2, 3], n_points=8000, line_width_m=3.0)
    loss_fn = SuperFusionLoss()
    opt = torch.optim.Adam(model.parameters(), lr=5e-3)
    first = None
    for step in range(125):
        model.train()
        loss, _ = loss_fn(model(**x), y)
        opt.zero_grad()
        loss.backward()
        opt.step()
        first = first if first is not None else float(loss)
    out = _settle_and_eval(model, x)
    iou = _iou(out["semantic"].argmax(1), y["semantic"])
    print("overfit IoU:", iou, "loss", first, "->", float(loss))
    assert float(loss) < 0.2 * first
    assert iou[1] > 0.75 and iou[3] > 0.75 and iou[2] > 0.5, iou  # divider, boundary, ped_crossing


def _depth_accuracy(out, target):
    valid = target < 88
    pred = out["depth"].argmax(1)
    return float((pred[valid] == target[valid]).float().mean())


def test_depth_head_accuracy_rises_when_supervised():
    accs = {}
    for variant in ("superfusion", "no_depth_supervision"):
        torch.manual_seed(0)
        cfg = preset("tiny", variant)
        model = build_model(cfg)
        x, y = _batch(cfg, [5, 6], n_points=4000)
        before = _depth_accuracy(_settle_and_eval(model, x), y["depth"])
        loss_fn = SuperFusionLoss(depth_supervision=cfg.depth_supervision)
        opt = torch.optim.Adam(model.parameters(), lr=5e-3)
        for _ in range(30):
            model.train()
            loss, _ = loss_fn(model(**x), y)
            opt.zero_grad()
            loss.backward()
            opt.step()
        accs[variant] = (before, _depth_accuracy(_settle_and_eval(model, x), y["depth"]))
    sup, unsup = accs["superfusion"], accs["no_depth_supervision"]
    assert sup[1] > sup[0] + 0.25, accs
    print("depth accuracy (before, after):", accs)
    assert sup[1] > unsup[1] + 0.2, accs
