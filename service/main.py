"""The app as uvicorn builds it in each worker process (settings from the environment,
which ``superfusion serve`` sets from its flags)."""
from __future__ import annotations

import os
import time
import urllib.error
import urllib.request

from .app import create_app
from .pipeline import MapPipeline
from .settings import Settings


def service_engine(path: str, threads: int, backend: str):
    """The service's engine: ``backend`` as the command line names it; ``auto``'s trial runs
    on the viewer's bundled example frame (a real frame, not noise)."""
    from superfusion.runtime.engine import Engine, split_backend

    from .viewer import example_frame

    name, precision = split_backend(backend)
    return Engine(path, threads=threads, backend=name, precision=precision,
                  auto_frames=(lambda config: [example_frame()]) if name == "auto" else None)


def app_from_env():
    """uvicorn factory: ``uvicorn --factory superfusion.service.main:app_from_env``."""
    import cv2

    cv2.setNumThreads(1)  # requests run side by side; each vectorises on one core
    settings = Settings.from_env()
    holder = {}

    def load() -> MapPipeline:
        engine = service_engine(settings.model_path, settings.threads, settings.backend)
        engine.warmup()
        holder["engine"] = engine
        return MapPipeline(engine)

    def info() -> dict:
        e = holder.get("engine")
        # the file's name, not its absolute path on the server
        return {} if e is None else {"model": os.path.basename(settings.model_path), "sha256": e.sha256,
                                     "backend": e.backend, "metadata": e.metadata}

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
