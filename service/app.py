"""The REST service: ``POST /v1/map`` (multipart) and ``POST /v1/map/json`` (base64) return
a frame's vector map; health, readiness, model metadata and Prometheus metrics beside them.

Layout (FastAPI's "bigger applications"): ``schemas`` (request / response models),
``middleware`` (body limit, auth, metrics, error handlers), ``state`` (what an instance
holds, and the ``Depends`` that hand it to the routes), ``routes`` (the probes' router and
the ``/v1`` map routes', thin: they read the parts and call ``map_request``), and
``create_app`` here, which wires them together under one ``/v1`` router. The map viewer's page is served at
``/viewer/`` (``viewer``). The drive routes (``/v1/drives``: one global map that grows
frame by frame, durable under ``Settings.drives_dir``) are ``drive_routes``.

Inference runs in a thread pool, at most ``Settings.max_concurrency`` at once, with at
most ``max_queue`` requests waiting (then 503). Every malformed input is a 4xx with a JSON
body {"error": {"field", "expected", "message"}}.
"""
from __future__ import annotations

from contextlib import asynccontextmanager
from typing import Callable

from fastapi import APIRouter, FastAPI

from superfusion.postprocess.pipeline import MapPipeline

from .drive_routes import DRIVES_PREFIX, add_drive_error_handler
from .drive_routes import router as drive_router
from .metrics import Metrics
from .middleware import AuthAndMetrics, BodyLimit, add_error_handlers
from .routes import V1_PREFIX, router, v1_router
from .schemas import EXAMPLE_CALIBRATION  # noqa: F401 - re-exported for clients and tests
from .settings import Settings
from .state import ServiceState
from .viewer import mount_viewer


def _declare_bearer_auth(app: FastAPI) -> None:
    """The OpenAPI document declares the bearer scheme on every route but the probes (it
    is enforced only when SUPERFUSION_API_TOKEN, _TOKENS or _TOKENS_FILE is set)."""
    from fastapi.openapi.utils import get_openapi

    def openapi():
        if app.openapi_schema:
            return app.openapi_schema
        schema = get_openapi(title=app.title, version=app.version, description=app.description, routes=app.routes)
        schema.setdefault("components", {})["securitySchemes"] = {
            "bearer": {"type": "http", "scheme": "bearer",
                       "description": "required when the server has SUPERFUSION_API_TOKEN (or _TOKENS, _TOKENS_FILE) set"}}
        for path, ops in schema.get("paths", {}).items():
            if path in ("/healthz", "/readyz"):
                continue
            for op in ops.values():
                op["security"] = [{"bearer": []}]
        app.openapi_schema = schema
        return schema

    app.openapi = openapi  # type: ignore[method-assign]


def create_app(pipeline_factory: Callable[[], MapPipeline], settings: Settings | None = None,
               model_info: Callable[[], dict] | None = None) -> FastAPI:
    """The app. ``pipeline_factory`` loads (and warms up) the model; it runs in a thread at
    start-up, and ``/readyz`` says 200 once it has returned."""
    settings = settings or Settings()
    state = ServiceState(settings=settings, metrics=Metrics(), pipeline_factory=pipeline_factory,
                         model_info=model_info)

    @asynccontextmanager
    async def lifespan(app: FastAPI):
        state.start_loading()
        yield

    app = FastAPI(title="superfusion", version="0.1.0", lifespan=lifespan,
                  description="Long-range vector HD maps from one front camera and a LiDAR.")
    app.add_middleware(BodyLimit, limit=settings.max_body_bytes)
    app.add_middleware(AuthAndMetrics, settings=settings, metrics=state.metrics)  # outside BodyLimit
    add_error_handlers(app)
    add_drive_error_handler(app)
    app.include_router(router)  # /healthz, /readyz, /metrics
    v1 = APIRouter(prefix=V1_PREFIX)
    v1.include_router(v1_router)  # /v1/model, /v1/map, /v1/map/json
    # /v1/drives (service.drive_routes; on with Settings.drives_dir)
    v1.include_router(drive_router, prefix=DRIVES_PREFIX, tags=["drives"])
    app.include_router(v1)
    mount_viewer(app, "service")
    _declare_bearer_auth(app)
    app.state.service = state
    app.state.settings = settings
    app.state.metrics = state.metrics
    return app
