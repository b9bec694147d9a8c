"""Parity of the public architecture with the authors' own code.

CI tier: ``tests/fixtures/public_reference.npz``, written by ``scripts/public_reference.py
modules`` running THEIR modules (a checkout of github haomo-ai/SuperFusion, outside this
repository, with the stand-ins of torch-scatter and inplace_abn) on seeded random weights
(``export.public_weights``: both sides rebuild the same weights from the tensor names) at
the full channel widths and small spatial sizes (image 176 x 64, BEV 0.625 m: 144 x 48).
Here the same weights go through ``import-checkpoint``'s conversion into this project's
network, the same inputs through this project's runtime (``preprocessing="public"``), and
every output is compared at the fixture's sampled elements.

This project's side runs in float64, the fixture's float32 values are compared with
the float64 forward of the same weights. The tolerances (``TOL``) are then the fixture's own
float32 rounding, which does not depend on the CPU that runs the test. A float32 forward
here would agree with the fixture to 1e-4 only on a CPU whose convolution kernels round as
the fixture's CPU did. That is what this file's earlier float32 comparison measured on the
AVX2 EPYC that made the fixture: 0 on the pillar BEV and the prediction block, 7.4e-5 at most
on the heads. On an AVX-512 EPYC (Zen 4), oneDNN's other kernels put the camera depth
1.2e-3 and the heads 2e-2 from the fixture, and the float64 forward is as far.

Measured against the float64 forward, the fixture's rounding reaches these maxima:
- camera depth logits 1.7e-3, and the trunk's layer4 output 1.5e-3 (values up to ~1,200
  with these weights);
- camera BEV 1.4e-3: their cumulative-sum pooling sums in float32;
- pillar BEV 2.1e-5, prediction block 1.2e-5, alignment 4.0e-5, decoder heads 1.5e-4
  (values ~10);
- whole network: depth 1.7e-3 and heads 2.4e-2 (p99 7.6e-3), with the semantic argmax equal
  on 99.90 % of the cells, because the camera's rounding reaches every head through the
  fusion.

``TOL`` is about three times these values. A wrong operation (a resize, a normalisation,
a transposed grid, a missed bias) moves the outputs by 1e-1 or more.

The seeded weights come with BatchNorm running statistics from one training-mode pass of
their model (``calibrate_norms`` in the script, stored in the fixture): with statistics
drawn at random the trunk's activations grow to ~100 and every comparison turns chaotic.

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
#: absolute tolerance per case, float64 forward against the fixture (module docstring), and
#: for the whole network's heads the 99th percentile too
TOL = {"camera": 5e-3, "camera_bev": 4e-3, "trunk": 5e-3, "pillars": 6e-5, "lidar_pred": 4e-5, "align": 1.2e-4,
       "decoder": 5e-4, "e2e_depth": 5e-3, "e2e": 7e-2}
E2E_P99 = 2.5e-2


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
    # the running statistics their model took in one training-mode pass (calibrate_norms in
    # the script): seeded weights with them behave like a trained network's scales
    theirs.update({k[len("stats/"):]: torch.from_numpy(v) for k, v in ref.items() if k.startswith("stats/")})
    theirs.update(_derived_expected(small_cfg))
    m = build_model(small_cfg)
    m.load_state_dict(convert_state_dict(theirs, small_cfg), strict=True)
    torch.set_num_threads(2)
    return m.double().eval()


def _f64(t: torch.Tensor) -> torch.Tensor:
    """A float tensor in float64 (the forward's precision here: module docstring); indices
    as they are."""
    return t.double() if t.is_floating_point() else t


def _input(ref, case: str, name: str) -> torch.Tensor:
    """A stored input, or one regenerated from its seed (checked against the stored sum)."""
    key = f"{case}/{name}"
    if key in ref:
        return _f64(torch.from_numpy(np.ascontiguousarray(ref[key])))
    shape = tuple(int(d) for d in ref[f"{key}/shape"])
    x = np.random.default_rng(int(ref[f"{key}/seed"])).standard_normal(shape, dtype=np.float32)
    assert float(x.astype(np.float64).sum()) == float(ref[f"{key}/sum"]), \
        f"{key}: numpy's generator no longer gives the fixture's input"
    return _f64(torch.from_numpy(x))


def _check(ref, case: str, name: str, got: torch.Tensor | np.ndarray, tol: float, p99: float | None = None) -> float:
    """Max abs error at the fixture's sampled elements <= ``tol`` (and their 99th percentile
    <= ``p99`` where given); the mean magnitude as the fixture's."""
    got = got.detach().numpy() if isinstance(got, torch.Tensor) else np.asarray(got)
    base = f"{case}/{name}"
    assert tuple(got.shape) == tuple(int(d) for d in ref[f"{base}/shape"]), (base, got.shape)
    idx, want = ref[f"{base}/idx"], ref[f"{base}/values"]
    errs = np.abs(got.reshape(-1)[idx] - want)
    err = float(errs.max())
    assert err <= tol, f"{base}: max abs error {err:.3g} > {tol:.3g} (mean |x| {float(ref[f'{base}/absmean']):.3g})"
    if p99 is not None:
        q = float(np.percentile(errs, 99))
        assert q <= p99, f"{base}: 99th percentile of the abs error {q:.3g} > {p99:.3g}"
    assert abs(float(np.abs(got).astype(np.float64).mean()) - float(ref[f"{base}/absmean"])) <= 10 * tol
    return err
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
    return [_f64(torch.from_numpy(a)) for a in (pi.features, pi.bounds, pi.cell_map)]


def _camera_inputs(ref, cfg):
    from superfusion.runtime.frustum import frustum_index

    K, T, src = _camera_geometry(ref, cfg)
    fr = frustum_index(K, T, cfg, src)
    return [_f64(torch.from_numpy(a)) for a in (fr.depth_index, fr.feature_index, fr.bounds, fr.cell_map)]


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
    _check(ref, "camera", "image_features_out", deep, TOL["trunk"])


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
    """The whole network on the real frame's inputs through this project's runtime: every
    head within the fixture's own float32 rounding (module docstring: the camera trunk's
    reaches every head through the fusion), the semantic argmax equal on 99.5 % of cells."""
    img = _input(ref, "camera", "img")[:, 0]
    depth = _input(ref, "camera", "projected_depth")
    out = model(img, depth, *_lidar_inputs(ref, small_cfg), *_camera_inputs(ref, small_cfg))
    _check(ref, "e2e", "depth", out["depth"], TOL["e2e_depth"])
    for name in ("semantic", "embedding", "direction"):
        _check(ref, "e2e", name, out[name], TOL["e2e"], E2E_P99)
    theirs = ref["e2e/semantic/values"].reshape(tuple(int(d) for d in ref["e2e/semantic/shape"]))
    assert float((out["semantic"].numpy().argmax(1) == theirs.argmax(1)).mean()) >= 0.995


# ---- opt-in: the full-size network against their code on real frames ----------------------
REAL = ROOT.parent / "shared" / "real-nuscenes"


def _their_full_reference(tmp_path: Path) -> Path:
    """A folder written by ``scripts/public_reference.py full``: SUPERFUSION_PUBLIC_REFERENCE
    (one made earlier), else made now with SUPERFUSION_PUBLIC_PYTHON (a Python that has their
    dependencies: torch with torchvision, kornia, pyquaternion, nuscenes-devkit) on the
    checkout SUPERFUSION_PUBLIC_CODE."""
    made = os.environ.get("SUPERFUSION_PUBLIC_REFERENCE")
    if made:
        return Path(made)
    code = os.environ.get("SUPERFUSION_PUBLIC_CODE")
    if not code:
        pytest.fail("the public tier needs SUPERFUSION_PUBLIC_CODE=<checkout of haomo-ai/SuperFusion> "
                    "(and SUPERFUSION_PUBLIC_PYTHON=<a Python with their dependencies>), or "
                    "SUPERFUSION_PUBLIC_REFERENCE=<a folder written by scripts/public_reference.py full>")
    out = tmp_path / "theirs"
    python = os.environ.get("SUPERFUSION_PUBLIC_PYTHON", sys.executable)
    subprocess.run([python, str(ROOT / "scripts" / "public_reference.py"), "full", "--code", code, "--frames", "2",
                    "--out", str(out)], check=True)
    return out


def _head_report(ours: np.ndarray, theirs: np.ndarray) -> dict:
    err = np.abs(ours - theirs)
    return {"max": float(err.max()), "p99": float(np.percentile(err, 99)), "median": float(np.median(err)),
            "argmax": float((ours.argmax(1) == theirs.argmax(1)).mean()), "absmean": float(np.abs(theirs).mean())}


@pytest.mark.public
def test_full_size_against_their_code(tmp_path):
    """Their full-size model with seeded random weights, saved as their train.py saves it,
    imported with ``superfusion import-checkpoint``; both forwards on the first real frames
    of shared/real-nuscenes, each through its own side's preprocessing (theirs: their
    dataset code; ours: the reader and the runtime in public mode). The inputs must be the
    same arrays, every head within the stated tolerance, the argmax agreement >= 99.9 %;
    then the exported ONNX by the export's rule for this network at 1 and 2 threads
    (bit-identical repeats, within torch's own noise: ``parity_ok``)."""
    from superfusion.cli.main import main
    from superfusion.datasets.nuscenes import NuScenesReader, frame_options
    from superfusion.export.onnx_export import export_onnx, parity, torch_envelope
    from superfusion.export.parity import PARITY_AGREEMENT, parity_ok
    from superfusion.export.train import model_from_checkpoint
    from superfusion.runtime.inputs import network_inputs
    from superfusion.runtime.preprocess import network_image, points_in_ego

    ref_dir = _their_full_reference(tmp_path)
    ck = tmp_path / "public.pt"
    assert main(["import-checkpoint", str(ref_dir / "model.pt"), "--from", "superfusion-public", "--out", str(ck)]) == 0
    model, cfg = model_from_checkpoint(ck)
    torch.set_num_threads(2)
    reader = NuScenesReader(REAL, "v1.0-mini")
    feeds, report = [], {}
    for path in sorted(ref_dir.glob("frame_*.npz")):
        with np.load(path) as z:
            theirs = {k: z[k] for k in z.files}
        token = json.loads(str(theirs["meta"]))["sample_token"]
        frame = reader.frame(token, sweeps=cfg.lidar_sweeps - 1, skip_missing_sweeps=True, **frame_options(cfg))
        image, K = network_image(frame.image, frame.calibration.intrinsics, cfg.image_size, cfg.image_crop,
                                 cfg.preprocessing)
        arrays = network_inputs([(image, K, frame.calibration.cam_to_ego, points_in_ego(frame),
                                  (frame.image.shape[1], frame.image.shape[0]))], cfg)
        # the same inputs: the normalised image, the depth channel, the points (their padded rows)
        assert np.array_equal(arrays["image"], theirs["input/imgs"][:, 0]), path.name
        assert np.array_equal(arrays["sparse_depth"], theirs["input/projected_depth"]), path.name
        n = int(theirs["input/lidar_mask"].sum())
        assert np.array_equal(points_in_ego(frame)[:n].astype(np.float32), theirs["input/lidar_data"][0, :n]), path.name
        with torch.no_grad():
            out = model(*[torch.from_numpy(np.ascontiguousarray(arrays[k])) for k in model.INPUTS])
        rep = {h: _head_report(out[h].numpy(), theirs[f"output/{h}"]) for h in ("semantic", "embedding", "direction",
                                                                                "depth")}
        report[path.name] = rep
        print(path.name, json.dumps(rep))
        # measured (2-core AMD EPYC, frames 0 and 1): depth 8e-7; the BEV heads 5.4e-4 at most,
        # 99th percentile 2.1e-4 (their float32 cumulative-sum pooling drifts 2.4e-4 from the
        # float64 sums here), argmax agreement 99.98-99.99 %
        assert rep["depth"]["max"] <= 1e-4 and rep["depth"]["argmax"] >= PARITY_AGREEMENT, rep["depth"]
        for h in ("semantic", "embedding", "direction"):
            assert rep[h]["max"] <= 5e-3 and rep[h]["p99"] <= 1e-3 and rep[h]["argmax"] >= PARITY_AGREEMENT, (h, rep[h])
        feeds.append(arrays)
    assert feeds, f"no frame_*.npz in {ref_dir}"
    onnx_path = tmp_path / "public.onnx"
    export_onnx(model, onnx_path, example=feeds[0])
    rep = parity(model, onnx_path, feeds, threads=(1, 2), repeats=2)
    print("onnx", json.dumps(rep))
    # the export's rule for this network: torch's own outputs move between 1 and 2 threads
    # (their code's as much: it is the same arithmetic), the exported graph may not move more
    # (measured, 2-core AMD EPYC, frames 0 and 1: torch 1 vs 2 threads 98.4 % semantic argmax,
    # max abs 0.46-0.55; onnxruntime vs torch 98.1 %, 0.53-0.56, bit-identical at 1 and 2
    # threads). --tol 1e-3 as for the tiny public export in CI: the depth logits (no unpooling
    # on their path) differ by 5.4e-4, the float32 noise of a ResNet-101 on other kernels
    # (torch's own between thread counts: 1.6e-4)
    env = torch_envelope(model, feeds, threads=2)
    print("torch envelope", json.dumps(env))
    assert parity_ok(rep, 1e-3, env), (rep, env)
