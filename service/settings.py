"""Service settings, read in ONE place: ``Settings.from_env()`` (what uvicorn's worker
processes see; ``superfusion serve`` turns its flags into these variables). Limits and the
token have environment defaults even for a plain ``Settings()`` (tests pass values)."""
from __future__ import annotations

import os
from dataclasses import dataclass, field

from superfusion.runtime.errors import InputError
from superfusion.runtime.registry import cli_choices


def _env_int(name: str, default: int) -> int:
    v = os.environ.get(name)
    return int(v) if v not in (None, "") else default


@dataclass
class Settings:
    model_path: str = ""
    threads: int = 1                  # onnxruntime intra-op threads per inference
    #: engine backend, as ``superfusion serve --backend`` spells it (runtime.registry.cli_choices("serve"))
    backend: str = "auto"
    #: where auto keeps its choice: a folder, "off", or None: runtime.engine.backend_cache_dir's default
    backend_cache: str | None = None
    max_concurrency: int = 2          # inferences running at once
    max_queue: int = 32               # requests waiting for a slot before 503
    max_body_bytes: int = field(default_factory=lambda: _env_int("SUPERFUSION_MAX_BODY_BYTES", 64 * 2**20))
    max_points: int = field(default_factory=lambda: _env_int("SUPERFUSION_MAX_POINTS", 1_000_000))
    #: images over this many pixels are refused (413) from their header, before decoding
    max_image_pixels: int = field(default_factory=lambda: _env_int("SUPERFUSION_MAX_IMAGE_PIXELS", 4 * 1600 * 900))
    #: header fields per request; more: 431 (middleware.AuthAndMetrics, before auth)
    max_headers: int = field(default_factory=lambda: _env_int("SUPERFUSION_MAX_HEADERS", 100))
    #: bearer token; auth is off unless SUPERFUSION_API_TOKEN (or one of the two below) is set
    api_token: str | None = field(default_factory=lambda: os.environ.get("SUPERFUSION_API_TOKEN") or None)
    #: more bearer tokens, one per client: SUPERFUSION_API_TOKENS (comma-separated) and the
    #: lines of the file SUPERFUSION_API_TOKENS_FILE (blank lines and "#" comments skipped).
    #: Any of them (or ``api_token``) opens the service; each token's drives are its own.
    api_tokens: tuple[str, ...] = field(default_factory=lambda: tokens_from_env())
    #: where the drives' maps live (``/v1/drives``); None: the drive routes are off (404)
    drives_dir: str | None = field(default_factory=lambda: os.environ.get("SUPERFUSION_DRIVES_DIR") or None)
    #: open drives at once (more: 429), frames and 64 m tiles per drive (more: 413)
    drive_max_open: int = field(default_factory=lambda: _env_int("SUPERFUSION_DRIVE_MAX_OPEN", 64))
    drive_max_frames: int = field(default_factory=lambda: _env_int("SUPERFUSION_DRIVE_MAX_FRAMES", 20_000))
    drive_max_tiles: int = field(default_factory=lambda: _env_int("SUPERFUSION_DRIVE_MAX_TILES", 4096))
    #: a drive with no frame for this long is deleted
    drive_idle_s: float = field(default_factory=lambda: _env_float("SUPERFUSION_DRIVE_IDLE_S", 3600.0))
    #: frames this much older than a drive's newest timestamp are refused (409)
    drive_reorder_window_s: float = field(default_factory=lambda: _env_float("SUPERFUSION_DRIVE_REORDER_WINDOW_S", 30.0))

    def __post_init__(self) -> None:
        if self.backend not in cli_choices("serve"):
            raise InputError("backend (SUPERFUSION_BACKEND)", f"one of {', '.join(cli_choices('serve'))}",
                             repr(self.backend))

    def tokens(self) -> tuple[str, ...]:
        """Every accepted bearer token (``api_token`` first), without repeats; empty: auth off."""
        out = [self.api_token] if self.api_token else []
        return tuple(dict.fromkeys(out + [t for t in self.api_tokens if t]))

    @classmethod
    def from_env(cls) -> "Settings":
        """Every setting from the environment: SUPERFUSION_MODEL, _THREADS, _BACKEND,
        _CACHE_DIR, _MAX_CONCURRENCY, _MAX_QUEUE, _MAX_BODY_BYTES, _MAX_POINTS,
        _MAX_IMAGE_PIXELS, _MAX_HEADERS, _API_TOKEN, _API_TOKENS, _API_TOKENS_FILE, _DRIVES_DIR,
        _DRIVE_MAX_OPEN, _DRIVE_MAX_FRAMES, _DRIVE_MAX_TILES, _DRIVE_IDLE_S, _DRIVE_REORDER_WINDOW_S
        (the HTTP layer's limits: ``TransportLimits``)."""
        return cls(model_path=os.environ.get("SUPERFUSION_MODEL", ""),
                   threads=_env_int("SUPERFUSION_THREADS", 1),
                   backend=os.environ.get("SUPERFUSION_BACKEND") or "auto",
                   backend_cache=os.environ.get("SUPERFUSION_CACHE_DIR") or None,
                   max_concurrency=_env_int("SUPERFUSION_MAX_CONCURRENCY", 2),
                   max_queue=_env_int("SUPERFUSION_MAX_QUEUE", 32))


def parse_tokens(text: str, sep: str | None = None, source: str = "SUPERFUSION_API_TOKENS") -> list[str]:
    """The tokens of ``text``: split on ``sep`` (None: one per line, blank lines and lines
    starting with "#" skipped), each stripped. A token must be printable ASCII without
    spaces (what an Authorization header carries); else a ValueError naming ``source``."""
    parts = text.split(sep) if sep else [ln for ln in text.splitlines() if not ln.strip().startswith("#")]
    out = []
    for i, t in enumerate(parts):
        t = t.strip()
        if not t:
            continue
        if not all(33 <= ord(ch) < 127 for ch in t):
            raise ValueError(f"{source}: token {i + 1} is not printable ASCII without spaces (a bearer token)")
        out.append(t)
    return out


def tokens_from_env() -> tuple[str, ...]:
    """SUPERFUSION_API_TOKENS (comma-separated) and the file SUPERFUSION_API_TOKENS_FILE
    (one token a line), read once, when the settings are made (a worker at start-up: change
    the tokens by restarting the service). A file named but unreadable is an error, never
    "no tokens" (that would turn auth off)."""
    out = parse_tokens(os.environ.get("SUPERFUSION_API_TOKENS", ""), ",")
    path = os.environ.get("SUPERFUSION_API_TOKENS_FILE")
    if path:
        try:
            text = open(path, encoding="utf-8").read()
        except (OSError, UnicodeDecodeError) as e:
            raise ValueError(f"SUPERFUSION_API_TOKENS_FILE: cannot read {path!r} ({e})") from None
        found = parse_tokens(text, None, f"SUPERFUSION_API_TOKENS_FILE {path!r}")
        if not found:
            raise ValueError(f"SUPERFUSION_API_TOKENS_FILE: {path!r} holds no token (one per line expected)")
        out += found
    return tuple(out)


def _env_float(name: str, default: float) -> float:
    v = os.environ.get(name)
    return float(v) if v not in (None, "") else default


@dataclass
class TransportLimits:
    """What the HTTP layer (``service.transport``, the protocol ``superfusion serve`` runs
    uvicorn with) allows a connection, before any request reaches the app. From the
    environment (``from_env``): SUPERFUSION_MAX_HEADER_BYTES,
    _HEADER_TIMEOUT_S, _BODY_MIN_BYTES_PER_S, _BODY_GRACE_S, _MAX_CONNECTIONS."""

    #: the request line and headers together; more: 431, connection closed
    max_header_bytes: int = 64 * 2**10
    #: a request's line and headers must arrive within this time of the connection (or of
    #: the previous response); else 408 and the connection is closed
    header_timeout_s: float = 10.0
    #: after ``body_grace_s``, a body must have arrived at this average rate; else 408, closed
    body_min_bytes_per_s: float = 16 * 2**10
    body_grace_s: float = 10.0
    #: open connections per worker process; more are answered 503 and closed at once
    max_connections: int = 512

    @classmethod
    def from_env(cls) -> "TransportLimits":
        d = cls()
        return cls(max_header_bytes=_env_int("SUPERFUSION_MAX_HEADER_BYTES", d.max_header_bytes),
                   header_timeout_s=_env_float("SUPERFUSION_HEADER_TIMEOUT_S", d.header_timeout_s),
                   body_min_bytes_per_s=_env_float("SUPERFUSION_BODY_MIN_BYTES_PER_S", d.body_min_bytes_per_s),
                   body_grace_s=_env_float("SUPERFUSION_BODY_GRACE_S", d.body_grace_s),
                   max_connections=_env_int("SUPERFUSION_MAX_CONNECTIONS", d.max_connections))
