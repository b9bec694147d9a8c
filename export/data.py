"""Training data: a per-sample on-disk cache over the nuScenes reader, a torch Dataset
that augments cached samples, and the collate step that builds network inputs + targets.

What is cached (one ``.npz`` per sample token, written atomically) is everything that is
expensive and does not depend on augmentation, at the network's input size:
the resized image (h, w, 3) uint8, its intrinsics K, cam_to_ego (ego frame), the input
LiDAR points (N, 5) in the key ego frame (``config.lidar_sweeps`` sweeps), the depth
target (h_f, w_f) at the feature stride (IP-Basic-completed from the key frame + 9
sweeps) and the GT map elements (ego metres). The cache folder's name carries a hash
of every setting that shapes those arrays, so a changed config never reads stale files.

Per item the Dataset then draws its augmentation from ``default_rng([seed, epoch,
index])``: the result does not depend on which worker loads it or in which order, so a
run is reproducible and a resumed run sees exactly the data an uninterrupted one would.
Sparse depth, pillars, frustum indices and GT rasters are computed after augmenting
(in the collate step, inside the worker processes), so they always agree with it.
"""
from __future__ import annotations

import hashlib
import json
import random
from dataclasses import asdict, dataclass
from pathlib import Path
from typing import Any

import numpy as np
import torch
from torch.utils.data import DataLoader, Dataset

from superfusion.datasets.rasterize import GTRasters, rasterize
from superfusion.runtime.config import ModelConfig
from superfusion.runtime.errors import DatasetError
from superfusion.runtime.files import atomic_path
from superfusion.runtime.frustum import FrustumCache
from superfusion.runtime.preprocess import one_thread_numpy_blas
from superfusion.runtime.types import MapElement

from .augment import AugmentConfig, augment
from .inputs import network_inputs, to_tensors
from .losses import network_targets

CACHE_FORMAT = 2  # 2: depth targets per cell in 3D ("lidar"), -1 = ignored
#: GT patch (ego metres, xmin xmax ymin ymax) read around the grid when the yaw
#: augmentation is on, so that rotated corners still have their map elements.
YAW_MARGIN_M = 12.0


@dataclass(frozen=True)
class CacheSpec:
    """Settings that shape a cached sample (see the module docstring)."""

    image_size: tuple[int, int]
    feature_stride: int
    sweeps: int  # earlier sweeps added to the key frame for the network input
    depth_sweeps: int  # ... and for the depth target
    depth_min: float
    depth_max: float
    depth_step: float
    patch: tuple[float, float, float, float]  # map elements read in this ego patch (metres)
    depth_method: str = "lidar"  # datasets.depth.DEPTH_METHODS
    image_crop: tuple[float, float] = (0.0, 1.0)
    format: int = CACHE_FORMAT
    preprocessing: str = "project"  # runtime.config.PREPROCESSINGS (public: the authors' reader and resize)
    min_distance: float = 0.0  # the public reader's close-point box (m); 0 with the project's

    @classmethod
    def from_config(cls, cfg: ModelConfig, depth_sweeps: int = 9, margin_m: float = 0.0) -> "CacheSpec":
        m = float(margin_m)
        return cls((int(cfg.image_size[0]), int(cfg.image_size[1])), cfg.feature_stride, max(cfg.lidar_sweeps - 1, 0),
                   depth_sweeps,
                   cfg.depth_min, cfg.depth_max, cfg.depth_step,
                   (cfg.x_range[0] - m, cfg.x_range[1] + m, cfg.y_range[0] - m, cfg.y_range[1] + m),
                   image_crop=(float(cfg.image_crop[0]), float(cfg.image_crop[1])),
                   preprocessing=cfg.preprocessing,
                   min_distance=float(cfg.lidar_min_distance) if cfg.preprocessing == "public" else 0.0)

    def key(self) -> str:
        d = asdict(self)
        if d["preprocessing"] == "project":  # the keys of caches written before the field existed
            del d["preprocessing"], d["min_distance"]
        text = json.dumps(d, sort_keys=True)
        return hashlib.sha1(text.encode()).hexdigest()[:12]


def cache_folder(cache_root: str | Path, spec: CacheSpec) -> Path:
    return Path(cache_root) / f"samples-{spec.key()}"


def source_files(reader, token: str) -> list[Path]:
    """The files a sample's stamp is taken of: the key frame's CAM_FRONT image and LIDAR_TOP sweep."""
    return [reader.path(reader.key_sample_data(token, channel)) for channel in ("CAM_FRONT", "LIDAR_TOP")]


def source_stamp(reader, token: str) -> str:
    """A fingerprint of the files a cached sample was built from: sha1 of ``source_files``
    (16 hex digits). Tokens name a sample, not its data: a world rebuilt in place with another
    simulator version keeps its tokens, so the cache compares this to know a stored sample is
    stale."""
    h = hashlib.sha1()
    for path in source_files(reader, token):
        h.update(path.read_bytes())
    return h.hexdigest()[:16]


def build_sample(reader, token: str, spec: CacheSpec, grid) -> dict:
    """Read and preprocess one sample (the expensive part) into cacheable arrays."""
    from superfusion.datasets.gt import sample_targets

    t = sample_targets(reader, token, grid=grid, image_size=spec.image_size, feature_stride=spec.feature_stride,
                       sweeps=spec.sweeps, depth_sweeps=spec.depth_sweeps, dmin=spec.depth_min,
                       dmax=spec.depth_max, step=spec.depth_step, depth_method=spec.depth_method,
                       image_crop=spec.image_crop, complete=spec.depth_method == "ipbasic",
                       preprocessing=spec.preprocessing,
                       reader_options=({"preprocessing": "public", "min_distance": spec.min_distance}
                                       if spec.preprocessing == "public" else None))
    if spec.patch != (grid.xmin, grid.xmax, grid.ymin, grid.ymax):
        elements = reader.map_elements(token, patch=spec.patch)
    else:
        elements = t["elements"]
    frame = t["frame"]
    return {
        "token": token,
        "image": t["image"],
        "K": t["intrinsics"],
        "cam_to_ego": frame.calibration.cam_to_ego,
        "points": np.asarray(frame.points, dtype=np.float32),
        "depth_target": t["depth_target"],
        "elements": elements,
        "source_size": np.array(frame.image.shape[1::-1], np.int64),  # (W0, H0): the public frustum's
        "source_stamp": source_stamp(reader, token),
    }


def save_sample(path: Path, s: dict) -> None:
    """Write a sample dict atomically (tmp file + os.replace)."""
    els = s["elements"]
    lens = np.array([len(e.points) for e in els], np.int64)
    pts = np.concatenate([e.points for e in els]) if els else np.zeros((0, 2))
    arrays: dict[str, Any] = dict(  # Any, not ndarray: pyright would match a value to savez(allow_pickle=)
        image=s["image"], K=s["K"], cam_to_ego=s["cam_to_ego"], points=s["points"],
        depth_target=s["depth_target"].astype(np.int16), elem_cls=np.array([e.cls for e in els], np.int64),
        elem_len=lens, elem_pts=pts.astype(np.float64), token=np.array(s["token"]))
    if s.get("source_size") is not None:
        arrays["source_size"] = np.asarray(s["source_size"])
    if s.get("source_stamp"):
        arrays["source_stamp"] = np.array(s["source_stamp"])
    with atomic_path(path) as tmp, open(tmp, "wb") as f:
        np.savez(f, **arrays)


def load_sample(path: Path) -> dict:
    with np.load(path) as z:
        cls, lens, pts = z["elem_cls"], z["elem_len"], z["elem_pts"]
        starts = np.r_[0, np.cumsum(lens)]
        els = [MapElement(int(c), pts[a:b], 1.0, i + 1) for i, (c, a, b) in enumerate(zip(cls, starts[:-1], starts[1:]))]
        return {"token": str(z["token"]), "image": z["image"], "K": z["K"], "cam_to_ego": z["cam_to_ego"],
                "points": z["points"], "depth_target": z["depth_target"].astype(np.int64), "elements": els,
                "source_size": tuple(int(v) for v in z["source_size"]) if "source_size" in z.files else None,
                "source_stamp": str(z["source_stamp"]) if "source_stamp" in z.files else None}


def stored_stamp(path: Path) -> str | None:
    """The source stamp of a cached sample file (None: written before stamps were kept)."""
    with np.load(path) as z:
        return str(z["source_stamp"]) if "source_stamp" in z.files else None


class MapDataset(Dataset):
    """Cached, augmented samples of a list of sample tokens (items are sample dicts, see
    ``export.augment``). ``set_epoch`` selects the augmentation draws of an epoch."""

    def __init__(self, dataroot: str | Path, version: str, tokens: list[str], config: ModelConfig,
                 cache_root: str | Path, augment_cfg: AugmentConfig | None = None, seed: int = 0,
                 depth_sweeps: int = 9):
        if not tokens:
            raise DatasetError(f"no samples selected in {dataroot} ({version})")
        self.dataroot, self.version = str(dataroot), version
        self.tokens = list(tokens)
        self.config = config
        self.augment_cfg = augment_cfg or AugmentConfig(enabled=False)
        margin = YAW_MARGIN_M if (self.augment_cfg.enabled and self.augment_cfg.yaw_deg > 0) else 0.0
        self.spec = CacheSpec.from_config(config, depth_sweeps, margin)
        self.folder = cache_folder(cache_root, self.spec)
        self.seed = int(seed)
        self.epoch = 0
        self._reader = None
        self._stamps: dict[int, tuple[tuple, str]] = {}  # index -> (its files' stat signature, their stamp)

    def __len__(self) -> int:
        return len(self.tokens)

    def set_epoch(self, epoch: int) -> None:
        self.epoch = int(epoch)

    @property
    def reader(self):
        if self._reader is None:
            from superfusion.datasets.nuscenes import NuScenesReader

            self._reader = NuScenesReader(self.dataroot, self.version)
        return self._reader

    def path(self, i: int) -> Path:
        return self.folder / f"{self.tokens[i]}.npz"

    def cached(self, i: int) -> dict:
        """The un-augmented sample ``i`` (built and written to the cache if missing)."""
        p = self.path(i)
        if p.is_file():
            try:
                s = load_sample(p)
                if self._is_current(i, s["source_stamp"]):
                    return s
            except (OSError, ValueError, KeyError, EOFError):
                pass  # a damaged file (should not happen: writes are atomic): rebuild it
        s = build_sample(self.reader, self.tokens[i], self.spec, self.config.grid)
        save_sample(p, s)
        return s

    def __getitem__(self, i: int) -> dict:
        s = self.cached(i)
        if self.augment_cfg.enabled:
            rng = np.random.default_rng([self.seed, self.epoch, int(i)])
            s = augment(s, rng, self.augment_cfg)
        s["index"] = int(i)
        return s

    def missing(self) -> list[int]:
        """The samples to build: not in the cache, or stored from files that have changed since."""
        return [i for i in range(len(self)) if not self.path(i).is_file() or self._stale(i)]

    def _stale(self, i: int) -> bool:
        try:
            return not self._is_current(i, stored_stamp(self.path(i)))
        except (OSError, ValueError, KeyError, EOFError):
            return True

    def _is_current(self, i: int, stored: str | None) -> bool:
        """Whether a cached sample's stamp matches its files in the dataroot now (a file of an
        older cache, without a stamp, is trusted). The files are hashed again only when their
        size, modification time or inode has changed: hashing them costs about a fifth of a
        cached read, and a training run reads every sample every epoch."""
        if stored is None:
            return True
        files = source_files(self.reader, self.tokens[i])
        sig = tuple((st.st_size, st.st_mtime_ns, st.st_ino) for st in (f.stat() for f in files))
        known = self._stamps.get(i)
        if known is None or known[0] != sig:
            known = self._stamps[i] = (sig, source_stamp(self.reader, self.tokens[i]))
        return stored == known[1]


class Collate:
    """Samples -> (network inputs {name: tensor}, loss targets {name: tensor}, meta).

    Runs inside the DataLoader workers; keeps a per-worker frustum cache (indices are
    recomputed only for calibrations not seen recently, e.g. a mirrored rig)."""

    def __init__(self, config: ModelConfig, line_width_m: float | None = None):
        self.config = config
        self.line_width_m = float(config.line_width_m if line_width_m is None else line_width_m)
        self._cache = None

    def __call__(self, samples: list[dict]):
        if self._cache is None:
            self._cache = FrustumCache(self.config, maxsize=64)
        # the source image size makes the public frustum the authors' arithmetic exactly; a
        # mirrored sample's intrinsics are no longer a plain scaling of it (then left out)
        arrays = network_inputs([(s["image"], s["K"], s["cam_to_ego"], s["points"],
                                  *([s["source_size"]] if s.get("source_size") is not None else []))
                                 for s in samples], self.config, self._cache)
        gts: list[GTRasters] = [rasterize(s["elements"], self.config.grid, self.line_width_m) for s in samples]
        targets = network_targets(gts, [s["depth_target"] for s in samples])
        meta = {"tokens": [s["token"] for s in samples], "index": [s["index"] for s in samples],
                "gt_semantic": np.stack([g.semantic for g in gts])}
        return to_tensors(arrays), targets, meta


#: how DataLoader workers start: from a clean server process, not a fork of the trainer.
#: A fork copies the parent's locks as its other threads held them at that instant (the
#: OpenMP pool, onnxruntime's, a logger's); a worker forked while one was held waits for it
#: for ever, and the training with it (seen in the test suite, which runs many models in one
#: process before a training test).
WORKER_CONTEXT = "forkserver"


class _WorkerInit:
    """A DataLoader worker's set-up: one thread, its own seeds (a class, not a closure, so
    that it pickles into a worker that does not share the parent's memory)."""

    def __init__(self, base_seed: int):
        self.base_seed = int(base_seed)

    def __call__(self, worker_id: int) -> None:
        torch.set_num_threads(1)
        one_thread_numpy_blas()  # the sample's (N, 3) x (3, 3) products gain nothing from BLAS threads
        s = (self.base_seed + 7919 * (worker_id + 1)) % (2 ** 32)
        np.random.seed(s)
        random.seed(s)
        torch.manual_seed(s)


def epoch_order(n: int, seed: int, epoch: int, shuffle: bool = True) -> np.ndarray:
    """The sample order of one epoch (a pure function of seed and epoch)."""
    if not shuffle:
        return np.arange(n)
    return np.random.default_rng([int(seed), int(epoch), 1]).permutation(n)


def make_loader(dataset: MapDataset, batch_size: int, epoch: int, shuffle: bool, workers: int,
                seed: int = 0, skip_batches: int = 0, drop_last: bool = False, shard=None) -> DataLoader:
    """A DataLoader over one epoch in a fixed order, optionally skipping the first batches
    (to resume mid-epoch). ``shard`` (``distributed.DistInfo``) gives this rank's part of
    every global batch of ``batch_size`` instead (data-parallel training)."""
    dataset.set_epoch(epoch)
    order = epoch_order(len(dataset), seed, epoch, shuffle)
    if shard is not None and not shard.enabled:
        shard = None  # one process: the plain order
    kw: dict[str, Any] = {}
    if workers > 0:
        rank = shard.rank if shard is not None else 0
        kw = dict(num_workers=workers, worker_init_fn=_WorkerInit(seed + 1000 * epoch + 7919 * rank),
                  multiprocessing_context=WORKER_CONTEXT, prefetch_factor=2)
    if shard is not None:
        from .distributed import shard_batches

        return DataLoader(dataset, batch_sampler=shard_batches(order, batch_size, shard, skip_batches),
                          collate_fn=Collate(dataset.config), **kw)
    n_batches = len(order) // batch_size if drop_last else -(-len(order) // batch_size)
    order = order[: n_batches * batch_size] if drop_last else order
    order = order[skip_batches * batch_size:]
    return DataLoader(dataset, batch_size=batch_size, sampler=order.tolist(), collate_fn=Collate(dataset.config),
                      drop_last=False, **kw)


class _Builder(Dataset):
    def __init__(self, dataset: MapDataset, indices: list[int]):
        self.dataset, self.indices = dataset, indices

    def __len__(self) -> int:
        return len(self.indices)

    def __getitem__(self, k: int) -> int:
        i = self.indices[k]
        self.dataset.cached(i)
        return i


def build_cache(dataset: MapDataset, workers: int = 0, progress: bool = True) -> int:
    """Fill the on-disk cache of every missing sample (in ``workers`` processes); returns
    how many were built."""
    from tqdm import tqdm

    todo = dataset.missing()
    if not todo:
        return 0
    kw: dict[str, Any] = (dict(num_workers=workers, multiprocessing_context=WORKER_CONTEXT, worker_init_fn=_WorkerInit(0))
                          if workers > 0 else {})
    loader = DataLoader(_Builder(dataset, todo), batch_size=None, shuffle=False, **kw)
    for _ in tqdm(loader, total=len(todo), desc=f"cache {dataset.folder.name}", unit="sample", disable=not progress):
        pass
    return len(todo)
