"""The HTTP layer ``superfusion serve`` runs uvicorn with: uvicorn's h11 protocol with the
limits of ``settings.TransportLimits`` (read from the environment per worker process).

Why h11 and not httptools (uvicorn's choice when it is installed): httptools' parser puts
no bound on a header and grows it chunk by chunk, so one 128 MB header kept the event loop
busy for half a minute before any application code could refuse it. h11 refuses a
request line + headers over ``max_header_bytes`` as soon as its buffer passes that size.
On top of uvicorn's h11 protocol this adds what uvicorn has no setting for:

- 431 (JSON error body, connection closed) for headers over ``max_header_bytes``;
- 408 + close when a request's headers have not all arrived ``header_timeout_s`` after the
  connection opened (or after the previous response): a client that trickles one header
  line every few seconds holds no connection for long;
- 408 + close when, ``body_grace_s`` after the headers, the body has arrived at less than
  ``body_min_bytes_per_s`` on average (not counted while the app itself is not reading);
- 503 + close for a connection over ``max_connections`` open in this worker.
"""
from __future__ import annotations

import json
import time

import h11
from uvicorn.protocols.http.h11_impl import H11Protocol

from .settings import TransportLimits

#: how often a body's arrival rate is checked (seconds)
BODY_CHECK_S = 0.5


def _raw_response(status: int, reason: str, field: str, expected: str, message: str) -> bytes:
    body = json.dumps({"error": {"field": field, "expected": expected, "message": message}}).encode()
    return (f"HTTP/1.1 {status} {reason}\r\ncontent-type: application/json\r\nconnection: close\r\n"
            f"content-length: {len(body)}\r\n\r\n").encode() + body


class LimitedH11Protocol(H11Protocol):
    """uvicorn's ``H11Protocol`` with header size, header time, body rate and connection
    count limits (``TransportLimits.from_env()``); pass it as uvicorn's ``http``."""

    def __init__(self, config, server_state, app_state, _loop=None, limits: TransportLimits | None = None):
        super().__init__(config, server_state, app_state, _loop)
        self.limits = limits or TransportLimits.from_env()
        self.conn = h11.Connection(h11.SERVER, max_incomplete_event_size=self.limits.max_header_bytes)
        self._timer = None
        self._idle_bytes = 0          # bytes received while waiting for a request's headers
        self._body_start: float | None = None
        self._body_bytes = 0
        self._paused_s = 0.0          # time the app held the body back (flow control), not the client's fault

    # connection life
    def connection_made(self, transport) -> None:  # type: ignore[override]
        super().connection_made(transport)
        if len(self.connections) > self.limits.max_connections:
            self._refuse(503, "Service Unavailable", "connection", f"at most {self.limits.max_connections} open "
                         "connections", "too many open connections, retry later")
            return
        self._await_headers()

    def connection_lost(self, exc) -> None:
        self._cancel()
        super().connection_lost(exc)

    def data_received(self, data: bytes) -> None:
        state = self.conn.their_state
        if state is h11.IDLE:
            self._idle_bytes += len(data)
        elif state is h11.SEND_BODY:
            self._body_bytes += len(data)
        super().data_received(data)
        self._follow()

    def on_response_complete(self) -> None:
        super().on_response_complete()
        if not self.transport.is_closing():
            self._follow()

    def send_400_response(self, msg: str) -> None:
        if self.conn.their_state is h11.ERROR and self._idle_bytes > self.limits.max_header_bytes:
            self._refuse(431, "Request Header Fields Too Large", "headers",
                         f"a request line and headers of at most {self.limits.max_header_bytes} bytes",
                         "request headers too large")
            return
        super().send_400_response(msg)

    # the limits
    def _follow(self) -> None:
        """Arm the timer that fits the state of the client's side of the connection."""
        state = self.conn.their_state
        if state is h11.IDLE:
            if self._body_start is not None or self._timer is None:
                self._await_headers()
        elif state is h11.SEND_BODY:
            if self._body_start is None:
                self._cancel()
                self._body_start, self._body_bytes, self._paused_s = time.monotonic(), 0, 0.0
                self._timer = self.loop.call_later(BODY_CHECK_S, self._check_body)
        else:  # the request is in (DONE), or the connection is ending
            self._cancel()

    def _await_headers(self) -> None:
        self._cancel()
        self._idle_bytes, self._body_start = 0, None
        self._timer = self.loop.call_later(self.limits.header_timeout_s, self._headers_late)

    def _cancel(self) -> None:
        if self._timer is not None:
            self._timer.cancel()
            self._timer = None
        self._body_start = None

    def _headers_late(self) -> None:
        self._timer = None
        if self.conn.their_state is h11.IDLE and not self.transport.is_closing():
            if self._idle_bytes == 0 and self.cycle is not None:
                # an idle keep-alive connection (uvicorn's keep-alive timeout normally closes it first)
                self.transport.close()
                return
            self._refuse(408, "Request Timeout", "headers", f"the request's headers within "
                         f"{self.limits.header_timeout_s:g} s", "request headers took too long")

    def _check_body(self) -> None:
        self._timer = None
        if self.conn.their_state is not h11.SEND_BODY or self._body_start is None or self.transport.is_closing():
            return
        if self.flow is not None and self.flow.read_paused:
            self._paused_s += BODY_CHECK_S
        elapsed = time.monotonic() - self._body_start - self._paused_s
        lim = self.limits
        if elapsed > lim.body_grace_s and self._body_bytes < lim.body_min_bytes_per_s * (elapsed - lim.body_grace_s):
            self._refuse(408, "Request Timeout", "body", f"a request body arriving at {lim.body_min_bytes_per_s:g} "
                         f"bytes/s or faster (after {lim.body_grace_s:g} s)", "request body arrived too slowly")
            return
        self._timer = self.loop.call_later(BODY_CHECK_S, self._check_body)

    def _refuse(self, status: int, reason: str, field: str, expected: str, message: str) -> None:
        """Answer ``status`` (unless a response has begun) and close the connection."""
        self._cancel()
        if self.transport.is_closing():
            return
        if self.cycle is None or not self.cycle.response_started:
            if self.cycle is not None:
                self.cycle.disconnected = True  # the app's own answer, if any, goes nowhere
                self.cycle.message_event.set()  # (and a receive() waiting for the body hears it)
            self.transport.write(_raw_response(status, reason, field, expected, message))
        self.transport.close()
