"""Service settings, read in ONE place: ``Settings.from_env()`` (what uvicorn's worker
processes see; ``superfusion serve`` turns its flags into these variables). Limits and the
token have environment defaults even for a plain ``Settings()`` (tests pass values)."""
from __future__ import annotations

import os
from dataclasses import dataclass, field


def _env_int(name: str, default: int) -> int:
    v = os.environ.get(name)
    return int(v) if v not in (None, "") else default


@dataclass
class Settings:
    model_path: str = ""
    threads: int = 1                  # onnxruntime intra-op threads per inference
    backend: str = "auto"             # engine backend: auto, ort, openvino, openvino-bf16
    #: where auto keeps its choice: a folder, "off", or None: runtime.engine.backend_cache_dir's default
    backend_cache: str | None = None
    max_concurrency: int = 2          # inferences running at once
    max_queue: int = 32               # requests waiting for a slot before 503
    max_body_bytes: int = field(default_factory=lambda: _env_int("SUPERFUSION_MAX_BODY_BYTES", 64 * 2**20))
    max_points: int = field(default_factory=lambda: _env_int("SUPERFUSION_MAX_POINTS", 1_000_000))
    #: images over this many pixels are refused (413) from their header, before decoding
    max_image_pixels: int = field(default_factory=lambda: _env_int("SUPERFUSION_MAX_IMAGE_PIXELS", 4 * 1600 * 900))
    #: bearer token; auth is off unless SUPERFUSION_API_TOKEN is set
    api_token: str | None = field(default_factory=lambda: os.environ.get("SUPERFUSION_API_TOKEN") or None)

    @classmethod
    def from_env(cls) -> "Settings":
        """Every setting from the environment: SUPERFUSION_MODEL, _THREADS, _BACKEND,
        _CACHE_DIR, _MAX_CONCURRENCY, _MAX_QUEUE, _MAX_BODY_BYTES, _MAX_POINTS,
        _MAX_IMAGE_PIXELS, _API_TOKEN."""
        return cls(model_path=os.environ.get("SUPERFUSION_MODEL", ""),
                   threads=_env_int("SUPERFUSION_THREADS", 1),
                   backend=os.environ.get("SUPERFUSION_BACKEND") or "auto",
                   backend_cache=os.environ.get("SUPERFUSION_CACHE_DIR") or None,
                   max_concurrency=_env_int("SUPERFUSION_MAX_CONCURRENCY", 2),
                   max_queue=_env_int("SUPERFUSION_MAX_QUEUE", 32))
