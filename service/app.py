"""The REST service: ``POST /v1/map`` (multipart) and ``POST /v1/map/json`` (base64) return
a frame's vector map; health, readiness, model metadata and Prometheus metrics beside them.

Inference runs in a thread pool, at most ``Settings.max_concurrency`` at once, with at
most ``max_queue`` requests waiting (then 503). Every malformed input is a 4xx with a JSON
body {"error": {"field", "expected", "message"}}.
"""
from __future__ import annotations

import asyncio
import base64
import binascii
import hmac
import json
import threading
import time
from typing import Any, Callable, Literal

import numpy as np
from fastapi import FastAPI, File, Form, Query, Request, UploadFile
from fastapi.concurrency import run_in_threadpool
from fastapi.exceptions import RequestValidationError
from fastapi.responses import JSONResponse, Response
from pydantic import BaseModel, Field

from superfusion.runtime.errors import InputError, SuperfusionError
from superfusion.runtime.geometry import ego_xy_to_global
from superfusion.runtime.types import CLASSES, MapPrediction

from .inputs import build_frame, decode_image, decode_points, parse_calibration
from .metrics import Metrics
from .pipeline import MapPipeline
from .settings import Settings

EXAMPLE_CALIBRATION = {
    "intrinsics": [[1266.4, 0.0, 816.3], [0.0, 1266.4, 491.5], [0.0, 0.0, 1.0]],
    "cam_to_ego": {"rotation": [0.5, -0.5, 0.5, -0.5], "translation": [1.7, 0.0, 1.5]},
    "lidar_to_ego": {"rotation": [0.7071068, 0.0, 0.0, -0.7071068], "translation": [0.94, 0.0, 1.84]},
    "ego_pose": {"rotation": [1.0, 0.0, 0.0, 0.0], "translation": [600.0, 1600.0, 0.0]},
    "token": "my-frame-0001",
}


class ElementOut(BaseModel):
    type: Literal["divider", "ped_crossing", "boundary"]
    cls: int = Field(description="class id: 1 divider, 2 ped_crossing, 3 boundary")
    pts: list[list[float]] = Field(description="polyline [[x, y], ...] in ego metres, ordered along the line")
    pts_global: list[list[float]] | None = Field(None, description="the polyline in global metres (when ego_pose is given)")
    confidence_level: float


class MapResponse(BaseModel):
    token: str
    model_sha256: str
    elements: list[ElementOut]
    timings_ms: dict[str, float]
    rendering_png_b64: str | None = None


class ErrorBody(BaseModel):
    field: str
    expected: str
    message: str


class ErrorResponse(BaseModel):
    error: ErrorBody


class MapJSONRequest(BaseModel):
    image_b64: str = Field(description="JPEG or PNG bytes, base64")
    points_b64: str = Field(description="nuScenes .pcd.bin (float32 x5) or .npy bytes, base64")
    points_format: Literal["pcd.bin", "npy"] = "pcd.bin"
    calibration: dict[str, Any] = Field(examples=[EXAMPLE_CALIBRATION])
    sweeps_b64: list[str] = Field(default_factory=list, description="one buffer per calibration.sweeps entry")


class BodyLimit:
    """ASGI middleware: 413 for bodies over ``limit`` bytes (declared or streamed)."""

    def __init__(self, app, limit: int):
        self.app, self.limit = app, limit

    async def __call__(self, scope, receive, send):
        if scope["type"] != "http":
            return await self.app(scope, receive, send)
        declared = dict(scope.get("headers") or []).get(b"content-length")
        if declared is not None and declared.isdigit() and int(declared) > self.limit:
            return await _too_large(send, self.limit)
        seen = 0

        async def counting_receive():
            nonlocal seen
            msg = await receive()
            if msg["type"] == "http.request":
                seen += len(msg.get("body", b""))
                if seen > self.limit:
                    raise _BodyTooLarge()
            return msg

        try:
            await self.app(scope, counting_receive, send)
        except _BodyTooLarge:
            await _too_large(send, self.limit)


class _BodyTooLarge(Exception):
    pass


async def _too_large(send, limit):
    body = JSONResponse(status_code=413, content=_error("body", f"a request body of at most {limit} bytes",
                                                        "request body too large")).body
    await send({"type": "http.response.start", "status": 413,
                "headers": [(b"content-type", b"application/json"), (b"content-length", str(len(body)).encode())]})
    await send({"type": "http.response.body", "body": body})


def _error(field: str, expected: str, message: str) -> dict:
    return {"error": {"field": field, "expected": expected, "message": message}}


def _elements_out(pred: MapPrediction) -> list[dict]:
    out = []
    T = pred.ego_pose
    for e in pred.elements:
        pts = np.asarray(e.points, dtype=np.float64)
        item = {"type": CLASSES[e.cls], "cls": e.cls, "pts": np.round(pts, 3).tolist(),
                "confidence_level": round(float(e.confidence), 4)}
        if T is not None:
            item["pts_global"] = np.round(ego_xy_to_global(T, pts), 3).tolist()
        out.append(item)
    return out


def create_app(pipeline_factory: Callable[[], MapPipeline], settings: Settings | None = None,
               model_info: Callable[[], dict] | None = None) -> FastAPI:
    """The app. ``pipeline_factory`` loads (and warms up) the model; it runs in a thread at
    start-up, and ``/readyz`` says 200 once it has returned."""
    settings = settings or Settings()
    metrics = Metrics()
    state: dict[str, Any] = {"pipeline": None, "error": None, "waiting": 0}

    def load():
        try:
            state["pipeline"] = pipeline_factory()
        except Exception as e:  # reported by /readyz
            state["error"] = f"{type(e).__name__}: {e}"

    async def lifespan(app):
        state["slots"] = asyncio.Semaphore(settings.max_concurrency)
        threading.Thread(target=load, daemon=True, name="model-loader").start()
        yield

    app = FastAPI(title="superfusion", version="0.1.0", lifespan=lifespan,
                  description="Long-range vector HD maps from one front camera and a LiDAR.")
    app.add_middleware(BodyLimit, limit=settings.max_body_bytes)

    @app.middleware("http")
    async def count(request: Request, call_next):
        path = request.url.path
        metrics.in_flight.inc()
        try:
            if settings.api_token and path.startswith("/v1/"):
                auth = request.headers.get("authorization", "")
                if not hmac.compare_digest(auth.encode(), f"Bearer {settings.api_token}".encode()):
                    response = JSONResponse(status_code=401, headers={"WWW-Authenticate": "Bearer"},
                                            content=_error("Authorization", "Bearer <token>", "missing or wrong token"))
                    metrics.requests.labels(path, "401").inc()
                    return response
            response = await call_next(request)
            metrics.requests.labels(path, str(response.status_code)).inc()
            return response
        finally:
            metrics.in_flight.dec()

    @app.exception_handler(InputError)
    async def input_error(request, exc: InputError):
        return JSONResponse(status_code=400, content=_error(exc.field, exc.expected, str(exc)))

    @app.exception_handler(RequestValidationError)
    async def validation_error(request, exc: RequestValidationError):
        errs = exc.errors()
        first = errs[0] if errs else {}
        loc = [str(p) for p in first.get("loc", []) if p not in ("body", "query")]
        field = ".".join(loc) or "request"
        return JSONResponse(status_code=422, content=_error(field, first.get("msg", "a valid value"),
                                                            f"{field}: {first.get('msg', 'invalid')}"))

    @app.exception_handler(SuperfusionError)
    async def other_error(request, exc: SuperfusionError):
        return JSONResponse(status_code=503, content=_error("model", "a loaded model", str(exc)))

    def pipeline() -> MapPipeline:
        p = state["pipeline"]
        if p is None:
            raise _NotReady(state["error"] or "model is loading")
        return p

    @app.exception_handler(_NotReady)
    async def not_ready(request, exc):
        return JSONResponse(status_code=503, headers={"Retry-After": "1"},
                            content=_error("model", "a loaded model", str(exc)))

    @app.exception_handler(_Busy)
    async def busy(request, exc):
        return JSONResponse(status_code=503, headers={"Retry-After": "1"},
                            content=_error("request", "fewer requests in flight", "server busy, retry"))

    @app.get("/healthz", summary="liveness")
    async def healthz():
        return {"status": "ok"}

    @app.get("/readyz", summary="readiness: model loaded and warmed up")
    async def readyz():
        if state["pipeline"] is None:
            return JSONResponse(status_code=503, content={"status": "loading" if not state["error"] else "failed",
                                                          "error": state["error"]})
        return {"status": "ready"}

    @app.get("/v1/model", summary="the loaded model's ONNX metadata and sha256")
    async def model():
        pipeline()
        return model_info() if model_info else {}

    @app.get("/metrics", summary="Prometheus metrics")
    async def prom():
        return Response(metrics.render(), media_type="text/plain; version=0.0.4")

    async def run_frame(frame, fmt: str, render: bool):
        p = pipeline()
        if state["waiting"] >= settings.max_queue + settings.max_concurrency:
            raise _Busy()
        state["waiting"] += 1
        try:
            async with state["slots"]:
                metrics.points.observe(len(frame.points))
                pred, _ = await run_in_threadpool(p.predict, frame)
        finally:
            state["waiting"] -= 1
        metrics.observe_stages(pred.timings_ms)
        if fmt == "geojson":
            from superfusion.postprocess.formats import to_geojson

            return JSONResponse(to_geojson(pred, frame="global" if pred.ego_pose is not None else "ego"))
        body = {"token": pred.token, "model_sha256": getattr(p.engine, "sha256", ""),
                "elements": _elements_out(pred), "timings_ms": {k: round(v, 3) for k, v in pred.timings_ms.items()}}
        if render or fmt == "png":
            from .render import encode_png, render_bev

            png = encode_png(render_bev(pred.elements, p.grid, frame=frame))
            if fmt == "png":
                return Response(png, media_type="image/png")
            body["rendering_png_b64"] = base64.b64encode(png).decode()
        return body

    fmt_q = Query("json", pattern="^(json|geojson|png)$", description="json (DESIGN.md vector map), geojson, or png")
    render_q = Query(False, description="add a PNG rendering (base64) to the JSON response")
    responses = {400: {"model": ErrorResponse}, 413: {"model": ErrorResponse}, 422: {"model": ErrorResponse},
                 503: {"model": ErrorResponse}}

    @app.post("/v1/map", response_model=MapResponse, responses=responses, summary="vector map of one frame (multipart)")
    async def map_multipart(
        image: UploadFile = File(..., description="CAM_FRONT image, JPEG or PNG"),
        points: UploadFile = File(..., description="LiDAR key frame: nuScenes .pcd.bin (float32 x5) or .npy (N, 4|5)"),
        calibration: UploadFile | str = Form(..., description="calibration JSON, as text or as a file (curl -F calibration=@calib.json)",
                                             examples=[json.dumps(EXAMPLE_CALIBRATION)]),
        sweeps: list[UploadFile] = File(default=[], description="previous sweeps, one per calibration.sweeps entry"),
        format: str = fmt_q, render: bool = render_q,
    ):
        t0 = time.perf_counter()
        img = decode_image(await image.read())
        pts = decode_points(await points.read(), points.filename, max_points=settings.max_points)
        if not isinstance(calibration, str):
            calibration = await calibration.read()
        meta = parse_calibration(calibration, (img.shape[1], img.shape[0]))
        sw = [decode_points(await s.read(), s.filename, field=f"sweeps[{i}]", max_points=settings.max_points)
              for i, s in enumerate(sweeps)]
        frame = build_frame(img, pts, meta, sw, max_points=settings.max_points)
        metrics.latency.labels("decode").observe(time.perf_counter() - t0)
        return await run_frame(frame, format, render)

    @app.post("/v1/map/json", response_model=MapResponse, responses=responses,
              summary="vector map of one frame (JSON with base64 buffers)")
    async def map_json(req: MapJSONRequest, format: str = fmt_q, render: bool = render_q):
        t0 = time.perf_counter()
        img = decode_image(_b64(req.image_b64, "image_b64"), "image_b64")
        name = "points.npy" if req.points_format == "npy" else "points.pcd.bin"
        pts = decode_points(_b64(req.points_b64, "points_b64"), name, "points_b64", settings.max_points)
        meta = parse_calibration(req.calibration, (img.shape[1], img.shape[0]))
        sw = [decode_points(_b64(s, f"sweeps_b64[{i}]"), name, f"sweeps_b64[{i}]", settings.max_points)
              for i, s in enumerate(req.sweeps_b64)]
        frame = build_frame(img, pts, meta, sw, max_points=settings.max_points)
        metrics.latency.labels("decode").observe(time.perf_counter() - t0)
        return await run_frame(frame, format, render)

    app.state.settings = settings
    app.state.metrics = metrics
    app.state.runtime = state
    return app


class _NotReady(Exception):
    pass


class _Busy(Exception):
    pass


def _b64(s: str, field: str) -> bytes:
    try:
        return base64.b64decode(s, validate=True)
    except (binascii.Error, ValueError):
        raise InputError(field, "base64 text", "characters outside the base64 alphabet") from None
