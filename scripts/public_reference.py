"""Reference tensors made by the authors' SuperFusion code (haomo-ai/SuperFusion) on seeded
random weights, for the parity tests of this project's ``public`` network.

Their code is GPL-3.0 and is NOT part of this project: pass a checkout of it with ``--code``
(a work tree, or a bare git directory such as the one ``git clone --bare`` writes: its
Python files of HEAD are then unpacked into a temporary folder). It is imported unmodified
from there. Run this script with a Python that can run their code on a CPU: torch with a
working torchvision (torch 2.14.1 + torchvision 0.29.1 here; the 2.13.0 CPU wheel of the
project's venv has none), kornia, pillow, pyquaternion, shapely and nuscenes-devkit (their
LiDAR reader uses its ``LidarPointCloud``; the devkit installs with ``--no-deps`` beside
numpy 2 and needs opencv-python-headless, matplotlib, scikit-learn, tqdm and cachetools to
import). Put the two stand-ins of ``../shared/public-superfusion/standins`` (torch_scatter,
inplace_abn) in reach with ``--standins`` (the default); they go first on ``sys.path``.
``Tensor.cuda`` returns the tensor itself while their model is built (their LiDAR
prediction block moves its positional encodings to CUDA in its constructor).

Weights: every tensor of their model's own state_dict, drawn by
``export/public_weights.py`` (loaded by path) from its name and shape, except their four
derived buffers (``lss.dx``, ``lss.bx``, ``lss.nx``, ``lss.frustum``), which keep the
values their constructor computes. The fixture stores the layout, so a test rebuilds the
same weights with the same function.

Mode ``modules`` (the CI fixture, ``tests/fixtures/public_reference.npz``)::

    /work/oracle-venv/bin/python scripts/public_reference.py modules --code /path/to/SuperFusion \\
        --out tests/fixtures/public_reference.npz

builds their whole model once at full channel widths on small spatial sizes (image 64 x 176,
camera features 16 x 44, layer4 tokens 8 x 22; BEV 0.625 m: H = 48 along y, W = 144 along
x; LiDAR-prediction bottleneck 12 x 36; their positional encodings remade by their own
``positionalencoding2d`` at those sizes) and runs six cases on that one model object:

- ``camera``: ``model.lss`` on a random image and the CAM_FRONT calibration of the first key
  frame of ``--dataroot`` (K for 1600 x 900; post_rots from their ``img_transform``), with
  the depth image their ``project_depths`` makes from that frame's key LiDAR sweep;
- ``pillars``: ``model.pp`` on the first 12,000 points of that sweep, padded by their
  ``pad_or_trim_to_np`` to 16,384 rows, mask 1 on the real rows;
- ``lidar_pred``, ``align``, ``decoder``: ``model.lidar_pred``, ``model.fuser_AlignFA``,
  ``model.bevencode`` on random inputs;
- ``e2e``: the whole forward on the inputs of ``camera`` and ``pillars``.

The LiDAR points are what their ``get_lidar_data`` returns for ONE sweep (the key sweep:
the folder has no non-key sweep files), run through the devkit: the sensor's points with
the 2.2 m box around the sensor removed, moved to the ego frame, dt = 0 (x, y, z,
intensity, dt); the depth image uses all of them, the pillar case the first 12,000.

Random inputs are ``np.random.default_rng(seed).standard_normal(shape, dtype=np.float32)``,
one seed per input (``SEEDS``); the fixture stores each seed and the float64 sum of the
array it made, and small inputs outright. For each output it stores the shape, the float64
mean and mean of |x| over the whole tensor, and the values (float32) at the flat indices
``np.sort(np.random.default_rng(7).choice(size, 16384, replace=False))``; outputs of at most
32,768 elements (the semantic heads) are stored whole, so a test can compare their argmax.
Keys: ``meta`` and ``layout`` (JSON strings), ``<case>/<input>`` (stored inputs),
``<case>/<input>/seed``, ``/shape`` and ``/sum`` (generated inputs), ``<case>/<output>/shape``,
``/mean``, ``/absmean``, ``/idx``, ``/values``.

Their camera pooling sums the frustum features of a cell by a float32 cumulative sum over
all sorted points and differences of it, so a cell's sum carries the rounding of the
running total. Measured (torch 2.14.1, 2 threads, the shared 2-core AMD EPYC) against an
order-free float64 sum of the same features over the same cells: the ``camera`` case's
``topdown`` is within 4.5e-4 absolute (mean 7.2e-8; 31,379 frustum points pooled, largest
cell 5.4e2); at full size (frame 0 of the ``full`` mode: 506,787 points, largest cell
4.6e2) within 3.4e-3 (mean 3.4e-7). ``meta["pool_drift"]`` holds the numbers of the run
that wrote the file. The ``modules`` run took 16-37 s (10-17 s of it building the model
and drawing its weights), wrote 1.28 MB, and five runs wrote bit-identical arrays.

Their depth image, as measured on these frames (their ``project_depths``): points behind
the camera are not removed (of the 5,725 key-sweep points of frame 0 whose rounded pixel
falls in the 64 x 176 image, 3,431 are behind it, projected through the mirrored pinhole),
and such a point sets its pixel to 0; where several points share a pixel the LAST in point
order wins, not the nearest (4-5 % of the shared pixels at 64 x 176 differ); a point
beyond 100 m gives 100, not 0.

Mode ``full`` (the opt-in full-size tier)::

    /work/oracle-venv/bin/python scripts/public_reference.py full --code /path/to/SuperFusion \\
        --frames 2 --out DIR

builds their full-size model (their README's arguments, ``pretrained=False`` since the
COCO weights cannot be fetched here and are overwritten anyway, data_conf as their
train.py's defaults), writes the seeded weights as their train.py saves a checkpoint
(``DIR/model.pt``: ``{'epoch', 'state_dict', 'optimizer'}``, the optimizer a fresh SGD with
train.py's settings; ``--momentum-buffers`` adds a zero momentum buffer per trainable
tensor, as a trained file carries), checks its key list against
``../shared/public-superfusion/state_dict_keys.tsv``, then for each of the first K key
frames of ``--dataroot`` runs their own preprocessing (their dataset class's ``get_imgs``,
``get_lidar``, ``get_ego_pose`` on a small table reader, the depth image as their
``__getitem__`` makes it, batched by torch's default collate) and their forward, and writes
``DIR/frame_<k>.npz``: every output in full (float32) and the preprocessed inputs. Their
``get_lidar`` reads 3 sweeps; the folder has only key sweeps, so it is run with one sweep
(their ``get_lidar_data`` called with ``nsweeps=1``). Modules their dataset file imports
but never calls on this path (``descartes``, ``skimage``) are stood in for when missing.
Measured on the shared 2-core AMD EPYC, 2 threads, 2 frames: model.pt 316.6 MB (620.6 MB
with ``--momentum-buffers``) written in 11 s, then per frame 0.3 s of their preprocessing
and 41-48 s of their forward (88 s under heavier load), 36.2 MB per frame file; 101 s in
all, 2.6 GB peak memory. The saved file loads with ``torch.load(..., weights_only=True)``.
"""
from __future__ import annotations

import argparse
import contextlib
import importlib
import importlib.util
import io
import json
import os
import subprocess
import sys
import tempfile
import time
import types
import warnings
from pathlib import Path
from typing import Any

import numpy as np

REPO = Path(__file__).resolve().parents[1]
SHARED = REPO.parent / "shared"
DEFAULT_STANDINS = SHARED / "public-superfusion" / "standins"
DEFAULT_KEYS = SHARED / "public-superfusion" / "state_dict_keys.tsv"
DEFAULT_DATAROOT = SHARED / "real-nuscenes"

#: their derived buffers: computed by their constructor from the configuration, not drawn
DERIVED = ("lss.dx", "lss.bx", "lss.nx", "lss.frustum")
#: the small configuration: full channel widths, small spatial sizes
SMALL_CONF = {
    "num_channels": 4, "image_size": [64, 176], "depth_image_size": [64, 176],
    "xbound": [0.0, 90.0, 0.625], "ybound": [-15.0, 15.0, 0.625], "zbound": [-10.0, 10.0, 20.0],
    "dbound": [2.0, 90.0, 1.0], "zgrid": [-3.0, 1.5, 0.15], "thickness": 5, "angle_class": 36,
}
#: their train.py's defaults (NUM_CLASSES + 1 = 4 channels)
FULL_CONF = {
    "num_channels": 4, "image_size": [256, 704], "depth_image_size": [256, 704],
    "xbound": [-90.0, 90.0, 0.15], "ybound": [-15.0, 15.0, 0.15], "zbound": [-10.0, 10.0, 20.0],
    "dbound": [2.0, 90.0, 1.0], "zgrid": [-3.0, 1.5, 0.15], "thickness": 5, "angle_class": 36,
}
#: their LiftSplatShoot rewrites the data_conf it is given (the one their pillar encoder then reads)
XBOUND_NOTE = "their model uses xbound [0, xbound[1], xbound[2]]: LiftSplatShoot rewrites data_conf['xbound']"
#: train.py's SGD settings (its defaults): lr, momentum, dampening, weight_decay
SGD = (0.1, 0.9, 0.9, 1e-7)
#: one seed per generated input
SEEDS = {"calib/img": 102, "camera/img": 101, "lidar_pred/x": 301, "lidar_pred/img": 302, "align/cam": 401,
         "align/lidar": 402, "decoder/x": 501}
SAMPLE_SEED = 7
SAMPLE_COUNT = 16384
#: outputs up to this many elements are stored whole (the semantic heads: their argmax map)
WHOLE_UP_TO = 32768
PILLAR_POINTS = 12000
PILLAR_CAP = 16384
CAMERA = "CAM_FRONT"
LIDAR = "LIDAR_TOP"
IMAGE_W, IMAGE_H = 1600, 900


class Tables:
    """The nuScenes tables of a dataroot, answering ``get(table, token)`` and ``dataroot`` as
    their code asks the devkit; each sample's ``data`` maps a channel to its key-frame
    sample_data token (the devkit's reverse index)."""

    TABLES = ("sample", "sample_data", "ego_pose", "calibrated_sensor", "sensor", "scene")

    def __init__(self, dataroot: Path, version: str = "v1.0-mini"):
        self.dataroot = str(dataroot)
        folder = Path(dataroot) / version
        self._t: dict[str, dict[str, dict]] = {}
        for name in self.TABLES:
            path = folder / f"{name}.json"
            if not path.is_file():
                raise FileNotFoundError(f"dataroot: no table {path} (expected a nuScenes-format folder)")
            self._t[name] = {r["token"]: r for r in json.loads(path.read_text())}
        channel = {c["token"]: self._t["sensor"][c["sensor_token"]]["channel"]
                   for c in self._t["calibrated_sensor"].values()}
        for s in self._t["sample"].values():
            s["data"] = {}
        for sd in self._t["sample_data"].values():
            if sd.get("is_key_frame"):
                self._t["sample"][sd["sample_token"]]["data"][channel[sd["calibrated_sensor_token"]]] = sd["token"]

    def get(self, table: str, token: str) -> dict:
        return self._t[table][token]

    def samples(self) -> list[dict]:
        """The samples in their dataset's order: by scene, then timestamp."""
        out = sorted(self._t["sample"].values(), key=lambda s: (s["scene_token"], s["timestamp"]))
        for s in out:
            for ch in (CAMERA, LIDAR):
                if ch not in s["data"]:
                    raise ValueError(f"sample {s['token']}: no key-frame {ch} sample_data")
        return out


def _tree(code: Path, tmp: Path) -> tuple[Path, str | None]:
    """(work tree of their code, its commit if known): ``code`` itself when it holds their
    sources, else the Python files of HEAD of the git directory ``code``."""
    if (code / "model_front" / "super_fusion.py").is_file():
        rev = subprocess.run(["git", "-C", str(code), "rev-parse", "HEAD"], capture_output=True, text=True)
        return code, (rev.stdout.strip() or None) if rev.returncode == 0 else None
    rev = subprocess.run(["git", "--git-dir", str(code), "rev-parse", "HEAD"], capture_output=True, text=True)
    if rev.returncode != 0:
        raise SystemExit(f"--code: {code} is neither a checkout of haomo-ai/SuperFusion "
                         f"(no model_front/super_fusion.py) nor a git directory")
    dest = tmp / "theirs"
    dest.mkdir()
    archive = subprocess.run(["git", "--git-dir", str(code), "archive", "HEAD", "--", "*.py"],
                             check=True, capture_output=True).stdout
    subprocess.run(["tar", "-x", "-C", str(dest)], input=archive, check=True)
    return dest, rev.stdout.strip()


def _stand_in(*names: str) -> None:
    """Empty modules ``names`` (a package, then its submodules) when the package cannot be
    imported: for imports of their dataset file that this script never calls."""
    try:
        importlib.import_module(names[0])
        return
    except ImportError:
        pass
    for name in names:
        module = types.ModuleType(name)
        module.__path__ = []  # type: ignore[attr-defined]
        sys.modules[name] = module
        parent, _, leaf = name.rpartition(".")
        if parent:
            setattr(sys.modules[parent], leaf, module)


def import_theirs(tree: Path, standins: Path, dataset: bool = False) -> types.SimpleNamespace:
    """Their functions this script calls, imported from ``tree`` with the stand-ins first on
    the path; ``dataset`` also imports their dataset file (the full tier's preprocessing)."""
    for p in (standins / "torch_scatter.py", standins / "inplace_abn.py"):
        if not p.is_file():
            raise SystemExit(f"--standins: {p} is missing (expected the folder "
                             f"shared/public-superfusion/standins)")
    try:
        importlib.import_module("torchvision.models.resnet")
    except Exception as e:  # noqa: BLE001 - any failure means their backbone cannot be built
        raise SystemExit(f"this Python cannot run their code: torchvision fails to import ({e}); "
                         f"run the script with a torch + torchvision pair that works (see the docstring)") from e
    sys.path[:0] = [str(standins), str(tree)]
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        ns = types.SimpleNamespace(
            get_model=importlib.import_module("model_front").get_model,
            positionalencoding2d=importlib.import_module("model_front.super_fusion").positionalencoding2d,
            pad_or_trim_to_np=importlib.import_module("model_front.voxel").pad_or_trim_to_np,
            img_transform=importlib.import_module("data.image").img_transform,
            ego_to_cam_points=importlib.import_module("data.utils").ego_to_cam_points,
            project_depths=importlib.import_module("data.utils").project_depths,
            lidar=importlib.import_module("data.lidar"),
        )
        if dataset:
            _stand_in("descartes")
            _stand_in("skimage", "skimage.transform")
            ns.dataset = importlib.import_module("data.dataset_front")
    return ns


def build_model(theirs: types.SimpleNamespace, conf: dict) -> Any:
    """Their whole model as their README builds it (``pretrained=False``), ``Tensor.cuda``
    the identity while it is constructed."""
    import torch

    cuda = torch.Tensor.cuda
    torch.Tensor.cuda = lambda self, *a, **k: self  # type: ignore[method-assign]
    try:
        with contextlib.redirect_stdout(io.StringIO()), warnings.catch_warnings():
            warnings.simplefilter("ignore")
            model = theirs.get_model("SuperFusion", json.loads(json.dumps(conf)), True, 16, True, 36, downsample=4,
                                     use_depth_enc=False, pretrained=False, add_depth_channel=True)
    finally:
        torch.Tensor.cuda = cuda  # type: ignore[method-assign]
    return model


def _weights_module() -> Any:
    path = REPO / "export" / "public_weights.py"
    spec = importlib.util.spec_from_file_location("public_weights", path)
    if spec is None or spec.loader is None:
        raise SystemExit(f"cannot load {path}")
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    return module


def calibrate_norms(model: Any, forward: Any) -> dict[str, np.ndarray]:
    """Give every normalisation layer running statistics that match its activations, as a
    trained network's have: one training-mode pass ``forward()`` (dropout off, momentum 1:
    the statistics become that batch's) under no_grad, then eval mode. Returns the new
    running means / variances by state-dict name (the fixture stores them: with the seeded
    weights' arbitrary statistics the trunk's activations grow to ~100 in layer3, which
    saturates the attention and makes both implementations chaotic).

    Seeded weights alone are not a trained network: BatchNorm running statistics drawn at
    random do not normalise, so every residual block multiplies its input's scale."""
    import torch

    norms = [m for m in model.modules() if hasattr(m, "running_var") and hasattr(m, "momentum")]
    drops = [m for m in model.modules() if isinstance(m, torch.nn.Dropout)]
    attns = [m for m in model.modules() if isinstance(m, torch.nn.MultiheadAttention)]
    saved = ([m.momentum for m in norms], [m.p for m in drops], [m.dropout for m in attns])
    for m in norms:
        m.momentum = 1.0
    for m in drops:
        m.p = 0.0
    for m in attns:
        m.dropout = 0.0
    model.train()
    with torch.no_grad():
        forward()
    model.eval()
    for m, v in zip(norms, saved[0]):
        m.momentum = v
    for m, v in zip(drops, saved[1]):
        m.p = v
    for m, v in zip(attns, saved[2]):
        m.dropout = v
    return {n: t.detach().cpu().numpy().astype(np.float32) for n, t in model.state_dict().items()
            if n.endswith(("running_mean", "running_var"))}


def load_seeded(model: Any, seed: int = 0) -> list[tuple[str, tuple[int, ...], str]]:
    """Load the seeded weights over the model's own state_dict layout; returns the layout.
    Only the four derived buffers may stay as constructed."""
    import torch

    layout = [(n, tuple(int(s) for s in t.shape), "int64" if t.dtype == torch.int64 else "float32")
              for n, t in model.state_dict().items()]
    drawn = _weights_module().seeded_state_dict(layout, seed=seed, skip=DERIVED)
    missing, unexpected = model.load_state_dict({k: torch.from_numpy(v) for k, v in drawn.items()}, strict=False)
    if sorted(missing) != sorted(DERIVED) or unexpected:
        raise RuntimeError(f"seeded weights: missing {sorted(set(missing) - set(DERIVED))}, "
                           f"unexpected {sorted(unexpected)}, expected only {list(DERIVED)} left out")
    return layout


def key_frame(tables: Tables, theirs: types.SimpleNamespace, index: int, nsweeps: int = 1) -> dict:
    """What their code reads of key frame ``index``: the CAM_FRONT calibration (as torch
    tensors, as their get_imgs makes them) and the LiDAR points of ``nsweeps`` sweeps in
    the ego frame (5 x N, float64, as their get_lidar_data returns them)."""
    import torch

    quaternion = importlib.import_module("pyquaternion").Quaternion
    rec = tables.samples()[index]
    cam = tables.get("sample_data", rec["data"][CAMERA])
    sens = tables.get("calibrated_sensor", cam["calibrated_sensor_token"])
    return {
        "rec": rec, "camera_file": cam["filename"],
        "lidar_file": tables.get("sample_data", rec["data"][LIDAR])["filename"],
        "trans": torch.Tensor(sens["translation"]),
        "rots": torch.Tensor(quaternion(sens["rotation"]).rotation_matrix),
        "intrins": torch.Tensor(sens["camera_intrinsic"]),
        "points": theirs.lidar.get_lidar_data(tables, rec, nsweeps=nsweeps, min_distance=2.2),
    }


def depth_image(theirs: types.SimpleNamespace, points: np.ndarray, rots: Any, trans: Any, intrins: Any,
                size: tuple[int, int]) -> np.ndarray:
    """Their depth input (1, H, W): the points' camera depth at np.round pixels of the
    image resized to ``size`` (h, w), as their dataset's __getitem__ makes it."""
    import torch

    fh, fw = size
    post_rot = torch.eye(3)
    post_rot[:2, :2] = torch.Tensor([[fw / IMAGE_W, 0], [0, fh / IMAGE_H]]) @ torch.eye(2)
    cam_p = post_rot @ intrins
    cam_pts = theirs.ego_to_cam_points(torch.Tensor(points)[:3], rots, trans)
    return np.expand_dims(theirs.project_depths(cam_pts, cam_p, (fh, fw)), axis=0).astype("float32")


def generated(name: str, shape: tuple[int, ...]) -> np.ndarray:
    return np.random.default_rng(SEEDS[name]).standard_normal(shape, dtype=np.float32)


def sample_output(t: Any) -> dict[str, Any]:
    """Shape, float64 mean and mean |x|, and the values at the sampled flat indices."""
    a = t.detach().cpu().numpy().astype(np.float32)
    flat = a.reshape(-1)
    if flat.size <= WHOLE_UP_TO:
        idx = np.arange(flat.size)
    else:
        idx = np.sort(np.random.default_rng(SAMPLE_SEED).choice(flat.size, SAMPLE_COUNT, replace=False))
    a64 = a.astype(np.float64)
    return {"shape": np.asarray(a.shape, dtype=np.int64), "mean": np.float64(a64.mean()),
            "absmean": np.float64(np.abs(a64).mean()), "idx": idx.astype(np.int32), "values": flat[idx]}


class PoolTap:
    """Keeps the last inputs and output of one model object's camera pooling (an attribute
    of that object wrapping its bound ``voxel_pooling``), so its drift is measured on the
    very call of a case without a second forward."""

    def __init__(self, lss: Any):
        self.lss, self.pool, self.last = lss, lss.voxel_pooling, None
        lss.voxel_pooling = self

    def __call__(self, geom: Any, x: Any) -> Any:
        out = self.pool(geom, x)
        self.last = (geom, x, out)
        return out

    def drift(self) -> dict[str, float]:
        """How far their float32 cumsum pooling is from an order-free float64 sum of the same
        frustum features over the same cells (their cell assignment, truncation toward zero)."""
        import torch

        if self.last is None:
            raise RuntimeError("camera pooling: no call recorded")
        geom, feats, pooled = self.last
        lss = self.lss
        n = [int(v) for v in lss.nx]
        c = feats.shape[-1]
        cells = ((geom - (lss.bx - lss.dx / 2.0)) / lss.dx).long().view(-1, 3)
        x = feats.reshape(-1, c).double()
        kept = ((cells >= 0) & (cells < torch.tensor(n))).all(dim=1)
        flat = (cells[kept, 0] * n[1] + cells[kept, 1]) * n[2] + cells[kept, 2]
        ref = torch.zeros(n[0] * n[1] * n[2], c, dtype=torch.float64).index_add_(0, flat, x[kept])
        ref = ref.view(n[0], n[1], n[2], c).permute(2, 3, 0, 1).reshape(1, n[2] * c, n[0], n[1])
        err = (pooled.double() - ref).abs()
        return {"max_abs": float(err.max()), "mean_abs": float(err.mean()), "max_cell": float(ref.abs().max()),
                "points": int(kept.sum())}


def _small_sizes() -> tuple[int, int, int, int]:
    """(image height, image width, BEV rows along y, BEV columns along x) of ``SMALL_CONF``
    (their model's x range starts at 0: ``XBOUND_NOTE``)."""
    fh, fw = SMALL_CONF["image_size"]
    ny = round((SMALL_CONF["ybound"][1] - SMALL_CONF["ybound"][0]) / SMALL_CONF["ybound"][2])
    nx = round((SMALL_CONF["xbound"][1] - 0.0) / SMALL_CONF["xbound"][2])
    return fh, fw, ny, nx


def _small_model(code: Path, standins: Path, seed: int, tmp: Path) -> tuple[Any, Any, str | None, list]:
    """(their modules, their model in eval mode, the code's commit, the weight layout): their
    whole model at ``SMALL_CONF`` with its positional encodings remade at those sizes by
    their own ``positionalencoding2d``, on seeded weights."""
    tree, commit = _tree(code.resolve(), tmp)
    theirs = import_theirs(tree, standins.resolve())
    model = build_model(theirs, SMALL_CONF)
    fh, fw, ny, nx = _small_sizes()
    model.lidar_pred.pe_lidar = theirs.positionalencoding2d(256, ny // 4, nx // 4)
    model.lidar_pred.pe_img = theirs.positionalencoding2d(256, fh // 8, fw // 8)
    layout = load_seeded(model, seed=seed)
    model.eval()
    return theirs, model, commit, layout


def _generated_input(store: dict[str, Any], name: str, shape: tuple[int, ...]) -> Any:
    """The seeded random input ``name`` as a tensor; its seed, float64 sum and shape go into
    ``store``."""
    import torch

    a = generated(name, shape)
    store[f"{name}/seed"] = np.int64(SEEDS[name])
    store[f"{name}/sum"] = np.float64(a.astype(np.float64).sum())
    store[f"{name}/shape"] = np.asarray(shape, dtype=np.int64)
    return torch.from_numpy(a)


def _frame_inputs(dataroot: Path, theirs: Any, store: dict[str, Any]) -> tuple[dict, int, dict[str, Any]]:
    """(the first key frame, its pillar points, the inputs of the camera and pillar cases):
    a random image with that frame's CAM_FRONT calibration and the depth image their code
    makes from its key sweep; its first ``PILLAR_POINTS`` points padded to ``PILLAR_CAP``
    with their mask; its ego pose. The small inputs go into ``store`` outright."""
    import torch

    fh, fw, _, _ = _small_sizes()
    frame = key_frame(Tables(dataroot), theirs, 0)
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        _, post_rot, post_tran = theirs.img_transform(
            _open_image(dataroot / frame["camera_file"]), (fw / IMAGE_W, fh / IMAGE_H), (fw, fh))
    depth = depth_image(theirs, frame["points"], frame["rots"], frame["trans"], frame["intrins"], (fh, fw))
    pts = theirs.pad_or_trim_to_np(frame["points"].T[:PILLAR_POINTS], [PILLAR_CAP, 5]).astype("float32")
    n_real = min(PILLAR_POINTS, frame["points"].shape[1])
    mask = np.ones(PILLAR_CAP, dtype=np.float32)
    mask[n_real:] = 0.0
    car_trans, ypr = _ego_pose(Tables(dataroot), frame["rec"])

    b = lambda t: t.reshape(1, 1, *t.shape)  # noqa: E731 - batch 1, camera 1
    cam_in = {"img": _generated_input(store, "camera/img", (1, 1, 3, fh, fw)), "rots": b(frame["rots"]),
              "trans": frame["trans"].reshape(1, 1, 3), "intrins": b(frame["intrins"]),
              "post_rots": b(post_rot), "post_trans": post_tran.reshape(1, 1, 3),
              "projected_depth": torch.from_numpy(depth)[None]}
    for k in ("rots", "trans", "intrins", "post_rots", "post_trans", "projected_depth"):
        store[f"camera/{k}"] = cam_in[k].numpy()
    store["pillars/points"] = pts[:n_real]
    store["pillars/cap"] = np.int64(PILLAR_CAP)
    store["e2e/car_trans"] = car_trans.numpy()
    store["e2e/yaw_pitch_roll"] = ypr.numpy()
    inputs = {"camera": cam_in, "points": torch.from_numpy(pts)[None], "mask": torch.from_numpy(mask)[None],
              "car_trans": car_trans, "ypr": ypr}
    return frame, n_real, inputs


def _calibrate(model: Any, inputs: dict[str, Any], store: dict[str, Any]) -> None:
    """Running statistics from one training-mode pass over a batch of two e2e frames (the
    frame's inputs, the second with another random image); stored in the fixture."""
    import torch

    fh, fw, _, _ = _small_sizes()
    cam_in, points_t, mask_t = inputs["camera"], inputs["points"], inputs["mask"]
    c2 = {k: torch.cat([v, v]) for k, v in cam_in.items()}
    c2["img"] = torch.cat([cam_in["img"], torch.from_numpy(generated("calib/img", (1, 1, 3, fh, fw)))])
    stats = calibrate_norms(model, lambda: model(
        c2["img"], c2["trans"], c2["rots"], c2["intrins"], c2["post_trans"], c2["post_rots"],
        torch.cat([points_t, points_t]), torch.cat([mask_t, mask_t]), torch.cat([inputs["car_trans"][None]] * 2),
        torch.cat([inputs["ypr"][None]] * 2), None, c2["projected_depth"]))
    for name, v in stats.items():
        store[f"stats/{name}"] = v


def _run_cases(model: Any, tap: PoolTap, inputs: dict[str, Any],
               store: dict[str, Any]) -> tuple[dict[str, tuple[Any, tuple[str, ...]]], dict[str, float], dict]:
    """(outputs and their names per case, seconds per case, the camera pooling's drift): the
    six cases on the one model object, without autograd; their random inputs go into
    ``store``."""
    import torch

    fh, fw, ny, nx = _small_sizes()
    c, points_t, mask_t = inputs["camera"], inputs["points"], inputs["mask"]
    car_trans, ypr = inputs["car_trans"], inputs["ypr"]
    cases: dict[str, tuple[Any, tuple[str, ...]]] = {}
    times: dict[str, float] = {}
    with torch.no_grad():
        def run(name: str, outputs: tuple[str, ...], fn: Any) -> None:
            t = time.perf_counter()
            out = fn()
            times[name] = time.perf_counter() - t
            cases[name] = (out if isinstance(out, tuple) else (out,), outputs)

        run("camera", ("topdown", "depth", "image_features_out"),
            lambda: model.lss(c["img"], c["rots"], c["trans"], c["intrins"], c["post_rots"], c["post_trans"],
                              None, c["projected_depth"]))
        drift = tap.drift()
        run("pillars", ("bev", "neck"), lambda: model.pp(points_t.clone(), mask_t.clone()))
        lp_x = _generated_input(store, "lidar_pred/x", (1, 128, ny, nx))
        lp_img = _generated_input(store, "lidar_pred/img", (1, 2048, fh // 8, fw // 8))
        run("lidar_pred", ("out",), lambda: model.lidar_pred(lp_x, lp_img))
        al_cam = _generated_input(store, "align/cam", (1, 64, ny, nx))
        al_lidar = _generated_input(store, "align/lidar", (1, 128, ny, nx))
        run("align", ("out",), lambda: model.fuser_AlignFA(al_cam, al_lidar))
        dec_x = _generated_input(store, "decoder/x", (1, 192, ny, nx))
        run("decoder", ("semantic", "embedding", "direction"), lambda: model.bevencode(dec_x))
        run("e2e", ("semantic", "embedding", "direction", "depth"),
            lambda: model(c["img"], c["trans"], c["rots"], c["intrins"], c["post_trans"], c["post_rots"],
                          points_t.clone(), mask_t.clone(), car_trans[None], ypr[None], None,
                          c["projected_depth"]))
    return cases, times, drift


def _store_outputs(cases: dict[str, tuple[Any, tuple[str, ...]]],
                   store: dict[str, Any]) -> list[tuple[str, str, tuple[int, ...], float]]:
    """Each case's outputs sampled into ``store`` (``sample_output``); the rows (case,
    output, shape, mean |x|) of the printed table."""
    rows = []
    for case, (outs, names) in cases.items():
        if len(outs) != len(names):
            raise RuntimeError(f"{case}: {len(outs)} outputs, expected {names}")
        for name, t in zip(names, outs):
            s = sample_output(t)
            for k, v in s.items():
                store[f"{case}/{name}/{k}"] = v
            rows.append((case, name, tuple(int(d) for d in s["shape"]), float(s["absmean"])))
    return rows


def _modules_meta(commit: str | None, seed: int, frame: dict, n_real: int, cases: dict, drift: dict,
                  times: dict[str, float], t_build: float, run_s: float) -> str:
    """The fixture's ``meta`` (a JSON string): where it comes from, the versions, the
    configuration, the frame, the seeds, the outputs per case and the run's numbers."""
    import torch

    fh, fw, ny, nx = _small_sizes()
    return json.dumps({
        "source": "haomo-ai/SuperFusion, run by scripts/public_reference.py modules",
        "commit": commit, "torch": torch.__version__, "torchvision": importlib.import_module("torchvision").__version__,
        "numpy": np.__version__, "threads": 2, "weight_seed": seed, "derived_buffers": list(DERIVED),
        "data_conf": SMALL_CONF, "xbound_used": XBOUND_NOTE,
        "model_args": {"instance_seg": True, "embedded_dim": 16, "direction_pred": True, "angle_class": 36,
                       "downsample": 4, "use_depth_enc": False, "pretrained": False, "add_depth_channel": True},
        "positional_encodings": {"pe_lidar": [256, ny // 4, nx // 4], "pe_img": [256, fh // 8, fw // 8]},
        "frame": {"sample_token": frame["rec"]["token"], "camera": frame["camera_file"],
                  "lidar": frame["lidar_file"], "sweeps": 1, "min_distance": 2.2,
                  "sweep_points": int(frame["points"].shape[1]), "pillar_points": n_real,
                  "pillar_cap": PILLAR_CAP},
        "seeds": SEEDS, "sample": {"seed": SAMPLE_SEED, "count": SAMPLE_COUNT},
        "outputs": {case: list(names) for case, (_, names) in cases.items()},
        "notes": {"pillars/neck": "their block3 output on the (x, y) grid: (1, 256, W/4, H/4), not transposed",
                  "e2e": "inputs of camera (img, calibration, projected_depth) and pillars (points, mask); "
                         "depth_enc None"},
        "pool_drift": drift, "case_s": times, "build_s": t_build, "run_s": run_s,
    }, sort_keys=True)


def run_modules(args: argparse.Namespace) -> int:
    """Mode ``modules``: their small model's six cases -> the fixture ``args.out`` (see the
    module's docstring); prints one row per output and the run's numbers."""
    import torch

    t0 = time.perf_counter()
    torch.set_num_threads(2)
    with tempfile.TemporaryDirectory() as td:
        theirs, model, commit, layout = _small_model(args.code, args.standins, args.seed, Path(td))
        tap = PoolTap(model.lss)
        t_build = time.perf_counter() - t0
        store: dict[str, Any] = {}
        frame, n_real, inputs = _frame_inputs(args.dataroot, theirs, store)
        _calibrate(model, inputs, store)
        cases, times, drift = _run_cases(model, tap, inputs, store)
        rows = _store_outputs(cases, store)
        run_s = time.perf_counter() - t0
        store["meta"] = np.asarray(_modules_meta(commit, args.seed, frame, n_real, cases, drift, times, t_build,
                                                 run_s))
        store["layout"] = np.asarray(json.dumps([[n, list(s), d] for n, s, d in layout]))
    args.out.parent.mkdir(parents=True, exist_ok=True)
    np.savez_compressed(args.out, **store)
    print(f"{'case':<11} {'output':<19} {'shape':<22} absmean")
    for case, name, shape, absmean in rows:
        print(f"{case:<11} {name:<19} {str(shape):<22} {absmean:.6g}")
    print(f"camera pooling: float32 cumsum vs float64 sum: max |d| {drift['max_abs']:.3g}, "
          f"mean {drift['mean_abs']:.3g}, largest cell {drift['max_cell']:.3g}")
    print(f"wrote {args.out} ({args.out.stat().st_size / 1e6:.2f} MB) in {run_s:.1f} s "
          f"(build {t_build:.1f} s; " + ", ".join(f"{k} {v:.2f}" for k, v in times.items()) + " s)")
    return 0


def _open_image(path: Path) -> Any:
    from PIL import Image

    return Image.open(path)


def _ego_pose(tables: Tables, rec: dict) -> tuple[Any, Any]:
    """(car_trans, yaw_pitch_roll) as their get_ego_pose makes them (unused by the forward)."""
    import torch

    quaternion = importlib.import_module("pyquaternion").Quaternion
    pose = tables.get("ego_pose", tables.get("sample_data", rec["data"][LIDAR])["ego_pose_token"])
    return torch.tensor(pose["translation"]), torch.tensor(quaternion(pose["rotation"]).yaw_pitch_roll)


def _read_keys(path: Path) -> list[tuple[str, str, str]]:
    rows = []
    for line in path.read_text().splitlines():
        if line.strip():
            name, shape, dtype = line.split("\t")
            rows.append((name, shape, dtype))
    return rows


def run_full(args: argparse.Namespace) -> int:
    import torch
    from torch.utils.data import default_collate

    t0 = time.perf_counter()
    torch.set_num_threads(args.threads)
    args.out.mkdir(parents=True, exist_ok=True)
    with tempfile.TemporaryDirectory() as td:
        tree, commit = _tree(args.code.resolve(), Path(td))
        theirs = import_theirs(tree, args.standins.resolve(), dataset=True)
        conf = json.loads(json.dumps(FULL_CONF))
        model = build_model(theirs, conf)
        load_seeded(model, seed=args.seed)
        model.eval()
        tables = Tables(args.dataroot)
        ds_mod = theirs.dataset
        # their get_lidar reads 3 sweeps; only the key sweep's file exists here
        one_sweep = theirs.lidar.get_lidar_data
        ds_mod.get_lidar_data = lambda nusc, rec, nsweeps, min_distance: one_sweep(nusc, rec, 1, min_distance)
        ds = object.__new__(ds_mod.HDMapNetSemanticDataset)
        ds.nusc, ds.data_conf = tables, conf
        fh, fw = conf["depth_image_size"]
        samples = tables.samples()
        if not 1 <= args.frames <= len(samples):
            raise SystemExit(f"--frames: 1 to {len(samples)} key frames in {args.dataroot}, got {args.frames}")

        def batch_of(rec: dict) -> tuple:
            with warnings.catch_warnings():
                warnings.simplefilter("ignore")
                imgs, trans, rots, intrins, post_trans, post_rots = ds.get_imgs(rec, False, False)
                lidar_data, lidar_mask, lidar_original = ds.get_lidar(rec, False, False)
            car_trans, ypr = ds.get_ego_pose(rec)
            depth = depth_image(theirs, lidar_original.numpy(), rots[0], trans[0], intrins[0], (fh, fw))
            return (imgs, trans, rots, intrins, post_trans, post_rots, lidar_data, lidar_mask, car_trans, ypr, 0,
                    depth), int(lidar_original.shape[1])

        # running statistics that match the activations (see calibrate_norms): one training-mode
        # pass over the first two key frames, before the file is written
        calib = default_collate([batch_of(rec)[0] for rec in samples[:2]])
        calibrate_norms(model, lambda: model(*calib))
        tap = PoolTap(model.lss)
        opt = torch.optim.SGD(model.parameters(), lr=SGD[0], momentum=SGD[1], dampening=SGD[2], weight_decay=SGD[3])
        if args.momentum_buffers:
            for p in model.parameters():
                if p.requires_grad:
                    opt.state[p] = {"momentum_buffer": torch.zeros_like(p)}
        state = {"epoch": 0, "state_dict": model.state_dict(), "optimizer": opt.state_dict()}
        torch.save(state, args.out / "model.pt")
        got = [(n, str(tuple(t.shape)), str(t.dtype)) for n, t in state["state_dict"].items()]
        want = _read_keys(args.keys)
        if got != want:
            names_got, names_want = [g[0] for g in got], [w[0] for w in want]
            raise SystemExit(f"state_dict keys differ from {args.keys}: missing "
                             f"{sorted(set(names_want) - set(names_got))[:10]}, unexpected "
                             f"{sorted(set(names_got) - set(names_want))[:10]}, mis-shaped "
                             f"{[g for g, w in zip(got, want) if g != w][:10]}")
        t_save = time.perf_counter() - t0
        print(f"wrote {args.out / 'model.pt'} ({(args.out / 'model.pt').stat().st_size / 1e6:.1f} MB, "
              f"{len(got)} keys = {args.keys.name}) in {t_save:.1f} s")

        for k, rec in enumerate(samples[:args.frames]):
            t = time.perf_counter()
            one, n_points = batch_of(rec)
            batch = default_collate([one])
            t_pre = time.perf_counter() - t
            with torch.no_grad():
                semantic, embedding, direction, depth_logits = model(*batch)
            t_fwd = time.perf_counter() - t - t_pre
            names = ("imgs", "trans", "rots", "intrins", "post_trans", "post_rots", "lidar_data", "lidar_mask",
                     "car_trans", "yaw_pitch_roll", "depth_enc", "projected_depth")
            inputs = {f"input/{n}": v.numpy() for n, v in zip(names, batch) if n != "depth_enc"}
            outputs = {f"output/{n}": v.numpy().astype(np.float32) for n, v in
                       zip(("semantic", "embedding", "direction", "depth"), (semantic, embedding, direction, depth_logits))}
            meta = {"sample_token": rec["token"], "frame": k, "commit": commit, "sweeps": 1, "pool_drift": tap.drift(),
                    "xbound_used": XBOUND_NOTE,
                    "points": n_points, "norm_calibration": "one training-mode pass over key frames 0-1",
                    "preprocess_s": t_pre, "forward_s": t_fwd,
                    "threads": args.threads, "torch": torch.__version__, "data_conf": FULL_CONF, "weight_seed": args.seed}
            path = args.out / f"frame_{k}.npz"
            np.savez(path, meta=np.asarray(json.dumps(meta, sort_keys=True)), **inputs, **outputs)
            print(f"frame {k} {rec['token']}: {meta['points']} points, preprocess {t_pre:.1f} s, "
                  f"forward {t_fwd:.1f} s, camera pooling drift {meta['pool_drift']['max_abs']:.3g} -> {path}")
    print(f"done in {time.perf_counter() - t0:.1f} s")
    return 0


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=(__doc__ or "").split("\n\n")[0])
    sub = p.add_subparsers(dest="mode", required=True)
    for mode, text in (("modules", "the CI fixture: six cases at small spatial sizes"),
                       ("full", "the opt-in tier: their full-size model, checkpoint and forwards on real frames")):
        q = sub.add_parser(mode, help=text)
        q.add_argument("--code", required=True, type=Path, help="checkout of haomo-ai/SuperFusion (work tree or git dir)")
        q.add_argument("--standins", type=Path, default=DEFAULT_STANDINS, help="folder of torch_scatter.py, inplace_abn.py")
        q.add_argument("--dataroot", type=Path, default=DEFAULT_DATAROOT, help="nuScenes-format folder (v1.0-mini)")
        q.add_argument("--seed", type=int, default=0, help="seed of export/public_weights.py's weights")
        q.add_argument("--out", required=True, type=Path,
                       help="the .npz fixture" if mode == "modules" else "folder for model.pt and frame_<k>.npz")
    full = sub.choices["full"]
    full.add_argument("--frames", type=int, default=2, help="how many key frames, from the first")
    full.add_argument("--keys", type=Path, default=DEFAULT_KEYS, help="their state_dict key list to check against")
    full.add_argument("--threads", type=int, default=2)
    full.add_argument("--momentum-buffers", action="store_true",
                      help="give the optimizer a zero momentum buffer per trainable tensor (a trained file's size)")
    args = p.parse_args(argv)
    os.environ.setdefault("OMP_NUM_THREADS", "2")
    return run_modules(args) if args.mode == "modules" else run_full(args)


if __name__ == "__main__":
    sys.exit(main())
