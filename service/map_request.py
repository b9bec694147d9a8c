"""One map request's work, what the map routes (``service.routes``) call: admission (or 503)
before any heavy work, the decoding and the inference in worker threads while holding one
of the ``max_concurrency`` slots, and the answer in the asked format.
"""
from __future__ import annotations

import time
from typing import Callable

from fastapi.responses import JSONResponse, Response

from superfusion.postprocess.formats import to_geojson, to_rest
from superfusion.postprocess.pipeline import MapPipeline
from superfusion.runtime.types import Frame, MapPrediction

from .state import ServiceState


async def map_frame(state: ServiceState, pipeline: MapPipeline, decode: Callable[[], Frame], fmt: str,
                    render: bool, location: str | None = None, crs: str = "wgs84", view: bool = False):
    """The answer to one map request whose frame ``decode()`` builds: ``predict_frame``,
    then ``answer``."""
    frame, pred = await predict_frame(state, pipeline, decode)
    return answer(pipeline, frame, pred, fmt, render, location, crs, view)


async def predict_frame(state: ServiceState, pipeline: MapPipeline,
                        decode: Callable[[], Frame]) -> tuple[Frame, MapPrediction]:
    """Admitted (or 503) BEFORE any heavy work, then, holding one of the ``max_concurrency``
    slots, the decoding (``decode()`` -> Frame) and the inference run in worker threads,
    never on the event loop, so /healthz answers whatever the requests carry. The stage
    timings go to the metrics."""
    state.admit()

    def work() -> tuple[Frame, MapPrediction]:  # the decode too: a costly image counts against the limit
        t0 = time.perf_counter()
        frame = decode()
        state.metrics.latency.labels("decode").observe(time.perf_counter() - t0)
        state.metrics.points.observe(len(frame.points))
        return frame, pipeline.predict(frame)

    frame, pred = await state.held(work)
    state.metrics.observe_stages(pred.timings_ms)
    return frame, pred


def answer(pipeline: MapPipeline, frame: Frame, pred: MapPrediction, fmt: str, render: bool,
           location: str | None = None, crs: str = "wgs84", view: bool = False):
    """The response body of a prediction: GeoJSON (global frame where the ego pose is
    known, WGS84 with ``location``), a PNG, or the REST JSON (with a base64 PNG when
    ``render``, and what the map viewer draws when ``view``)."""
    if fmt == "geojson":
        return JSONResponse(to_geojson(pred, frame="global" if pred.ego_pose is not None else "ego",
                                       location=location, crs=crs))
    png = None
    if render or fmt == "png":
        from superfusion.postprocess.render import encode_png, render_bev

        png = encode_png(render_bev(pred.elements, pipeline.grid, frame=frame))
        if fmt == "png":
            return Response(png, media_type="image/png")
    body = to_rest(pred, getattr(pipeline.engine, "sha256", ""), png)
    if view:
        from .viewer import frame_view

        body["view"] = frame_view(frame, pipeline.grid)
    return body
