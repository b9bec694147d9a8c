"""ASGI middleware and exception handlers: body-size limit, bearer-token auth, request
metrics, and the mapping of the project's errors to 4xx / 503 JSON bodies."""
from __future__ import annotations

import hmac

from fastapi import FastAPI, Request
from fastapi.exceptions import RequestValidationError
from fastapi.responses import JSONResponse
from starlette.exceptions import HTTPException as StarletteHTTPException

from superfusion.runtime.errors import InputError, SuperfusionError, TooLargeError

from .metrics import Metrics
from .schemas import error_body
from .settings import Settings


class NotReady(Exception):
    """The model is still loading (or failed to load): 503 with Retry-After."""


class Busy(Exception):
    """Too many requests in flight or queued: 503 with Retry-After."""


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
                    scope[TOO_LARGE_KEY] = self.limit  # a body parser may turn the raise into a 400
                    raise _BodyTooLarge()
            return msg

        try:
            await self.app(scope, counting_receive, send)
        except _BodyTooLarge:
            await _too_large(send, self.limit)


class _BodyTooLarge(Exception):
    pass


#: set in the ASGI scope when a streamed (chunked) body passed the limit
TOO_LARGE_KEY = "superfusion.body_too_large"


async def _too_large(send, limit):
    body = JSONResponse(status_code=413, content=error_body("body", f"a request body of at most {limit} bytes",
                                                            "request body too large")).body
    await send({"type": "http.response.start", "status": 413,
                "headers": [(b"content-type", b"application/json"), (b"content-length", str(len(body)).encode())]})
    await send({"type": "http.response.body", "body": body})


#: what stays open when bearer-token auth is on (SUPERFUSION_API_TOKEN or _API_TOKENS set), all of it
#: without data: the liveness and readiness probes; the API's documentation (the OpenAPI
#: document and the two pages that draw it: it says what the routes take, as the README
#: does); the map viewer's page, its script and style, and its palette (/api/viewer). The
#: page sends the token it is given with its requests. Everything else needs the token:
#: the map routes, /v1/model, /metrics, and the viewer's example.json (it names the
#: bundled model's file and sha256, which only /v1/model tells).
OPEN_PATHS = frozenset({"/healthz", "/readyz", "/openapi.json", "/docs", "/docs/oauth2-redirect", "/redoc",
                        "/viewer", "/viewer/", "/viewer/index.html", "/viewer/viewer.js", "/viewer/viewer.css",
                        "/api/viewer"})
UNMATCHED = "unmatched"


def route_label(request: Request) -> str:
    """The route TEMPLATE a request matched (e.g. "/v1/map"), or "unmatched": metrics are
    labelled by it, so that arbitrary client paths cannot grow the label set. Before the
    app has routed the request (a 401 from the auth check) the template is looked up, also
    inside included routers (FastAPI keeps those in a route without ``.path``). The lookup
    comes first also after routing: the matched route's own ``.path`` lacks the prefixes of
    the routers it was included through (``/v1``, ``/v1/drives``)."""
    scope = request.scope
    # the request as it came in: routing through an included router rewrites the scope
    # (its root_path / route) for the router's own routes
    found = _template(request.app.router.routes, {"type": scope["type"], "path": scope["path"],
                                                  "method": scope.get("method", "GET"), "root_path": "",
                                                  "app_root_path": ""})
    if found is not None:
        return found
    route = scope.get("route")
    return route.path if route is not None and getattr(route, "path", None) else UNMATCHED


def _template(routes, scope) -> str | None:
    from starlette.routing import Match

    for r in routes:
        inner = getattr(r, "original_router", None)  # fastapi's _IncludedRouter
        if inner is not None:
            if r.matches(scope)[0] == Match.NONE:
                continue
            prefix = getattr(getattr(r, "include_context", None), "prefix", "") or ""
            path = scope["path"]
            sub = {**scope, "path": path[len(prefix):] if prefix and path.startswith(prefix) else path}
            found = _template(inner.routes, sub)
            if found is not None:  # "" too: a route at its router's prefix itself (GET /v1/drives)
                return prefix + found if prefix and not found.startswith(prefix) else found
            continue
        match, _ = r.matches(scope)
        if match != Match.NONE and getattr(r, "path", None) is not None:  # PARTIAL: the route, another method
            return r.path
    return None


def bearer_ok(header: str, token: str | tuple[str, ...] | list[str]) -> bool:
    """Whether an Authorization header carries ``token`` (or one of several tokens) in the
    Bearer scheme (the scheme name is case-insensitive, RFC 7235). Every token is compared,
    each in constant time, so the time taken does not tell which one nearly matched."""
    scheme = header.strip().partition(" ")[0]
    tokens = (token,) if isinstance(token, str) else tuple(token)
    g = bearer_token(header).encode()
    found = False
    for t in tokens:
        found = hmac.compare_digest(g, t.encode()) | found
    return scheme.lower() == "bearer" and found


def bearer_token(header: str) -> str:
    """The token an Authorization header carries (after "Bearer "), stripped; "" without one."""
    _, _, given = header.strip().partition(" ")
    return given.strip()


class AuthAndMetrics:
    """ASGI middleware: 431 for more than ``Settings.max_headers`` header fields, bearer-token
    auth on everything but ``OPEN_PATHS`` (when a token is set; /metrics too; any of the
    configured tokens opens it, and the drive routes keep each token's drives apart) and
    per-request counters labelled by route template.

    A plain ASGI class rather than ``@app.middleware("http")`` (Starlette's
    BaseHTTPMiddleware), which runs every request through an extra task and memory
    streams for the body and the response; here the messages pass straight through."""

    def __init__(self, app, settings: Settings, metrics: Metrics):
        self.app, self.settings, self.metrics = app, settings, metrics
        #: the accepted tokens (``Settings.tokens``: SUPERFUSION_API_TOKEN, _API_TOKENS, _API_TOKENS_FILE)
        self.tokens = settings.tokens()

    async def __call__(self, scope, receive, send):
        if scope["type"] != "http":
            return await self.app(scope, receive, send)
        metrics, token = self.metrics, self.tokens
        path = scope["path"]
        status = "500"  # what the counter says when the app raises before answering

        async def send_status(message):
            nonlocal status
            if message["type"] == "http.response.start":
                status = str(message["status"])
            await send(message)

        metrics.in_flight.inc()
        try:
            if len(scope.get("headers") or ()) > self.settings.max_headers:
                response = JSONResponse(status_code=431, content=error_body(
                    "headers", f"at most {self.settings.max_headers} header fields", "too many request headers"))
                metrics.requests.labels(UNMATCHED, "431").inc()
                return await response(scope, receive, send)
            if token and path not in OPEN_PATHS:
                request = Request(scope)
                if not bearer_ok(request.headers.get("authorization", ""), token):
                    response = JSONResponse(status_code=401, headers={"WWW-Authenticate": "Bearer"},
                                            content=error_body("Authorization", "Bearer <token>",
                                                               "missing or wrong token"))
                    metrics.requests.labels(route_label(request), "401").inc()
                    return await response(scope, receive, send)
            try:
                await self.app(scope, receive, send_status)
            finally:
                metrics.requests.labels(route_label(Request(scope)), status).inc()
        finally:
            metrics.in_flight.dec()


def add_error_handlers(app: FastAPI) -> None:
    """Project errors -> 400 (bad input, naming the field) or 503 (model not ready,
    busy); request validation -> 422 in the same body shape."""

    @app.exception_handler(InputError)
    async def input_error(request, exc: InputError):
        status = 413 if isinstance(exc, TooLargeError) else 400
        return JSONResponse(status_code=status, content=error_body(exc.field, exc.expected, str(exc)))

    @app.exception_handler(RequestValidationError)
    async def validation_error(request, exc: RequestValidationError):
        errs = exc.errors()
        first = errs[0] if errs else {}
        if request.scope.get(TOO_LARGE_KEY) is not None:
            return JSONResponse(status_code=413, content=error_body(
                "body", f"a request body of at most {request.scope[TOO_LARGE_KEY]} bytes", "request body too large"))
        if first.get("type") == "json_invalid":
            return JSONResponse(status_code=422, content=error_body("body", "a JSON object (see /docs)",
                                                                    f"body: {first.get('msg', 'invalid JSON')}"))
        loc = [str(p) for p in first.get("loc", []) if p not in ("body", "query")]
        field = ".".join(loc) or "request"
        return JSONResponse(status_code=422, content=error_body(field, first.get("msg", "a valid value"),
                                                                f"{field}: {first.get('msg', 'invalid')}"))

    @app.exception_handler(StarletteHTTPException)
    async def http_error(request, exc: StarletteHTTPException):
        # FastAPI's own 4xx (unknown route, wrong method, unparsable body, too many parts)
        # in the documented body shape
        field = {404: "path", 405: "method"}.get(exc.status_code, "body")
        expected = {404: "one of the documented routes (see /docs)",
                    405: "a method the route accepts"}.get(exc.status_code, "a well-formed request body")
        limit = request.scope.get(TOO_LARGE_KEY)
        if limit is not None or exc.status_code == 413:
            expected = f"a request body of at most {limit} bytes" if limit else "a smaller request body"
            return JSONResponse(status_code=413, content=error_body("body", expected, "request body too large"))
        return JSONResponse(status_code=exc.status_code, headers=getattr(exc, "headers", None),
                            content=error_body(field, expected, str(exc.detail)))

    @app.exception_handler(SuperfusionError)
    async def other_error(request, exc: SuperfusionError):
        return JSONResponse(status_code=503, content=error_body("model", "a loaded model", str(exc)))

    @app.exception_handler(NotReady)
    async def not_ready(request, exc):
        return JSONResponse(status_code=503, headers={"Retry-After": "1"},
                            content=error_body("model", "a loaded model", str(exc)))

    @app.exception_handler(Busy)
    async def busy(request, exc):
        return JSONResponse(status_code=503, headers={"Retry-After": "1"},
                            content=error_body("request", "fewer requests in flight", "server busy, retry"))
