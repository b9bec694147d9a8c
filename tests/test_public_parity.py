"""Parity of the public architecture with the authors' own code.

CI tier: ``tests/fixtures/public_reference.npz``, written by ``scripts/public_reference.py
modules`` running THEIR modules (a checkout of github haomo-ai/SuperFusion, outside this
repository, with the stand-ins of torch-scatter and inplace_abn) on seeded random weights
(``export.public_weights``: both sides rebuild the same weights from the tensor names) at
the full channel widths and small spatial sizes (image 176 x 64, BEV 0.625 m: 144 x 48).
Here the same weights go through ``import-checkpoint``'s conversion into this project's
network, the same inputs through this project's runtime (``preprocessing="public"``), and
every output is compared at the fixture's sampled elements.

Tolerances (``TOL``): 1e-4 absolute where the operations are the same (the float32
accumulation order of convolutions differs between the two builds; the trunk's layer4, of
values up to ~1,200 with these weights, 1e-3); the camera BEV 1e-3, because their
cumulative-sum pooling sums in float32 (measured drift from a float64 sum: 4.5e-4 here) and
this project in float64; the end-to-end BEV heads: see ``test_end_to_end``.

Opt-in full-size tier (``pytest -m public``): see ``test_full_size_against_their_code``.
"""
from __future__ import annotations

import json
import os
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
import torch

from superfusion.export.model import build_model
from superfusion.export.public_import import _derived_expected, convert_state_dict
from superfusion.export.public_weights import seeded_state_dict
from superfusion.runtime.config import preset

FIXTURE = Path(__file__).parent / "fixtures" / "public_reference.npz"
ROOT = Path(__file__).resolve().parents[1]

#: the fixture's configuration (scripts/public_reference.py SMALL)
SMALL = dict(resolution=0.625, image_size=(176, 64), max_points=16384)
#: absolute tolerance per case (see the module docstring)
TOL = {"camera": 1e-4, "camera_bev": 1e-3, "pillars": 1e-4, "lidar_pred": 1e-4, "align": 1e-4, "decoder": 1e-4}


@pytest.fixture(scope="module")
def ref():
    with np.load(FIXTURE, allow_pickle=False) as z:
        return {k: z[k] for k in z.files}


@pytest.fixture(scope="module")
def small_cfg():
    return preset("public", **SMALL)


@pytest.fixture(scope="module")
def model(ref, small_cfg):
    layout = [(n, tuple(s), "int64" if "int64" in t else "float32") for n, s, t in json.loads(str(ref["layout"]))]
    theirs = {k: torch.from_numpy(v) for k, v in
              seeded_state_dict(layout, seed=0, skip=("lss.dx", "lss.bx", "lss.nx", "lss.frustum")).items()}
    theirs.update(_derived_expected(small_cfg))
    m = build_model(small_cfg)
    m.load_state_dict(convert_state_dict(theirs, small_cfg), strict=True)
    torch.set_num_threads(2)
    return m.eval()


def _input(ref, case: str, name: str) -> torch.Tensor:
    """A stored input, or one regenerated from its seed (checked against the stored sum)."""
    key = f"{case}/{name}"
    if key in ref:
        return torch.from_numpy(np.ascontiguousarray(ref[key]))
    shape = tuple(int(d) for d in ref[f"{key}/shape"])
    x = np.random.default_rng(int(ref[f"{key}/seed"])).standard_normal(shape, dtype=np.float32)
    assert float(x.astype(np.float64).sum()) == float(ref[f"{key}/sum"]), \
        f"{key}: numpy's generator no longer gives the fixture's input"
    return torch.from_numpy(x)


def _check(ref, case: str, name: str, got: torch.Tensor | np.ndarray, tol: float) -> float:
    got = got.detach().numpy() if isinstance(got, torch.Tensor) else np.asarray(got)
    base = f"{case}/{name}"
    assert tuple(got.shape) == tuple(int(d) for d in ref[f"{base}/shape"]), (base, got.shape)
    idx, want = ref[f"{base}/idx"], ref[f"{base}/values"]
    err = float(np.abs(got.reshape(-1)[idx] - want).max())
    assert err <= tol, f"{base}: max abs error {err:.3g} > {tol:.3g} (mean |x| {float(ref[f'{base}/absmean']):.3g})"
    assert abs(float(np.abs(got).astype(np.float64).mean()) - float(ref[f"{base}/absmean"])) <= 10 * tol
    return err


def _camera_geometry(ref, cfg):
    """(K of the network image, cam_to_ego 4x4, source size) from the fixture's calibration
    (their intrinsics of the 1600 x 900 image and their resize, as their dataset makes them)."""
    from superfusion.runtime.public import scaled_intrinsics

    K0 = ref["camera/intrins"][0, 0].astype(np.float64)
    T = np.eye(4)
    T[:3, :3], T[:3, 3] = ref["camera/rots"][0, 0], ref["camera/trans"][0, 0]
    src = (1600, 900)
    return scaled_intrinsics(K0, src, cfg.image_size), T, src


def _lidar_inputs(ref, cfg):
    from superfusion.runtime.pillars import pillarize

    pi = pillarize(ref["pillars/points"], cfg)
    return [torch.from_numpy(a) for a in (pi.features, pi.bounds, pi.cell_map)]


def _camera_inputs(ref, cfg):
    from superfusion.runtime.frustum import frustum_index

    K, T, src = _camera_geometry(ref, cfg)
    fr = frustum_index(K, T, cfg, src)
    return [torch.from_numpy(a) for a in (fr.depth_index, fr.feature_index, fr.bounds, fr.cell_map)]


@torch.no_grad()
def test_camera_branch(ref, model, small_cfg):
    """Their LiftSplatShoot (trunk, depth head, context, frustum, pooling) on the real
    frame's calibration and projected depth."""
    img = _input(ref, "camera", "img")[:, 0]
    depth = _input(ref, "camera", "projected_depth")[:, 0] if ref["camera/projected_depth"].ndim == 5 \
        else _input(ref, "camera", "projected_depth")
    bev, logits, _ = model.camera(img, depth, *_camera_inputs(ref, small_cfg))
    _check(ref, "camera", "depth", logits, TOL["camera"])
    _check(ref, "camera", "topdown", bev, TOL["camera_bev"])
    deep = model.camera.trunk(torch.cat([img, depth], dim=1))[-1]
    _check(ref, "camera", "image_features_out", deep, TOL["camera"] * 10)


@torch.no_grad()
def test_pillars(ref, model, small_cfg):
    """Their PointPillarEncoder on 12,000 real points capped / padded to 16,384 rows."""
    feats, bounds, cell_map = _lidar_inputs(ref, small_cfg)
    _check(ref, "pillars", "bev", model.lidar(feats, bounds, cell_map, 1), TOL["pillars"])


@torch.no_grad()
def test_lidar_prediction(ref, model):
    x, img = _input(ref, "lidar_pred", "x"), _input(ref, "lidar_pred", "img")
    _check(ref, "lidar_pred", "out", model.prediction(x, model.camera.tokens(img)), TOL["lidar_pred"])


@torch.no_grad()
def test_bev_alignment(ref, model):
    cam, lid = _input(ref, "align", "cam"), _input(ref, "align", "lidar")
    _check(ref, "align", "out", torch.cat([model.align(cam, lid), lid], dim=1), TOL["align"])


@torch.no_grad()
def test_decoder(ref, model):
    out = model.decoder(_input(ref, "decoder", "x"))
    for name, o in zip(("semantic", "embedding", "direction"), out):
        _check(ref, "decoder", name, o, TOL["decoder"])


@torch.no_grad()
def test_end_to_end(ref, model, small_cfg):
    """The whole network on the real frame's inputs through this project's runtime.

    The depth head matches like the modules. The BEV heads match closely but not within
    the modules' 1e-4: the LiDAR prediction's max-unpooling puts each value at its 2x2
    window's argmax, and where two entries of a window are within ~1e-5 of each other (638
    of 442,368 windows here, with random weights) the float32 rounding of this build's
    pillar backbone (6e-6 from theirs: another convolution order) picks the other entry --
    72 of the 6,912 bottleneck-decoded pixels here; given THEIR pillar BEV, the block is
    exact (measured: 0.0). The decoder spreads those moves, so the BEV heads are held to
    their error distribution (measured: median 1.3e-3, 99th percentile 0.021, max 0.056 on
    logits of mean |x| 1.5-2.2) and to the semantic argmax (measured 99.88 % agreement)."""
    img = _input(ref, "camera", "img")[:, 0]
    depth = _input(ref, "camera", "projected_depth")
    out = model(img, depth, *_lidar_inputs(ref, small_cfg), *_camera_inputs(ref, small_cfg))
    _check(ref, "e2e", "depth", out["depth"], TOL["camera"])
    for name in ("semantic", "embedding", "direction"):
        got = out[name].numpy().reshape(-1)[ref[f"e2e/{name}/idx"]]
        err = np.abs(got - ref[f"e2e/{name}/values"])
        assert np.median(err) <= 5e-3 and np.percentile(err, 99) <= 0.05 and err.max() <= 0.2, \
            (name, float(np.median(err)), float(np.percentile(err, 99)), float(err.max()))
    theirs = ref["e2e/semantic/values"].reshape(tuple(int(d) for d in ref["e2e/semantic/shape"]))
    agree = float((out["semantic"].numpy().argmax(1) == theirs.argmax(1)).mean())
    assert agree >= 0.995, f"semantic argmax agreement {agree:.4%}"
