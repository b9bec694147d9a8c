"""Prometheus metrics of one app instance (own registry, so tests can build many apps)."""
from __future__ import annotations

from prometheus_client import CollectorRegistry, Counter, Gauge, Histogram, generate_latest

STAGE_BUCKETS = (0.001, 0.0025, 0.005, 0.01, 0.025, 0.05, 0.1, 0.25, 0.5, 1.0, 2.5, 5.0, 10.0)


class Metrics:
    def __init__(self):
        self.registry = CollectorRegistry()
        self.requests = Counter("superfusion_requests_total", "HTTP requests by endpoint and status",
                                ["endpoint", "status"], registry=self.registry)
        self.latency = Histogram("superfusion_stage_seconds", "Latency per pipeline stage (seconds)",
                                 ["stage"], buckets=STAGE_BUCKETS, registry=self.registry)
        self.in_flight = Gauge("superfusion_in_flight", "Requests being served now", registry=self.registry)
        self.points = Histogram("superfusion_points", "LiDAR points per request",
                                buckets=(0, 1e3, 1e4, 3e4, 1e5, 3e5, 1e6), registry=self.registry)

    def observe_stages(self, timings_ms: dict[str, float]) -> None:
        for stage, ms in timings_ms.items():
            self.latency.labels(stage).observe(ms / 1000.0)

    def render(self) -> bytes:
        return generate_latest(self.registry)
