"""One frame in, one vector map out: engine inference, then vectorisation.

Shared by the REST service and the batch ``predict`` job. The engine is anything with
``grid`` (a BEVGrid) and ``infer(frame[, prepared]) -> (outputs, timings_ms)`` where ``outputs`` holds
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
    @property
    def grid(self) -> BEVGrid: ...

    def infer(self, frame: Frame, prepared: tuple[dict, dict] | None = None
              ) -> tuple[dict[str, np.ndarray], dict[str, float]]: ...


def frame_warnings(frame: Frame, expected_sweeps: int | None) -> list[str]:
    """What makes this frame's prediction worse than the model can do: no LiDAR points at
    all, or none in the key frame (time lag dt 0, the fifth column); fewer earlier LiDAR
    sweeps than it was trained with (a sparser point cloud, a sparser depth prior); and
    first what reading the inputs noticed (``frame.warnings``, e.g. corrupt JPEG data)."""
    out = list(frame.warnings)
    pts = frame.points
    if len(pts) == 0:
        out.append("lidar_points: the frame has no LiDAR points; the map comes from the camera alone, "
                   "expect lower accuracy (an empty or unreadable point cloud upstream?)")
    elif pts.ndim == 2 and pts.shape[1] >= 5 and not np.any(pts[:, 4] == 0):
        out.append(f"lidar_points: the key frame has no LiDAR points, only {len(pts)} of earlier sweeps; "
                   "expect a sparser, older LiDAR input and lower accuracy")
    if expected_sweeps is not None and frame.sweeps is not None and frame.sweeps < expected_sweeps:
        out.append(f"lidar_sweeps: the model was trained with {expected_sweeps} earlier sweep(s) per key frame, "
                   f"this frame has {frame.sweeps}; expect a sparser LiDAR input and lower accuracy")
    return out


class MapPipeline:
    def __init__(self, engine: EngineLike, **vectorize_params):
        self.engine = engine
        # the vectoriser's line-width-dependent defaults follow the model's training rasters
        config = getattr(engine, "config", None)
        if config is not None and "line_width_m" not in vectorize_params:
            vectorize_params = {"line_width_m": float(config.line_width_m), **vectorize_params}
        self.vectorize_params = vectorize_params

    @property
    def grid(self) -> BEVGrid:
        return self.engine.grid

    def predict(self, frame: Frame, prepared: tuple[dict, dict] | None = None) -> MapPrediction:
        """Vector map of a frame (timings per stage in ``timings_ms``). ``prepared``: the
        engine's inputs for this frame made beforehand (``Engine.prepare``) and the timings
        (ms) of that work, e.g. by a thread that reads ahead."""
        return self.predict_with_rasters(frame, prepared)[0]

    def predict_with_rasters(self, frame: Frame, prepared: tuple[dict, dict] | None = None) -> tuple[MapPrediction, dict]:
        """The vector map and the network's head outputs (numpy, no batch dimension)."""
        from superfusion.postprocess.vectorize import vectorize

        # (an engine is called with ``prepared`` only when there is one: test doubles take the frame alone)
        outputs, timings = self.engine.infer(frame) if prepared is None else self.engine.infer(frame, prepared)
        t0 = time.perf_counter()
        pred = vectorize(outputs["semantic"], outputs["embedding"], outputs["direction"], self.grid,
                         token=frame.token, ego_pose=frame.ego_pose, **self.vectorize_params)
        stages = {f"vectorize.{k}": v for k, v in pred.timings_ms.items() if k != "total"}
        pred.timings_ms = {**timings, "vectorize": (time.perf_counter() - t0) * 1000.0, **stages}
        pred.warnings = frame_warnings(frame, getattr(self.engine, "sweeps", None))
        return pred, outputs
