"""The app as uvicorn builds it in each worker process (settings from the environment,
which ``superfusion serve`` sets from its flags)."""
from __future__ import annotations

import logging
import os
import time
import urllib.error
import urllib.request

from superfusion.postprocess.pipeline import MapPipeline

from .app import create_app
from .settings import Settings


def service_engine(path: str, threads: int, backend: str, backend_cache: str | None = None):
    """The service's engine: ``backend`` as the command line names it; ``auto``'s trial runs
    on the viewer's bundled example frame (a real frame, not noise), and its choice is kept
    in ``backend_cache`` (``runtime.engine.backend_cache_dir``: a folder, "off", or None for
    the default)."""
    from superfusion.runtime.engine import Engine, backend_cache_dir

    from .viewer import example_frame

    auto = backend == "auto"
    return Engine(path, threads=threads, backend=backend,
                  auto_frames=(lambda config: [example_frame()]) if auto else None,
                  auto_cache=backend_cache_dir(backend_cache) if auto else None)


#: what ``GET /v1/model`` says of ``auto``'s choice (not the cache file's path on the server)
CHOICE_KEYS = ("chosen", "from_cache", "candidates", "skipped", "min_agreement", "frames", "synthetic_frames",
               "cpu", "measured_at")


def model_info(engine, model_path: str) -> dict:
    """``GET /v1/model``'s body: the file's name (not its absolute path on the server), its
    sha256, the backend running it and its ONNX metadata; ``backend_choice``: with
    ``--backend auto``, what was chosen and why (the median ms and argmax agreement of each
    candidate), whether from the cache and whether it is cached; else null."""
    trial = engine.auto_trial
    choice = None if trial is None else {**{k: trial[k] for k in CHOICE_KEYS if k in trial},
                                         "cached": bool(trial.get("cache_file"))}
    return {"model": os.path.basename(model_path), "sha256": engine.sha256, "backend": engine.backend,
            "backend_choice": choice, "metadata": public_metadata(engine.metadata)}


def _is_absolute_path(s: str) -> bool:
    return s.startswith(("/", "~", "\\\\")) or (len(s) > 2 and s[0].isalpha() and s[1] == ":" and s[2] in "\\/")


def _relative(value):
    """``value`` with every absolute path in it (a string, also inside lists and dicts)
    replaced by its last component."""
    if isinstance(value, str) and _is_absolute_path(value):
        return value.replace("\\", "/").rstrip("/").rsplit("/", 1)[-1]
    if isinstance(value, dict):
        return {k: _relative(v) for k, v in value.items()}
    if isinstance(value, list):
        return [_relative(v) for v in value]
    return value


def public_metadata(metadata: dict[str, str]) -> dict[str, str]:
    """The model's ONNX metadata as ``GET /v1/model`` shows it: absolute paths of the
    machine that trained or exported it (its dataroot, ...) keep only their last
    component (``/data/nuscenes/trainval`` -> ``trainval``); relative ones (``runs/...``)
    stay. Values that are JSON are rewritten only where a path changed."""
    import json

    out = {}
    for key, text in metadata.items():
        try:
            value = json.loads(text)
        except (TypeError, ValueError):
            out[key] = _relative(text)
            continue
        cleaned = _relative(value)
        out[key] = text if cleaned == value else json.dumps(cleaned, sort_keys=True)
    return out


def app_from_env():
    """uvicorn factory: ``uvicorn --factory superfusion.service.main:app_from_env``."""
    import cv2

    cv2.setNumThreads(1)  # requests run side by side; each vectorises on one core
    settings = Settings.from_env()
    holder = {}

    def load() -> MapPipeline:
        engine = service_engine(settings.model_path, settings.threads, settings.backend, settings.backend_cache)
        if engine.auto_trial is not None:  # (uvicorn's logger: shown at its --log-level)
            from superfusion.runtime.engine import describe_auto

            logging.getLogger("uvicorn.error").info(describe_auto(engine.auto_trial))
        engine.warmup()
        holder["engine"] = engine
        return MapPipeline(engine)

    def info() -> dict:
        e = holder.get("engine")
        return {} if e is None else model_info(e, settings.model_path)

    return create_app(load, settings, model_info=info)


def wait_until_ready(base_url: str, timeout_s: float = 120.0, poll_s: float = 0.2) -> bool:
    """Poll ``GET {base_url}/readyz`` (a server started with ``superfusion serve``) until
    it answers 200 (True) or ``timeout_s`` has passed (False)."""
    deadline = time.monotonic() + timeout_s
    while True:
        try:
            with urllib.request.urlopen(f"{base_url}/readyz", timeout=2) as r:
                if r.status == 200:
                    return True
        except (urllib.error.URLError, OSError):
            pass  # not listening yet, or 503 while the model loads
        if time.monotonic() >= deadline:
            return False
        time.sleep(poll_s)
