"""The routes: health, readiness, model metadata, metrics, and the two map endpoints."""
from __future__ import annotations

import base64
import binascii
import json
import time

from fastapi import APIRouter, Depends, File, Form, Query, UploadFile
from fastapi.concurrency import run_in_threadpool
from fastapi.responses import JSONResponse, Response

from superfusion.postprocess.formats import to_geojson, to_rest
from superfusion.runtime.errors import InputError
from superfusion.runtime.geo import MAP_ORIGINS

from .inputs import MultipartFrame, build_frame, decode_image, decode_points, parse_calibration
from .pipeline import MapPipeline
from .schemas import ERROR_RESPONSES, EXAMPLE_CALIBRATION, MapJSONRequest, MapResponse
from .state import ServiceState, get_pipeline, get_state

router = APIRouter()

FORMAT_Q = Query("json", pattern="^(json|geojson|png)$", description="json (the vector map), geojson, or png")
RENDER_Q = Query(False, description="add a PNG rendering (base64) to the JSON response")
LOCATION_Q = Query(None, pattern="^(" + "|".join(sorted(MAP_ORIGINS)) + ")$",
                   description="the nuScenes map location of ego_pose's global frame: with it, format=geojson "
                               "answers WGS84 longitude / latitude (else map metres, crs 'local')")
VIEW_Q = Query(False, description="add what the map viewer draws: the calibration as matrices and the LiDAR points "
                                   "in ego metres (at most 20000, inside the grid)")
CRS_Q = Query("wgs84", pattern="^(wgs84|local)$", description="GeoJSON coordinates: wgs84 (needs location) or local")


@router.get("/healthz", summary="liveness")
async def healthz():
    return {"status": "ok"}


@router.get("/readyz", summary="readiness: model loaded and warmed up")
async def readyz(state: ServiceState = Depends(get_state)):
    if state.pipeline is None:
        # the reason (paths, the runtime's text) goes to the server log, not to clients
        return JSONResponse(status_code=503, content={"status": "loading" if not state.error else "failed",
                                                      "error": None if not state.error else
                                                      "the model failed to load; see the server log"})
    return {"status": "ready"}


@router.get("/v1/model", summary="the loaded model's ONNX metadata and sha256")
async def model(state: ServiceState = Depends(get_state), _: MapPipeline = Depends(get_pipeline)):
    return state.model_info() if state.model_info else {}


@router.get("/metrics", summary="Prometheus metrics")
async def prom(state: ServiceState = Depends(get_state)):
    return Response(state.metrics.render(), media_type="text/plain; version=0.0.4")


async def run_frame(state: ServiceState, pipeline: MapPipeline, decode, fmt: str, render: bool,
                    location: str | None = None, crs: str = "wgs84", view: bool = False):
    """One request: admitted (or 503) BEFORE any heavy work, then, holding one of the
    ``max_concurrency`` slots, the decoding (``decode()`` -> Frame) and the inference run in
    worker threads, never on the event loop, so /healthz answers whatever the requests
    carry; the response is shaped last."""
    state.admit()
    state.waiting += 1
    try:
        assert state.slots is not None
        async with state.slots:  # the decode too: a costly image counts against the concurrency limit
            t0 = time.perf_counter()
            frame = await run_in_threadpool(decode)
            state.metrics.latency.labels("decode").observe(time.perf_counter() - t0)
            state.metrics.points.observe(len(frame.points))
            pred = await run_in_threadpool(pipeline.predict, frame)
    finally:
        state.waiting -= 1
    state.metrics.observe_stages(pred.timings_ms)
    if fmt == "geojson":
        return JSONResponse(to_geojson(pred, frame="global" if pred.ego_pose is not None else "ego",
                                       location=location, crs=crs))
    png = None
    if render or fmt == "png":
        from .render import encode_png, render_bev

        png = encode_png(render_bev(pred.elements, pipeline.grid, frame=frame))
        if fmt == "png":
            return Response(png, media_type="image/png")
    body = to_rest(pred, getattr(pipeline.engine, "sha256", ""), png)
    if view:
        from .viewer import frame_view

        body["view"] = frame_view(frame, pipeline.grid)
    return body


@router.post("/v1/map", response_model=MapResponse, responses=ERROR_RESPONSES,
             summary="vector map of one frame (multipart)")
async def map_multipart(
    image: UploadFile = File(..., description="CAM_FRONT image, JPEG or PNG"),
    points: UploadFile = File(..., description="LiDAR key frame: nuScenes .pcd.bin (float32 x5) or .npy (N, 4|5)"),
    calibration: UploadFile | str = Form(..., description="calibration JSON, as text or as a file "
                                                          "(curl -F calibration=@calib.json)",
                                         examples=[json.dumps(EXAMPLE_CALIBRATION)]),
    sweeps: list[UploadFile] = File(default=[], description="previous sweeps, one per calibration.sweeps entry"),
    format: str = FORMAT_Q, render: bool = RENDER_Q, location: str | None = LOCATION_Q, crs: str = CRS_Q,
    view: bool = VIEW_Q, state: ServiceState = Depends(get_state), pipeline: MapPipeline = Depends(get_pipeline),
):
    state.admit()  # refuse early, before reading the parts
    settings = state.settings
    parts = await MultipartFrame.read(image, points, calibration, sweeps)

    def decode():
        return parts.decode(settings.max_image_pixels, settings.max_points)

    return await run_frame(state, pipeline, decode, format, render, location, crs, view)


@router.post("/v1/map/json", response_model=MapResponse, responses=ERROR_RESPONSES,
             summary="vector map of one frame (JSON with base64 buffers)")
async def map_json(req: MapJSONRequest, format: str = FORMAT_Q, render: bool = RENDER_Q,
                   location: str | None = LOCATION_Q, crs: str = CRS_Q, view: bool = VIEW_Q,
                   state: ServiceState = Depends(get_state), pipeline: MapPipeline = Depends(get_pipeline)):
    settings = state.settings

    def decode():
        warns: list[str] = []
        img = decode_image(_b64(req.image_b64, "image_b64"), "image_b64", settings.max_image_pixels, warnings=warns)
        name = "points.npy" if req.points_format == "npy" else "points.pcd.bin"
        pts = decode_points(_b64(req.points_b64, "points_b64"), name, "points_b64", settings.max_points)
        meta = parse_calibration(req.calibration, (img.shape[1], img.shape[0]))
        sw = [decode_points(_b64(s, f"sweeps_b64[{i}]"), name, f"sweeps_b64[{i}]", settings.max_points)
              for i, s in enumerate(req.sweeps_b64)]
        return build_frame(img, pts, meta, sw, max_points=settings.max_points, warnings=warns)

    return await run_frame(state, pipeline, decode, format, render, location, crs, view)


def _b64(s: str, field: str) -> bytes:
    try:
        return base64.b64decode(s, validate=True)
    except (binascii.Error, ValueError):
        raise InputError(field, "base64 text", "characters outside the base64 alphabet") from None
