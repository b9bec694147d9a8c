"""What one app instance holds while it runs: the pipeline (once loaded), the load
error, the concurrency gate, settings and metrics; and the FastAPI dependencies that
hand them to the routes."""
from __future__ import annotations

import asyncio
import logging
import threading
from dataclasses import dataclass, field
from typing import Callable, TypeVar

from fastapi import Depends, Request
from fastapi.concurrency import run_in_threadpool

from superfusion.postprocess.pipeline import MapPipeline

from .metrics import Metrics
from .middleware import Busy, NotReady
from .settings import Settings

T = TypeVar("T")


@dataclass
class ServiceState:
    settings: Settings
    metrics: Metrics
    pipeline_factory: Callable[[], MapPipeline]
    model_info: Callable[[], dict] | None = None
    pipeline: MapPipeline | None = None
    error: str | None = None
    waiting: int = 0
    slots: asyncio.Semaphore | None = field(default=None, repr=False)

    def start_loading(self) -> None:
        """Load (and warm up) the model in a thread; ``/readyz`` says 200 once it is there."""
        self.slots = asyncio.Semaphore(self.settings.max_concurrency)

        def load():
            try:
                self.pipeline = self.pipeline_factory()
            except Exception as e:  # /readyz says it failed; the details go to the log only
                self.error = f"{type(e).__name__}: {e}"
                logging.getLogger("superfusion.service").error("model failed to load: %s", self.error)

        threading.Thread(target=load, daemon=True, name="model-loader").start()

    def admit(self) -> None:
        """Refuse (503) before any heavy work when the queue is full."""
        if self.waiting >= self.settings.max_queue + self.settings.max_concurrency:
            raise Busy()

    async def held(self, work: Callable[[], T]) -> T:
        """``work()`` in a worker thread (never on the event loop, so /healthz answers whatever
        the requests carry) while holding one of the ``max_concurrency`` slots, counted as
        waiting (``admit``'s queue) until it is done."""
        self.waiting += 1
        try:
            assert self.slots is not None
            async with self.slots:
                return await run_in_threadpool(work)
        finally:
            self.waiting -= 1


def get_state(request: Request) -> ServiceState:
    return request.app.state.service


def get_pipeline(state: ServiceState = Depends(get_state)) -> MapPipeline:
    if state.pipeline is None:
        raise NotReady(state.error or "model is loading")
    return state.pipeline
