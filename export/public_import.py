"""Import the authors' released checkpoint into this project's ``public`` network.

Their file (``runs/model.pt`` of github haomo-ai/SuperFusion) is a dict ``{'epoch',
'state_dict', 'optimizer'}`` saved from CUDA; its state dict holds 978 entries in their
module layout. ``convert_state_dict`` checks that layout strictly (every expected key, no
other key, every shape; one error lists every problem), renames each tensor to this
project's module names, squeezes the PointNet's Conv1d kernel into a Linear one, checks
their derived buffers (grid step / origin / size, the frustum) against the config, and drops
what their forward never uses (``bevencode.up1_direction``). The result loads strictly into
``build_model(preset("public"))``; ``import_checkpoint`` writes it as an ordinary project
checkpoint (the ``{"model", "config", ...}`` dict ``superfusion train`` writes), so ``export``,
``predict``, ``serve``, ``bench`` and the viewer take it unchanged.
"""
from __future__ import annotations

import re
from pathlib import Path

import torch
from torch import Tensor

from superfusion.runtime.config import ModelConfig, preset
from superfusion.runtime.errors import ConfigError

#: their keys that their forward never reads (the direction head reuses up1_embedded)
DEAD_PREFIXES = ("bevencode.up1_direction.",)
#: their derived buffers: checked against the config, not imported
DERIVED = ("lss.dx", "lss.bx", "lss.nx", "lss.frustum")

_BACKBONE = "lss.camencode.ddn.model.backbone."
_HEAD = "lss.camencode.ddn.model.classifier."
_BN = r"(weight|bias|running_mean|running_var|num_batches_tracked)"


def _block(rest: str, prefix: str) -> str | None:
    """A torchvision ResNet block's tensor (conv1 / bn1 / ... / downsample.k) -> ours."""
    m = re.fullmatch(r"(\d+)\.(conv|bn)(\d)\.(.+)", rest)
    if m:
        i, kind, j, leaf = m.groups()
        return f"{prefix}{i}.body.{int(j) - 1}.{0 if kind == 'conv' else 1}.{leaf}"
    m = re.fullmatch(r"(\d+)\.downsample\.([01])\.(.+)", rest)
    if m:
        i, k, leaf = m.groups()
        return f"{prefix}{i}.skip.{k}.{leaf}"
    return None


def _seq3(rest: str, prefix: str) -> str | None:
    """Their ``Sequential(conv, bn, relu, conv, bn, relu, ...)`` index 3k / 3k+1 -> ours k.0 / k.1."""
    m = re.fullmatch(r"(\d+)\.(.+)", rest)
    if not m:
        return None
    i, leaf = int(m.group(1)), m.group(2)
    if i % 3 == 2:
        return None
    return f"{prefix}{i // 3}.{i % 3}.{leaf}"


def our_name(key: str) -> str | None:
    """This project's name for one of their state-dict keys (None: not imported)."""
    if key.startswith(DEAD_PREFIXES) or key in DERIVED:
        return None
    if key.startswith(_BACKBONE):
        rest = key[len(_BACKBONE):]
        if re.fullmatch(r"conv1\.weight", rest):
            return "camera.trunk.stem.0.0.weight"
        if re.fullmatch(rf"bn1\.{_BN}", rest):
            return "camera.trunk.stem.0.1." + rest.split(".", 1)[1]
        m = re.fullmatch(r"layer([1-4])\.(.+)", rest)
        return _block(m.group(2), f"camera.trunk.stages.{int(m.group(1)) - 1}.") if m else None
    if key.startswith(_HEAD):
        rest = key[len(_HEAD):]
        for pat, out in ((r"0\.convs\.([0-3])\.([01])\.(.+)", "camera.depth_deep.branches.{0}.{1}.{2}"),
                         (r"0\.convs\.4\.([12])\.(.+)", "camera.depth_deep.pool.{0}.{1}"),
                         (r"0\.project\.([01])\.(.+)", "camera.depth_deep.project.{0}.{1}"),
                         (r"1\.(.+)", "camera.depth_out.0.0.{0}"), (r"2\.(.+)", "camera.depth_out.0.1.{0}"),
                         (r"4\.(.+)", "camera.depth_out.1.{0}")):
            m = re.fullmatch(pat, rest)
            if m:
                return out.format(*m.groups())
        return None
    fixed = {"lss.camencode.channel_reduce.conv.": "camera.context.0.", "lss.camencode.channel_reduce.bn.": "camera.context.1.",
             "lidar_pred.conv_reduce.": "camera.tokens.", "pp.pn.pointnet.0.": "lidar.pointnet.0.",
             "pp.pn.pointnet.1.": "lidar.pointnet.1.", "pp.up1.0.": "lidar.up1.0.", "pp.up1.1.": "lidar.up1.1.",
             "pp.up2.1.": "lidar.up2.0.", "pp.up2.2.": "lidar.up2.1.", "pp.up3.1.": "lidar.up3.0.",
             "pp.up3.2.": "lidar.up3.1.", "pp.conv_out.6.": "lidar.out.2.",
             "lidar_pred.multihead_attn.": "prediction.attention.",
             "lidar_pred.conv_cross.0.": "prediction.post.0.", "lidar_pred.conv_cross.1.": "prediction.post.1.",
             "lidar_pred.conv.0.": "prediction.fuse.0.", "lidar_pred.conv.1.": "prediction.fuse.1.",
             "lidar_pred.conv11d.": "prediction.out.",
             "fuser_AlignFA.delta_gen1.0.": "align.hidden.0.", "fuser_AlignFA.delta_gen1.1.": "align.hidden.1.",
             "fuser_AlignFA.delta_gen1.2.": "align.flow.",
             "bevencode.conv1.": "decoder.stem.0.", "bevencode.bn1.": "decoder.stem.1."}
    for theirs, ours in fixed.items():
        if key.startswith(theirs):
            return ours + key[len(theirs):]
    m = re.fullmatch(r"pp\.block([123])\.layers\.(.+)", key)
    if m:
        return _seq3(m.group(2), f"lidar.block{m.group(1)}.")
    m = re.fullmatch(r"pp\.conv_out\.([0-5])\.(.+)", key)
    if m:
        return _seq3(f"{m.group(1)}.{m.group(2)}", "lidar.out.")
    m = re.fullmatch(r"lidar_pred\.(conv|bn)(11|21|41|41d|21d)\.(.+)", key)
    if m:
        kind, which, leaf = m.groups()
        mod = {"11": "enc1", "21": "enc2", "41": "enc3", "41d": "dec1", "21d": "dec2"}[which]
        return f"prediction.{mod}.{0 if kind == 'conv' else 1}.{leaf}"
    m = re.fullmatch(r"bevencode\.layer([123])\.(.+)", key)
    if m:
        return _block(m.group(2), f"decoder.layer{m.group(1)}.")
    m = re.fullmatch(r"bevencode\.(up1|up2)(_embedded|_direction|)\.(.+)", key)
    if m:
        up, head, rest = m.groups()
        head_name = {"": "semantic", "_embedded": "embedding", "_direction": "direction"}[head]
        if up == "up1":
            m2 = re.fullmatch(r"conv\.([0-5])\.(.+)", rest)
            return _seq3(f"{m2.group(1)}.{m2.group(2)}", f"decoder.{head_name}.up1.") if m2 else None
        m2 = re.fullmatch(r"([1-4])\.(.+)", rest)
        if not m2:
            return None
        i, leaf = int(m2.group(1)), m2.group(2)
        return {1: f"decoder.{head_name}.up2.0.0.{leaf}", 2: f"decoder.{head_name}.up2.0.1.{leaf}",
                4: f"decoder.{head_name}.up2.1.{leaf}"}.get(i)
    return None


def _transform(key: str, t: Tensor) -> Tensor:
    if key == "pp.pn.pointnet.0.weight":
        return t.squeeze(-1)  # Conv1d (64, 15, 1) -> Linear (64, 15)
    return t


def _derived_expected(cfg: ModelConfig) -> dict[str, Tensor]:
    """Their grid buffers and frustum for ``cfg`` (as their LiftSplatShoot builds them)."""
    r = cfg.resolution
    lo = [cfg.x_range[0], cfg.y_range[0], cfg.z_range[0]]
    step = [r, r, cfg.z_range[1] - cfg.z_range[0]]
    hi = [cfg.x_range[1], cfg.y_range[1], cfg.z_range[1]]
    w, h = cfg.image_size
    hf, wf = cfg.feature_size
    ds = torch.arange(cfg.depth_min, cfg.depth_max, cfg.depth_step, dtype=torch.float).view(-1, 1, 1).expand(-1, hf, wf)
    D = ds.shape[0]
    xs = torch.linspace(0, w - 1, wf, dtype=torch.float).view(1, 1, wf).expand(D, hf, wf)
    ys = torch.linspace(0, h - 1, hf, dtype=torch.float).view(1, hf, 1).expand(D, hf, wf)
    return {"lss.dx": torch.tensor(step), "lss.bx": torch.tensor([a + s / 2 for a, s in zip(lo, step)]),
            "lss.nx": torch.tensor([round((b - a) / s) for a, b, s in zip(lo, hi, step)]),
            "lss.frustum": torch.stack((xs, ys, ds), -1)}


def their_layout() -> list[tuple[str, tuple[int, ...], str]]:
    """The 978 (name, shape, dtype) entries of the authors' full-size state dict, as measured
    from the model their README builds (export/public_layout.tsv)."""
    from .public_weights import read_layout

    return read_layout(str(Path(__file__).with_name("public_layout.tsv")))


def convert_state_dict(theirs: dict[str, Tensor], cfg: ModelConfig | None = None) -> dict[str, Tensor]:
    """Their state dict -> a state dict for ``build_model(cfg)`` (default ``preset("public")``).

    Raises ``ConfigError`` listing every missing, unexpected and mis-shaped key (at most 20 of
    each, with the counts) when ``theirs`` is not their layout for this config."""
    from .model import build_model

    cfg = cfg or preset("public")
    if cfg.architecture != "public":
        raise ConfigError(f"architecture: the authors' checkpoint imports into the public architecture, "
                          f"got {cfg.architecture!r}")
    target = build_model(cfg).state_dict()
    theirs = {k[len("module."):] if k.startswith("module.") else k: v for k, v in theirs.items()}
    expected_names = [n for n, _, _ in their_layout()]
    missing = [k for k in expected_names if k not in theirs]
    unexpected = sorted(set(theirs) - set(expected_names))
    shapes: list[str] = []
    out: dict[str, Tensor] = {}
    derived = _derived_expected(cfg)
    for key in expected_names:
        t = theirs.get(key)
        if t is None:
            continue
        if not isinstance(t, Tensor):
            shapes.append(f"{key}: expected a tensor, got {type(t).__name__}")
            continue
        if key in derived:
            want = derived[key]
            if tuple(t.shape) != tuple(want.shape):
                shapes.append(f"{key}: expected {tuple(want.shape)} (from the config), got {tuple(t.shape)}")
            elif not torch.allclose(t.to("cpu", torch.float64), want.to(torch.float64), rtol=0, atol=1e-4):
                shapes.append(f"{key}: its values differ from the config's grid / frustum (another grid or image size?)")
            continue
        name = our_name(key)
        if name is None:  # never used by their forward
            continue
        if name not in target:
            raise AssertionError(f"public_import: {key} maps to {name}, which the public network lacks")
        v = _transform(key, t.detach().to("cpu"))
        if tuple(v.shape) != tuple(target[name].shape):
            want = tuple(target[name].shape)
            if key == "pp.pn.pointnet.0.weight":
                want = (*want, 1)
            shapes.append(f"{key}: expected {want}, got {tuple(t.shape)}")
            continue
        out[name] = v.to(target[name].dtype)
    if missing or unexpected or shapes:
        parts = []
        for what, items in (("missing", missing), ("unexpected", unexpected), ("mis-shaped", shapes)):
            if items:
                more = f" (and {len(items) - 20} more)" if len(items) > 20 else ""
                parts.append(f"{len(items)} {what} key(s): " + ", ".join(items[:20]) + more)
        raise ConfigError(f"checkpoint: expected the authors' SuperFusion state dict ({len(expected_names)} "
                          "entries); " + "; ".join(parts))
    left = sorted(set(target) - set(out))
    if left:  # the mapping must cover the whole network: a bug here, not in the user's file
        raise AssertionError(f"public_import: no tensor of theirs fills {left[:10]}")
    return out


def load_their_checkpoint(path: str | Path) -> dict[str, Tensor]:
    """Their ``model.pt`` (a dict with 'state_dict', or a bare state dict), on the CPU,
    without their code (weights_only: no pickled classes are run)."""
    p = Path(path)
    if not p.is_file():
        raise ConfigError(f"checkpoint: expected the authors' model.pt, no file at {p}")
    try:
        obj = torch.load(p, map_location="cpu", weights_only=True)
    except Exception as e:  # noqa: BLE001 - a clear message for any unreadable file
        raise ConfigError(f"checkpoint: {p} is not a torch checkpoint torch.load can read safely ({e})") from None
    if isinstance(obj, dict) and isinstance(obj.get("state_dict"), dict):
        obj = obj["state_dict"]
    if not isinstance(obj, dict):
        raise ConfigError(f"checkpoint: expected a dict with a 'state_dict' entry in {p}, got {type(obj).__name__}")
    return obj


def import_checkpoint(src: str | Path, out: str | Path, cfg: ModelConfig | None = None) -> dict:
    """Convert their ``model.pt`` at ``src`` into a project checkpoint at ``out`` (written
    atomically); returns a summary (tensors imported, dropped, parameters, epoch)."""
    from .metadata import package_version
    from .model import build_model, count_parameters
    from .train import save_atomic

    cfg = cfg or preset("public")
    raw = load_their_checkpoint(src)
    state = convert_state_dict(raw, cfg)
    model = build_model(cfg)
    model.load_state_dict(state, strict=True)
    epoch = None
    try:
        full = torch.load(Path(src), map_location="cpu", weights_only=True)
        epoch = full.get("epoch") if isinstance(full, dict) else None
    except Exception:  # noqa: BLE001 - the epoch is provenance only
        pass
    dropped = sorted(k for k in raw if our_name(k) is None)
    provenance = {"imported_from": "superfusion-public", "source_file": str(Path(src).resolve()),
                  "source_epoch": epoch if isinstance(epoch, (int, float)) else None,
                  "note": "the authors' released SuperFusion checkpoint (github haomo-ai/SuperFusion), "
                          "trained on nuScenes by them; imported by superfusion " + package_version()}
    cfg = ModelConfig.from_dict({**cfg.to_dict(), "extra": {**cfg.extra, **provenance}})
    ck = {"model": model.state_dict(), "config": cfg.to_json(), "epoch": 0, "step": 0,
          "training_data": provenance}
    out = Path(out)
    out.parent.mkdir(parents=True, exist_ok=True)
    save_atomic(ck, out)
    return {"imported": len(state), "dropped": dropped, "parameters": count_parameters(model),
            "source_entries": len(raw), "epoch": provenance["source_epoch"], "out": str(out)}


def their_random_state_dict(cfg: ModelConfig | None = None, seed: int = 0) -> dict[str, Tensor]:
    """A state dict in the authors' layout (their 978 names) with seeded random weights
    (``export.public_weights``), shaped for ``cfg`` (default the full-size ``public`` preset;
    a smaller public config gives the same names at its own widths): what their training
    script would write for such a network, for tests and the parity scripts."""
    from .model import build_model
    from .public_weights import seeded_tensor

    cfg = cfg or preset("public")
    target = build_model(cfg).state_dict()
    derived = _derived_expected(cfg)
    out: dict[str, Tensor] = {}
    for key, _, dtype in their_layout():
        if key in derived:
            out[key] = derived[key].clone()
            continue
        name = our_name(key) or our_name(key.replace("up1_direction", "up1_embedded"))
        assert name is not None, key
        shape = tuple(target[name].shape)
        if key == "pp.pn.pointnet.0.weight":
            shape = (*shape, 1)
        out[key] = torch.from_numpy(seeded_tensor(key, shape, seed, dtype))
    return out
