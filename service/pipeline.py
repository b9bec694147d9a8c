"""One frame in, one vector map out: engine inference, then vectorisation.

Shared by the REST service and the batch ``predict`` job. The engine is anything with
``grid`` (a BEVGrid) and ``infer(frame) -> (outputs, timings_ms)`` where ``outputs`` holds
the per-frame head rasters "semantic" (4, H, W), "embedding" (16, H, W) and
"direction" (37, H, W) -- ``superfusion.runtime.engine.Engine`` is the real one.
"""
from __future__ import annotations

import time
from typing import Protocol

import numpy as np

from superfusion.runtime.grid import BEVGrid
from superfusion.runtime.types import Frame, MapPrediction


class EngineLike(Protocol):
    grid: BEVGrid

    def infer(self, frame: Frame) -> tuple[dict[str, np.ndarray], dict[str, float]]: ...


class MapPipeline:
    def __init__(self, engine: EngineLike, **vectorize_params):
        self.engine = engine
        self.vectorize_params = vectorize_params

    @property
    def grid(self) -> BEVGrid:
        return self.engine.grid

    def predict(self, frame: Frame, keep_rasters: bool = False) -> tuple[MapPrediction, dict | None]:
        """Vector map of a frame (timings per stage in ``timings_ms``), and the head
        rasters when ``keep_rasters``."""
        from superfusion.postprocess.vectorize import vectorize

        outputs, timings = self.engine.infer(frame)
        t0 = time.perf_counter()
        pred = vectorize(outputs["semantic"], outputs["embedding"], outputs["direction"], self.grid,
                         token=frame.token, ego_pose=frame.ego_pose, **self.vectorize_params)
        timings = dict(timings)
        timings["vectorize"] = (time.perf_counter() - t0) * 1000.0
        pred.timings_ms = timings
        return pred, (outputs if keep_rasters else None)
