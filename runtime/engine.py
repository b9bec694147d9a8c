"""The ONNX engine: one ``.onnx`` file in, head rasters out, no torch.

The model's whole configuration comes from the file's metadata (key
``superfusion.config``, a ``ModelConfig`` JSON, ``runtime.config.METADATA_KEY``), so any
exported preset or variant runs without code changes. Preprocessing is the training code path (``runtime.inputs``);
per-calibration pooling indices are cached (``runtime.frustum.FrustumCache``).
"""
from __future__ import annotations

import hashlib
import os
import time
from pathlib import Path

import numpy as np

from .config import METADATA_KEY, ModelConfig
from .errors import ModelError
from .frustum import FrustumCache
from .inputs import network_inputs
from .preprocess import network_image, points_in_ego
from .types import Frame


def file_sha256(path: str | Path) -> str:
    h = hashlib.sha256()
    with open(path, "rb") as f:
        for chunk in iter(lambda: f.read(1 << 20), b""):
            h.update(chunk)
    return h.hexdigest()


class Engine:
    """An onnxruntime session for one SuperFusion model.

    threads: intra-op threads (results are identical for any count: the graph has no
    racy scatter). optimized_cache: a path where onnxruntime saves the optimised graph
    (loaded from there next time when it is newer than the model)."""

    def __init__(self, path: str | Path, threads: int = 1, graph_optimization: str = "all",
                 optimized_cache: str | Path | None = None, providers: list[str] | None = None):
        import onnxruntime as ort

        path = Path(path)
        if not path.is_file():
            raise ModelError(f"model: no such file {str(path)!r}")
        self.path = path
        self.sha256 = file_sha256(path)
        levels = {"none": ort.GraphOptimizationLevel.ORT_DISABLE_ALL,
                  "basic": ort.GraphOptimizationLevel.ORT_ENABLE_BASIC,
                  "extended": ort.GraphOptimizationLevel.ORT_ENABLE_EXTENDED,
                  "all": ort.GraphOptimizationLevel.ORT_ENABLE_ALL}
        if graph_optimization not in levels:
            raise ModelError(f"graph_optimization: expected one of {sorted(levels)}, got {graph_optimization!r}")
        so = ort.SessionOptions()
        so.intra_op_num_threads = int(threads)
        so.inter_op_num_threads = 1
        so.execution_mode = ort.ExecutionMode.ORT_SEQUENTIAL
        so.graph_optimization_level = levels[graph_optimization]
        # point and frustum counts vary per frame: memory patterns would grow without bound
        so.enable_mem_pattern = False
        load_from = str(path)
        if optimized_cache is not None:
            cache = Path(optimized_cache)
            if cache.is_file() and cache.stat().st_mtime >= path.stat().st_mtime:
                load_from = str(cache)
                so.graph_optimization_level = ort.GraphOptimizationLevel.ORT_DISABLE_ALL
            else:
                cache.parent.mkdir(parents=True, exist_ok=True)
                so.optimized_model_filepath = str(cache)
        try:
            self.session = ort.InferenceSession(load_from, so, providers=providers or ["CPUExecutionProvider"])
        except Exception as e:
            raise ModelError(f"model {str(path)!r}: onnxruntime cannot load it ({e})") from None
        # (an optimised model saved by onnxruntime keeps the custom metadata)
        self.metadata: dict[str, str] = dict(self.session.get_modelmeta().custom_metadata_map)
        if METADATA_KEY not in self.metadata:
            raise ModelError(f"model {str(path)!r}: no '{METADATA_KEY}' metadata; export it with `superfusion export`")
        self.config = ModelConfig.from_metadata(self.metadata)
        self.input_names = [i.name for i in self.session.get_inputs()]
        self.output_names = [o.name for o in self.session.get_outputs()]
        missing = [n for n in ("semantic", "embedding", "direction") if n not in self.output_names]
        if missing:
            raise ModelError(f"model {str(path)!r}: outputs {self.output_names} lack {missing}")
        self.threads = int(threads)
        self.frustums = FrustumCache(self.config)

    @property
    def grid(self):
        return self.config.grid

    @property
    def sweeps(self) -> int:
        """Previous LiDAR sweeps the model expects besides the key frame."""
        return max(0, int(self.config.lidar_sweeps) - 1)

    def prepare(self, frame: Frame) -> dict[str, np.ndarray]:
        """The ONNX inputs of a frame (resize, intrinsics, sparse depth, pillars, frustum)."""
        frame.validate()
        image, K = network_image(frame.image, frame.calibration.intrinsics, self.config.image_size,
                                 self.config.image_crop)
        arrays = network_inputs([(image, K, frame.calibration.cam_to_ego, points_in_ego(frame))],
                                self.config, self.frustums)
        return {k: v for k, v in arrays.items() if k in self.input_names}

    def run(self, inputs: dict[str, np.ndarray]) -> dict[str, np.ndarray]:
        """Raw session run: batched outputs by name."""
        outs = self.session.run(self.output_names, inputs)
        return {name: np.asarray(v) for name, v in zip(self.output_names, outs)}

    def infer(self, frame: Frame) -> tuple[dict[str, np.ndarray], dict[str, float]]:
        """Per-frame head outputs (batch dimension removed) and timings in ms."""
        t0 = time.perf_counter()
        inputs = self.prepare(frame)
        t1 = time.perf_counter()
        out = self.run(inputs)
        t2 = time.perf_counter()
        return {k: v[0] for k, v in out.items()}, {"preprocess": (t1 - t0) * 1e3, "inference": (t2 - t1) * 1e3}

    def warmup(self, runs: int = 2) -> None:
        """Run a synthetic frame so the first request does not pay for allocation."""
        from .geometry import CAM_AXES, make_transform
        from .types import Calibration

        w, h = self.config.image_size
        K = np.array([[w * 0.8, 0, w / 2], [0, w * 0.8, h / 2], [0, 0, 1]])
        cam = make_transform(CAM_AXES, [1.5, 0, 1.5])
        rng = np.random.default_rng(0)
        pts = np.c_[rng.uniform(0, 60, (2000, 1)), rng.uniform(-15, 15, (2000, 1)), np.zeros((2000, 3))]
        frame = Frame(np.zeros((h, w, 3), np.uint8), pts.astype(np.float32), Calibration(K, cam, np.eye(4), (w, h)),
                      points_frame="ego")
        for _ in range(runs):
            self.infer(frame)
        self.frustums = FrustumCache(self.config)  # drop the synthetic rig


def default_threads() -> int:
    return max(1, min(4, os.cpu_count() or 1))
