"""The routes: health, readiness and metrics (``router``), and under ``/v1`` (``v1_router``,
prefixed where ``create_app`` includes it) the model metadata and the two map endpoints,
which read the request's parts and hand the frame to ``service.map_request.map_frame``."""
from __future__ import annotations

import json

from fastapi import APIRouter, Depends, File, Form, Query, UploadFile
from fastapi.responses import JSONResponse, Response

from superfusion.postprocess.pipeline import MapPipeline
from superfusion.runtime.geo import MAP_ORIGINS

from .inputs import MultipartFrame, json_frame
from .map_request import map_frame
from .schemas import ERROR_RESPONSES, EXAMPLE_CALIBRATION, MapJSONRequest, MapResponse
from .state import ServiceState, get_pipeline, get_state

#: the probes and the metrics, at the root
router = APIRouter()
#: the versioned API: ``create_app`` includes it under ``V1_PREFIX``
v1_router = APIRouter()
V1_PREFIX = "/v1"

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


@v1_router.get("/model", tags=["model"], summary="the loaded model's ONNX metadata and sha256")
async def model(state: ServiceState = Depends(get_state), _: MapPipeline = Depends(get_pipeline)):
    return state.model_info() if state.model_info else {}


@router.get("/metrics", summary="Prometheus metrics")
async def prom(state: ServiceState = Depends(get_state)):
    return Response(state.metrics.render(), media_type="text/plain; version=0.0.4")


@v1_router.post("/map", response_model=MapResponse, tags=["map"], responses=ERROR_RESPONSES,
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

    return await map_frame(state, pipeline, decode, format, render, location, crs, view)


@v1_router.post("/map/json", response_model=MapResponse, tags=["map"], responses=ERROR_RESPONSES,
             summary="vector map of one frame (JSON with base64 buffers)")
async def map_json(req: MapJSONRequest, format: str = FORMAT_Q, render: bool = RENDER_Q,
                   location: str | None = LOCATION_Q, crs: str = CRS_Q, view: bool = VIEW_Q,
                   state: ServiceState = Depends(get_state), pipeline: MapPipeline = Depends(get_pipeline)):
    settings = state.settings

    def decode():
        return json_frame(req, settings.max_image_pixels, settings.max_points)

    return await map_frame(state, pipeline, decode, format, render, location, crs, view)
