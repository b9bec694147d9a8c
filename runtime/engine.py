"""The ONNX engine: one ``.onnx`` file in, head rasters out, no torch.

The model's whole configuration comes from the file's metadata (key
``superfusion.config``, a ``ModelConfig`` JSON, ``runtime.config.METADATA_KEY``), so any
exported preset or variant runs without code changes. Preprocessing is the training code path (``runtime.inputs``);
per-calibration pooling indices are cached (``runtime.frustum.FrustumCache``). The network
runs on one of the backends of ``runtime.backends`` (onnxruntime by default, OpenVINO).
"""
from __future__ import annotations

import hashlib
import os
import time
from pathlib import Path
from typing import Callable

import numpy as np

from .backends import BACKENDS, PRECISIONS, OpenVinoBackend, OrtBackend, read_openvino_model
from .config import METADATA_KEY, ModelConfig
from .errors import ModelError
from .frustum import FrustumCache
from .inputs import network_inputs
from .preprocess import network_image, one_thread_numpy_blas, points_in_ego
from .types import Frame


def file_sha256(path: str | Path) -> str:
    h = hashlib.sha256()
    with open(path, "rb") as f:
        for chunk in iter(lambda: f.read(1 << 20), b""):
            h.update(chunk)
    return h.hexdigest()


#: ``backend="auto"`` picks OpenVINO only when its semantic argmax agrees with
#: onnxruntime's on at least this share of the trial frames' BEV cells
AUTO_MIN_AGREEMENT = 0.99
#: the same for an int8 (QDQ) model, whose int8 kernels round differently in the two
#: runtimes: on the bundled model they agree on 99.2-99.4 % of the cells, each agrees with
#: the fp32 network on 98.6 %, and the held-out vector IoU of the two differs by 0.02
#: points (docs in bench/README.md), so the bar is the fp32-vs-int8 agreement, not 0.99
AUTO_MIN_AGREEMENT_INT8 = 0.98
#: the order ``auto`` prefers among the candidates that are exact enough: OpenVINO ran
#: 1.5-3.4x faster than onnxruntime on the same file in every measurement here; the
#: choice is by this rule, not by the trial's timings, so that it does not change from run
#: to run (a batch run resumed after a crash must write the same files)
AUTO_PREFERENCE = ("openvino-int8", "openvino-bf16", "openvino-fp32", "ort")


class Engine:
    """One SuperFusion model behind one interface (``prepare`` -> ``run`` -> ``infer``).

    backend: "ort" (onnxruntime, the default and the reference), "openvino" (the optional
    extra ``superfusion[openvino]``, ``runtime.backends``) or "auto": a short trial at load
    (``auto_trial_rounds`` interleaved passes over ``auto_frames`` - frames, or a function of
    the ModelConfig returning them - by default three seeded synthetic frames, the first
    pass a warm-up) that takes, in the order
    ``AUTO_PREFERENCE``, the first of OpenVINO bf16, OpenVINO fp32 and onnxruntime whose
    semantic argmax agrees with onnxruntime's on >= ``AUTO_MIN_AGREEMENT`` of the cells
    (an int8 model: OpenVINO's int8 kernels, >= ``AUTO_MIN_AGREEMENT_INT8``); onnxruntime
    when openvino is not installed. ``auto_trial`` records what it measured.
    precision: None / "fp32", or "bf16" (OpenVINO only).
    threads: intra-op threads (onnxruntime's results are identical for any count: the graph
    has no racy scatter). optimized_cache (onnxruntime): a path where it saves the
    optimised graph (loaded from there next time when it is newer than the model)."""

    def __init__(self, path: str | Path, threads: int = 1, graph_optimization: str = "all",
                 optimized_cache: str | Path | None = None, providers: list[str] | None = None,
                 backend: str = "ort", precision: str | None = None,
                 auto_frames: "list[Frame] | Callable[[ModelConfig], list[Frame] | None] | None" = None,
                 auto_trial_rounds: int = 3):
        path = Path(path)
        if backend not in BACKENDS:
            raise ModelError(f"backend: expected one of {', '.join(BACKENDS)}, got {backend!r}")
        if precision not in PRECISIONS:
            raise ModelError(f"precision: expected None, 'fp32' or 'bf16', got {precision!r}")
        if backend == "ort" and precision == "bf16":
            raise ModelError("precision: the ort backend runs fp32 only; bf16 needs backend='openvino'")
        if backend == "auto" and precision is not None:
            raise ModelError(f"precision: backend='auto' chooses the precision itself; got {precision!r}")
        if not path.is_file():
            raise ModelError(f"model: no such file {str(path)!r}")
        self.path = path
        self.sha256 = file_sha256(path)
        self.threads = int(threads)
        one_thread_numpy_blas()
        impl: OrtBackend | OpenVinoBackend
        if backend == "openvino":
            impl = OpenVinoBackend(path, threads, precision or "fp32")
        else:
            impl = OrtBackend(path, threads, graph_optimization, optimized_cache, providers)
        self.metadata: dict[str, str] = dict(impl.metadata)
        if METADATA_KEY not in self.metadata:
            raise ModelError(f"model {str(path)!r}: no '{METADATA_KEY}' metadata; export it with `superfusion export`")
        self.config = ModelConfig.from_metadata(self.metadata)
        missing = [n for n in ("semantic", "embedding", "direction") if n not in impl.output_names]
        if missing:
            raise ModelError(f"model {str(path)!r}: outputs {impl.output_names} lack {missing}")
        self.frustums = FrustumCache(self.config)
        self._impl = impl
        self.auto_trial: dict | None = None
        if backend == "auto":
            self.auto_trial = self._auto(auto_frames, auto_trial_rounds)

    @property
    def backend(self) -> str:
        """The backend running the model: "ort", "openvino-fp32", "openvino-bf16" or
        "openvino-int8" (an int8 model on OpenVINO)."""
        return self._impl.name

    @property
    def precision(self) -> str:
        return self._impl.precision

    @property
    def input_names(self) -> list[str]:
        return self._impl.input_names

    @property
    def output_names(self) -> list[str]:
        return self._impl.output_names

    def _auto(self, frames: "list[Frame] | Callable[[ModelConfig], list[Frame] | None] | None", rounds: int) -> dict:
        """Time and compare the candidates on the trial frames; switch to the chosen one."""
        ref = self._impl
        trial: dict = {"min_agreement": AUTO_MIN_AGREEMENT, "rounds": int(rounds), "candidates": {}, "skipped": {}}
        try:
            loaded = read_openvino_model(self.path, backend="auto")
        except ModelError as e:
            trial.update(chosen=ref.name, skipped={"openvino": str(e)})
            return trial
        candidates: list = []
        quantized = bool(loaded[2]["quantized"])
        bar = AUTO_MIN_AGREEMENT_INT8 if quantized else AUTO_MIN_AGREEMENT
        trial["min_agreement"] = bar
        if quantized:  # its QDQ nodes run as OpenVINO int8 kernels, the rest at the fp32 hint
            candidates.append(OpenVinoBackend(self.path, self.threads, "fp32", loaded=loaded))
        else:
            for precision in ("fp32", "bf16"):
                cand = OpenVinoBackend(self.path, self.threads, precision, loaded=loaded)
                if cand.precision_in_effect != precision:
                    trial["skipped"][cand.name] = f"this CPU runs it as {cand.precision_in_effect}"
                    continue
                candidates.append(cand)
        if not candidates:
            trial["chosen"] = ref.name
            return trial
        # frames, or a function of the configuration returning them (e.g. with its LiDAR sweeps)
        given: list[Frame] | None = frames(self.config) if callable(frames) else frames
        synthetic = not given
        feeds = [self.prepare(f) for f in (given or synthetic_frames(self.config, 3))]
        if synthetic:
            self.frustums = FrustumCache(self.config)  # drop the synthetic rigs
        backends = [ref, *candidates]
        ms: dict[str, list[float]] = {b.name: [] for b in backends}
        agree: dict[str, list[float]] = {b.name: [] for b in candidates}
        for r in range(max(2, int(rounds))):
            for feed in feeds:  # interleaved: every backend on the frame, then the next frame
                outs = {}
                for b in backends:
                    t0 = time.perf_counter()
                    outs[b.name] = b.run(feed)
                    if r > 0:  # the first pass warms up
                        ms[b.name].append((time.perf_counter() - t0) * 1e3)
                if r == 0:
                    a = outs[ref.name]["semantic"].argmax(1)
                    for b in candidates:
                        agree[b.name].append(float((outs[b.name]["semantic"].argmax(1) == a).mean()))
        for b in backends:
            trial["candidates"][b.name] = {"median_ms": float(np.median(ms[b.name])),
                                           "argmax_agreement": float(np.mean(agree[b.name])) if b is not ref else 1.0}
        ok = [b for b in backends if trial["candidates"][b.name]["argmax_agreement"] >= bar]
        chosen = min(ok, key=lambda b: AUTO_PREFERENCE.index(b.name))
        trial.update(chosen=chosen.name, frames=len(feeds), synthetic_frames=synthetic)
        self._impl = chosen
        return trial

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
        return self._impl.run(inputs)

    def infer(self, frame: Frame, prepared: tuple[dict[str, np.ndarray], dict[str, float]] | None = None
              ) -> tuple[dict[str, np.ndarray], dict[str, float]]:
        """Per-frame head outputs (batch dimension removed) and timings in ms. ``prepared``:
        this frame's ``prepare`` output made beforehand (e.g. by a thread reading ahead) and
        the timings of that work, which are passed on instead of preparing again."""
        if prepared is None:
            t0 = time.perf_counter()
            inputs = self.prepare(frame)
            timings = {"preprocess": (time.perf_counter() - t0) * 1e3}
        else:
            inputs, timings = prepared
        t1 = time.perf_counter()
        out = self.run(inputs)
        return {k: v[0] for k, v in out.items()}, {**timings, "inference": (time.perf_counter() - t1) * 1e3}

    def warmup(self, runs: int = 2) -> None:
        """Run a synthetic frame so the first request does not pay for allocation."""
        w, h = self.config.image_size
        frame = _synthetic_frame(w, h, np.zeros((h, w, 3), np.uint8), np.random.default_rng(0))
        for _ in range(runs):
            self.infer(frame)
        self.frustums = FrustumCache(self.config)  # drop the synthetic rig


def _synthetic_frame(w: int, h: int, image: np.ndarray, rng: np.random.Generator, points: int = 2000) -> Frame:
    """A frame at the network's input size from a camera 1.5 m up, with ``points`` LiDAR
    returns spread over 0-60 m on the ground (ego frame)."""
    from .geometry import CAM_AXES, make_transform
    from .types import Calibration

    K = np.array([[w * 0.8, 0, w / 2], [0, w * 0.8, h / 2], [0, 0, 1]])
    cam = make_transform(CAM_AXES, [1.5, 0, 1.5])
    pts = np.c_[rng.uniform(0, 60, (points, 1)), rng.uniform(-15, 15, (points, 1)), rng.uniform(0, 0.3, (points, 1)),
                rng.uniform(0, 1, (points, 1)), np.zeros((points, 1))]
    return Frame(image, pts.astype(np.float32), Calibration(K, cam, np.eye(4), (w, h)), points_frame="ego")


def synthetic_frames(config: ModelConfig, n: int = 3, seed: int = 0) -> list[Frame]:
    """``n`` seeded frames with textured images (smoothed noise) and scattered points, for
    comparing backends when no recorded frame is at hand."""
    import cv2

    w, h = config.image_size
    rng = np.random.default_rng(seed)
    out = []
    for _ in range(n):
        noise = rng.uniform(0, 255, (h // 8 + 1, w // 8 + 1, 3)).astype(np.float32)
        image = cv2.resize(noise, (w, h), interpolation=cv2.INTER_CUBIC)
        image = np.clip(image + rng.normal(0, 12, image.shape), 0, 255).astype(np.uint8)
        out.append(_synthetic_frame(w, h, image, rng, points=int(rng.integers(2000, 6000))))
    return out


def split_backend(spec: str) -> tuple[str, str | None]:
    """A backend as the command line names it ("auto", "ort", "openvino", "openvino-bf16")
    -> ``Engine``'s (backend, precision)."""
    backend, _, precision = spec.partition("-")
    return backend, precision or None


def default_threads() -> int:
    return max(1, min(4, os.cpu_count() or 1))
