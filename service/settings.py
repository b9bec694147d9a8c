"""Service settings: command-line flags, with environment variables for secrets and limits."""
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
    max_concurrency: int = 2          # inferences running at once
    max_queue: int = 32               # requests waiting for a slot before 503
    max_body_bytes: int = field(default_factory=lambda: _env_int("SUPERFUSION_MAX_BODY_BYTES", 64 * 2**20))
    max_points: int = field(default_factory=lambda: _env_int("SUPERFUSION_MAX_POINTS", 1_000_000))
    #: images over this many pixels are refused (413) from their header, before decoding
    max_image_pixels: int = field(default_factory=lambda: _env_int("SUPERFUSION_MAX_IMAGE_PIXELS", 4 * 1600 * 900))
    #: bearer token; auth is off unless SUPERFUSION_API_TOKEN is set
    api_token: str | None = field(default_factory=lambda: os.environ.get("SUPERFUSION_API_TOKEN") or None)
