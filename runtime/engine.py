"""The ONNX engine: one ``.onnx`` file in, head rasters out, no torch.

The model's whole configuration comes from the file's metadata (key
``superfusion.config``, a ``ModelConfig`` JSON, ``runtime.config.METADATA_KEY``), so any
exported preset or variant runs without code changes. Preprocessing is the training code path (``runtime.inputs``);
per-calibration pooling indices are cached (``runtime.frustum.FrustumCache``). The network
runs on one of the backends that ``runtime.registry`` names (onnxruntime by default, OpenVINO).

``backend="auto"``: the model is loaded on onnxruntime, then ``choose_backend`` runs the
trial (the fastest backend whose semantic argmax agrees with onnxruntime's on the trial
frames, ``runtime.registry``'s rule) and the engine switches to its choice; that choice is
kept with its timings in a small
JSON file per model and machine (``auto_cache``: a folder, ``backend_cache_dir`` names the
user's), so that a second load skips the trial: the file's name hashes the model file's
sha256, the CPU's model name, the onnxruntime and openvino versions, the thread count and
the rule (``auto_cache_key``); it is written atomically, and one that cannot be read or
does not match is ignored (one log line) and measured again.
"""
from __future__ import annotations

import contextlib
import hashlib
import json
import logging
import os
import platform
import time
from pathlib import Path
from typing import Callable, Iterator

import numpy as np

from . import kernels, public, registry
from .backends import Backend, read_openvino_model
from .config import METADATA_KEY, ModelConfig
from .errors import InputError, ModelError
from .files import write_atomic
from .frustum import FrustumCache
from .inputs import network_inputs
from .preprocess import camera_inputs, network_image, one_thread_numpy_blas, points_in_ego
from .types import Frame


def file_sha256(path: str | Path) -> str:
    h = hashlib.sha256()
    with open(path, "rb") as f:
        for chunk in iter(lambda: f.read(1 << 20), b""):
            h.update(chunk)
    return h.hexdigest()


#: ``backend="auto"`` picks another backend only when its semantic argmax agrees with
#: onnxruntime's on at least this share of the trial frames' BEV cells; an int8 (QDQ) model:
#: ``AUTO_MIN_AGREEMENT_INT8`` (``runtime.registry.MIN_AGREEMENT`` says why)
AUTO_MIN_AGREEMENT = registry.MIN_AGREEMENT["fp32"]
AUTO_MIN_AGREEMENT_INT8 = registry.MIN_AGREEMENT["int8"]
#: the order in which ``auto`` breaks a tie between candidates with the same median time
#: (it takes the fastest candidate that agrees: ``choose_auto``): openvino-int8,
#: openvino-bf16, openvino-fp32, ort (each ``BackendSpec.auto`` rank)
AUTO_PREFERENCE = registry.auto_preference()
#: the precisions ``Engine`` accepts (None: the backend's own)
ENGINE_PRECISIONS = (None, "fp32", "bf16")
#: ``auto`` times each candidate that agrees on at least this many runs (more passes over
#: the trial frames when there are few of them: the service's trial has one frame)
AUTO_MIN_TIMED_RUNS = 5
#: the environment variable naming the folder where ``auto`` keeps its choices ("off": none)
CACHE_ENV = "SUPERFUSION_CACHE_DIR"
#: changes when what a cached choice holds, or how it is made, changes (part of the key)
AUTO_CACHE_FORMAT = 1

log = logging.getLogger(__name__)


class Engine:
    """One SuperFusion model behind one interface (``prepare`` -> ``run`` -> ``infer``).

    backend: "ort" (onnxruntime, the default and the reference), "openvino" (the optional
    extra ``superfusion[openvino]``) at ``precision``, any other ``runtime.registry``
    name ("openvino-bf16", ...), or "auto": the model is loaded on onnxruntime, then a
    short trial (``choose_backend``: ``auto_trial_rounds`` interleaved passes over
    ``auto_frames`` - frames, or a function of the ModelConfig returning them - by default
    three seeded synthetic frames; the first pass warms up and measures the agreement; at
    least ``AUTO_MIN_TIMED_RUNS`` timed runs per candidate, ``auto_timed_passes``) takes
    the FASTEST (lowest median time per frame; ties by ``AUTO_PREFERENCE``) of onnxruntime,
    OpenVINO fp32 and OpenVINO bf16 whose semantic argmax agrees with onnxruntime's on >=
    ``AUTO_MIN_AGREEMENT`` of the cells (an int8 model: OpenVINO's int8 kernels, >=
    ``AUTO_MIN_AGREEMENT_INT8``); onnxruntime when openvino is not installed. Only the
    candidates that agree are timed. ``auto_trial`` records what it measured and chose,
    ``from_cache`` whether it was read from ``auto_cache`` (a folder; None: no cache),
    where a choice is kept per model file, CPU, runtime versions and thread count (module
    docstring) and read back on the next load instead of running the trial again.
    precision: None / "fp32", or "bf16" (OpenVINO only).
    threads: intra-op threads (onnxruntime's results are identical for any count: the graph
    has no racy scatter). optimized_cache (onnxruntime): a path where it saves the
    optimised graph (loaded from there next time when it is newer than the model)."""

    def __init__(self, path: str | Path, threads: int = 1, graph_optimization: str = "all",
                 optimized_cache: str | Path | None = None, providers: list[str] | None = None,
                 backend: str = "ort", precision: str | None = None,
                 auto_frames: "list[Frame] | Callable[[ModelConfig], list[Frame] | None] | None" = None,
                 auto_trial_rounds: int = 3, auto_cache: str | Path | None = None):
        path = Path(path)
        name = resolve_backend(backend, precision)
        if not path.is_file():
            raise ModelError(f"model: no such file {str(path)!r}")
        self.path = path
        self.sha256 = file_sha256(path)
        self.threads = int(threads)
        one_thread_numpy_blas()
        self.auto_trial: dict | None = None
        # what onnxruntime takes (registry.create passes each backend its own)
        options = {"graph_optimization": graph_optimization, "optimized_cache": optimized_cache,
                   "providers": providers}
        if name != "auto":
            self._use(registry.create(name, path, self.threads, **options))
            return
        self._load_auto(options, auto_frames, auto_trial_rounds, auto_cache)
        log.info(describe_auto(self.auto_trial or {}))

    def _load_auto(self, options: dict, frames, rounds: int, auto_cache: str | Path | None) -> None:
        """``backend="auto"``: the choice kept in ``auto_cache`` for this model, CPU and
        runtimes, else the model on the reference backend and ``choose_backend``'s trial
        (written back to the cache)."""
        cache_file = key = None
        if auto_cache is not None and str(auto_cache) != "off":  # "off": as --backend-cache
            key = auto_cache_key(self.sha256, self.threads, options["graph_optimization"], options["providers"])
            cache_file = Path(auto_cache) / auto_cache_name(key)
        # one process measures, the others (serve / predict workers starting together) wait
        # for its choice instead of timing the backends against each other on the same cores
        with _locked(cache_file):
            cached = read_auto_cache(cache_file, key) if cache_file is not None and key is not None else None
            impl = self._cached_backend(cached["chosen"], options) if cached else None
            if cached is not None and impl is not None:
                self._use(impl)
                self.auto_trial = {**cached, "from_cache": True, "cache_file": str(cache_file)}
                return
            self._use(registry.create(registry.reference().name, self.path, self.threads, **options))
            trial, self._impl = choose_backend(self, frames, rounds)
            # (nothing to keep where there was nothing to measure: openvino missing)
            written = (cache_file is not None and key is not None and bool(trial["candidates"])
                       and write_auto_cache(cache_file, key, trial))
            self.auto_trial = {**trial, "from_cache": False, "cache_file": str(cache_file) if written else None}

    def _use(self, impl: Backend) -> None:
        """Run the model on ``impl``: its configuration from the file's metadata, checked."""
        path = self.path
        self.metadata: dict[str, str] = dict(impl.metadata)
        if METADATA_KEY not in self.metadata:
            raise ModelError(f"model {str(path)!r}: no '{METADATA_KEY}' metadata; export it with `superfusion export`")
        self.config = ModelConfig.from_metadata(self.metadata)
        missing = [n for n in ("semantic", "embedding", "direction") if n not in impl.output_names]
        if missing:
            raise ModelError(f"model {str(path)!r}: outputs {impl.output_names} lack {missing}")
        self.frustums = FrustumCache(self.config)
        self._impl = impl

    def _cached_backend(self, name: str, options: dict) -> Backend | None:
        """The backend a cached ``auto`` choice names, or None (logged) where it cannot be
        built as it was measured (then the trial runs again)."""
        try:
            b = registry.create(name, self.path, self.threads, **options)
        except (ModelError, InputError) as e:  # (InputError: MissingExtraError, an extra gone since)
            log.warning("backend auto: the cached choice %s cannot be loaded (%s); measuring again", name, e)
            return None
        if b.name != name or b.precision_in_effect != b.precision:
            log.warning("backend auto: the cached choice %s loads as %s (%s); measuring again", name, b.name,
                        b.precision_in_effect)
            return None
        return b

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

    @property
    def grid(self):
        return self.config.grid

    @property
    def frame_options(self) -> dict:
        """What a reader's ``frame`` call needs for this model's frames (the public
        preprocessing reads the LiDAR and the calibration as the authors' loader does)."""
        return public.reader_options(self.config)

    @property
    def sweeps(self) -> int:
        """Previous LiDAR sweeps the model expects besides the key frame."""
        return max(0, int(self.config.lidar_sweeps) - 1)

    def prepare(self, frame: Frame) -> dict[str, np.ndarray]:
        """The ONNX inputs of a frame (resize, intrinsics, sparse depth, pillars, frustum)."""
        frame.validate()
        image, K = network_image(frame.image, frame.calibration.intrinsics, self.config.image_size,
                                 self.config.image_crop, self.config.preprocessing)
        source_size = (frame.image.shape[1], frame.image.shape[0])  # the public frustum: their arithmetic exactly
        arrays = network_inputs([(image, K, frame.calibration.cam_to_ego, points_in_ego(frame), source_size)],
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


def resolve_backend(backend: str, precision: str | None = None) -> str:
    """``Engine``'s (backend, precision) -> a ``runtime.registry`` name, or "auto".
    backend: "auto", a registry name, or "openvino" (at ``precision``, fp32 by default:
    "openvino-fp32" / "openvino-bf16"); ``precision`` None, "fp32" or "bf16", which a
    registry name must run at; a ModelError naming the bad value otherwise."""
    names = ("ort", "openvino", "auto", *(n for n in registry.BACKENDS if n != "ort"))
    if backend not in names:
        raise ModelError(f"backend: expected one of {', '.join(names)}, got {backend!r}")
    if precision not in ENGINE_PRECISIONS:
        raise ModelError(f"precision: expected None, 'fp32' or 'bf16', got {precision!r}")
    if backend == "auto":
        if precision is not None:
            raise ModelError(f"precision: backend='auto' chooses the precision itself; got {precision!r}")
        return "auto"
    if backend == "openvino":
        return f"openvino-{precision or 'fp32'}"
    spec = registry.BACKENDS[backend]
    if precision is not None and precision != spec.precision:
        at = [n for n, s in registry.BACKENDS.items() if s.precision == precision]
        raise ModelError(f"precision: the {backend} backend runs {spec.precision} only; {precision} runs on "
                         f"{', '.join(at)}")
    return backend


def choose_backend(engine: Engine, frames: "list[Frame] | Callable[[ModelConfig], list[Frame] | None] | None" = None,
                   rounds: int = 3) -> tuple[dict, Backend]:
    """``auto``'s trial on a loaded ``engine`` (running on the reference, onnxruntime):
    (what it measured and chose, the chosen backend); the engine itself is not switched.

    The candidates are the registry's for the file's kind (``registry.auto_candidates``:
    OpenVINO reads the graph and says whether it holds int8 QDQ nodes; one that runs at
    another precision than asked on this CPU is skipped). Each runs the trial frames once
    beside onnxruntime (a warm-up pass that also gives the semantic argmax agreement);
    those agreeing on >= the kind's ``registry.MIN_AGREEMENT`` are timed over
    ``auto_timed_passes`` interleaved passes, and ``choose_auto`` takes the fastest.
    ``frames``: the trial frames, or a function of the configuration returning them
    (None / empty: three seeded synthetic frames, whose rigs are then dropped from the
    engine's frustum cache)."""
    ref = engine._impl
    trial: dict = {"min_agreement": AUTO_MIN_AGREEMENT, "rounds": int(rounds), "candidates": {}, "skipped": {}}
    float_kind = registry.auto_candidates(quantized=False)
    try:  # (every candidate is an OpenVINO one: its reading of the file tells the kind)
        for spec in float_kind:
            registry.require(spec.name)
        loaded = read_openvino_model(engine.path)
    except (ModelError, InputError) as e:  # (InputError: MissingExtraError)
        trial.update(chosen=ref.name, skipped={"openvino": str(e)})
        return trial, ref
    quantized = bool(loaded[2]["quantized"])
    bar = AUTO_MIN_AGREEMENT_INT8 if quantized else AUTO_MIN_AGREEMENT
    trial["min_agreement"] = bar
    candidates: list[Backend] = []
    for spec in registry.auto_candidates(quantized):
        cand = registry.create(spec.name, engine.path, engine.threads, loaded=loaded)
        if cand.precision_in_effect != cand.precision:
            trial["skipped"][cand.name] = f"this CPU runs it as {cand.precision_in_effect}"
            continue
        candidates.append(cand)
    if not candidates:
        trial["chosen"] = ref.name
        return trial, ref
    # frames, or a function of the configuration returning them (e.g. with its LiDAR sweeps)
    given: list[Frame] | None = frames(engine.config) if callable(frames) else frames
    synthetic = not given
    feeds = [engine.prepare(f) for f in (given or synthetic_frames(engine.config, 3))]
    if synthetic:
        engine.frustums = FrustumCache(engine.config)  # drop the synthetic rigs
    backends = [ref, *candidates]
    trial.update(frames=len(feeds), synthetic_frames=synthetic, cpu=cpu_model(),
                 measured_at=time.strftime("%Y-%m-%dT%H:%M:%S%z"))
    agree: dict[str, list[float]] = {b.name: [] for b in candidates}
    for feed in feeds:  # warm-up pass, which also gives the agreement
        a = _timed_run(ref, feed)[0]["semantic"].argmax(1)
        for b in candidates:
            agree[b.name].append(float((_timed_run(b, feed)[0]["semantic"].argmax(1) == a).mean()))
    agreement = {ref.name: 1.0, **{n: float(np.mean(v)) for n, v in agree.items()}}
    timed = [b for b in backends if agreement[b.name] >= bar]
    ms: dict[str, list[float]] = {b.name: [] for b in timed}
    if len(timed) > 1:  # (one that agrees: nothing to choose between)
        step = 0
        for _ in range(auto_timed_passes(rounds, len(feeds))):
            for feed in feeds:  # interleaved, each frame on every candidate, in turns
                for b in (timed if step % 2 == 0 else timed[::-1]):
                    ms[b.name].append(_timed_run(b, feed)[1])
                step += 1
    for b in backends:
        trial["candidates"][b.name] = {"median_ms": float(np.median(ms[b.name])) if ms.get(b.name) else None,
                                       "argmax_agreement": agreement[b.name]}
    trial["chosen"] = choose_auto(trial["candidates"], bar)
    return trial, next(b for b in backends if b.name == trial["chosen"])


def warm_kernels() -> None:
    """Compile (or load from numba's cache) every ``runtime.kernels`` kernel for the types
    the pipeline passes, by preprocessing one synthetic frame; a no-op without numba. (It
    lives here, beside the synthetic frames, so that ``runtime.kernels``, which the
    preprocessing imports, imports none of the preprocessing.)"""
    if not kernels.available():
        return
    from .config import preset

    config = preset("tiny")
    frame = synthetic_frames(config, 1)[0]
    image, K, _ = camera_inputs(frame, config.image_size, config.image_crop)
    pts = points_in_ego(frame)
    network_inputs([(image, K, frame.calibration.cam_to_ego, pts)], config)
    network_inputs([(image, K, frame.calibration.cam_to_ego, pts.astype(np.float64))], config)


def auto_timed_passes(rounds: int, frames: int) -> int:
    """How many timed passes over ``frames`` trial frames ``auto`` makes after its warm-up
    pass: ``rounds`` - 1 (at least 1), more where that gives fewer than
    ``AUTO_MIN_TIMED_RUNS`` runs per candidate."""
    return max(1, int(rounds) - 1, -(-AUTO_MIN_TIMED_RUNS // max(1, frames)))


def _timed_run(backend, feed: dict[str, np.ndarray]) -> tuple[dict[str, np.ndarray], float]:
    """One run of ``backend`` on ``feed``: (outputs, milliseconds) - the auto trial's clock."""
    t0 = time.perf_counter()
    out = backend.run(feed)
    return out, (time.perf_counter() - t0) * 1e3


def choose_auto(candidates: dict[str, dict], min_agreement: float) -> str:
    """The ``auto`` rule: of the candidates ({name: {"median_ms", "argmax_agreement"}}) whose
    argmax agreement with onnxruntime is >= ``min_agreement``, the one with the lowest
    median time (a tie: the first in ``AUTO_PREFERENCE``); "ort" when none has a time."""
    ok = [n for n, c in candidates.items() if c["argmax_agreement"] >= min_agreement and c["median_ms"] is not None]
    if not ok:
        return "ort"
    return min(ok, key=lambda n: (candidates[n]["median_ms"], AUTO_PREFERENCE.index(n)))


def describe_auto(trial: dict) -> str:
    """One line saying what ``auto`` chose and why: e.g. "backend auto: openvino-int8
    (median 412 ms) over ort (610 ms); measured on <cpu>; cached in <file>"."""
    cands = trial.get("candidates", {})
    chosen = trial.get("chosen", "ort")

    def ms(n):
        m = cands.get(n, {}).get("median_ms")
        return "" if m is None else f"median {m:.0f} ms" if n == chosen else f"{m:.0f} ms"

    bar = trial.get("min_agreement", AUTO_MIN_AGREEMENT)
    others = []
    for n, c in cands.items():
        if n == chosen:
            continue
        if c["argmax_agreement"] < bar:
            others.append(f"{n} (argmax agreement {100 * c['argmax_agreement']:.1f} % < {100 * bar:.0f} %)")
        else:
            others.append(f"{n} ({ms(n)})" if ms(n) else n)
    others += [f"{n} ({why})" for n, why in trial.get("skipped", {}).items()]
    line = f"backend auto: {chosen}" + (f" ({ms(chosen)})" if ms(chosen) else "")
    if others:
        line += " over " + ", ".join(others)
    if cands:
        n = trial.get("frames", 0)
        line += f"; measured on {trial.get('cpu') or cpu_model()} ({n} frame{'' if n == 1 else 's'}"
        line += ", synthetic)" if trial.get("synthetic_frames") else ")"
    if trial.get("from_cache"):
        line += f"; from the cache {trial.get('cache_file')} (measured {trial.get('measured_at', '?')})"
    elif trial.get("cache_file"):
        line += f"; cached in {trial['cache_file']}"
    else:
        line += "; not cached"
    return line


def backend_cache_dir(spec: str | Path | None = None) -> Path | None:
    """Where ``auto`` keeps its choices, as ``--backend-cache`` names it: a folder, "off"
    (None: no cache), or None / "" for the default: $SUPERFUSION_CACHE_DIR (which may say
    "off"), else $XDG_CACHE_HOME/superfusion, else ~/.cache/superfusion."""
    if spec is None or str(spec) == "":
        spec = os.environ.get(CACHE_ENV) or None
        if spec is None:
            xdg = os.environ.get("XDG_CACHE_HOME")
            return (Path(xdg) if xdg else Path.home() / ".cache") / "superfusion"
    if str(spec) == "off":
        return None
    return Path(spec).expanduser()


def cpu_model() -> str:
    """The CPU's model name (/proc/cpuinfo "model name"; elsewhere platform.processor())."""
    try:
        with open("/proc/cpuinfo", encoding="utf-8", errors="replace") as f:
            for line in f:
                if line.startswith("model name"):
                    return line.partition(":")[2].strip()
    except OSError:
        pass
    return platform.processor() or platform.machine() or "unknown"


def _package_version(name: str) -> str | None:
    from importlib import metadata

    for dist in (name, f"{name}-gpu"):
        try:
            return metadata.version(dist)
        except metadata.PackageNotFoundError:
            continue
    return None


def auto_cache_key(sha256: str, threads: int, graph_optimization: str = "all",
                   providers: list[str] | None = None) -> dict:
    """What an ``auto`` choice depends on: the model file, the CPU, the runtimes' versions,
    the thread count, onnxruntime's settings and the rule (thresholds, cache format)."""
    return {"format": AUTO_CACHE_FORMAT, "model_sha256": sha256, "cpu": cpu_model(),
            "onnxruntime": _package_version("onnxruntime"), "openvino": _package_version("openvino"),
            "threads": int(threads), "graph_optimization": graph_optimization,
            "providers": list(providers or ["CPUExecutionProvider"]),
            "min_agreement": [AUTO_MIN_AGREEMENT, AUTO_MIN_AGREEMENT_INT8]}


def auto_cache_name(key: dict) -> str:
    """The cache file's name for ``key``: backend-auto-<hash of the key>.json."""
    return f"backend-auto-{hashlib.sha256(json.dumps(key, sort_keys=True).encode()).hexdigest()[:24]}.json"


def read_auto_cache(path: Path, key: dict) -> dict | None:
    """The trial kept in ``path`` for ``key``, or None: no file (silently), or one that
    cannot be read, is not a choice, or was made for another key (one warning line)."""
    if not path.is_file():
        return None
    try:
        data = json.loads(path.read_text(encoding="utf-8"))
        if not isinstance(data, dict) or data.get("key") != key:
            raise ValueError("it was written for another model, CPU or runtime")
        trial = data["trial"]
        if (not isinstance(trial, dict) or trial.get("chosen") not in AUTO_PREFERENCE
                or not isinstance(trial.get("candidates"), dict) or trial["chosen"] not in trial["candidates"]):
            raise ValueError("it holds no backend choice")
        return trial
    except (OSError, ValueError, KeyError, TypeError) as e:  # (json errors are ValueErrors)
        log.warning("backend auto: ignoring the cache file %s (%s: %s); measuring again", path, type(e).__name__, e)
        return None


def write_auto_cache(path: Path, key: dict, trial: dict) -> bool:
    """Keep ``trial`` for ``key`` in ``path`` (atomically); False (one warning line) where
    it cannot be written."""
    try:
        write_atomic(path, json.dumps({"key": key, "trial": trial}, indent=1, sort_keys=True) + "\n", fsync=False)
    except OSError as e:
        log.warning("backend auto: cannot write the cache file %s (%s); the choice is not kept", path, e)
        return False
    return True


@contextlib.contextmanager
def _locked(path: Path | None) -> Iterator[None]:
    """An exclusive lock on ``path``'s lock file (``<path>.lock``) while the block runs;
    nothing where there is no path, no fcntl or no writable folder."""
    if path is None:
        yield
        return
    try:
        import fcntl

        path.parent.mkdir(parents=True, exist_ok=True)
        f = open(path.with_name(path.name + ".lock"), "a")
    except (ImportError, OSError):
        yield
        return
    with f:
        try:
            fcntl.flock(f, fcntl.LOCK_EX)
        except OSError:
            pass
        yield  # (closing the file releases the lock)


def default_threads() -> int:
    return max(1, min(4, os.cpu_count() or 1))
