"""Prometheus metrics of one app, in a registry of its own (so several apps in one process,
as in the tests, do not collide in the global one)."""

from __future__ import annotations

from prometheus_client import CONTENT_TYPE_LATEST, CollectorRegistry, Counter, Gauge, Histogram, generate_latest

# Routes are labelled by name, never by the raw path: a scanner probing random URLs must
# not create a time series per URL.
ROUTES = frozenset({"/grasp", "/healthz", "/readyz", "/metrics", "/v1/model", "/docs", "/docs/oauth2-redirect", "/openapi.json", "/"})
STAGES = ("queue", "decode", "preprocess", "encode", "denoise")
# Latency buckets (seconds) around what a request costs here: 5 ms to 2.5 s.
BUCKETS = (0.0025, 0.005, 0.0075, 0.01, 0.015, 0.02, 0.03, 0.05, 0.075, 0.1, 0.15, 0.25, 0.5, 1.0, 2.5, 5.0)


def route_label(path: str) -> str:
    return path if path in ROUTES else "other"


class Metrics:
    def __init__(self) -> None:
        self.registry = CollectorRegistry()
        r = self.registry
        self.requests = Counter("llgd_requests", "HTTP requests answered, by route and status", ["route", "status"], registry=r)
        self.latency = Histogram("llgd_request_duration_seconds", "Time from request to answer, by route", ["route"], buckets=BUCKETS, registry=r)
        self.stages = Histogram("llgd_stage_duration_seconds", "Time in each stage of POST /grasp", ["stage"], buckets=BUCKETS, registry=r)
        self.in_flight = Gauge("llgd_requests_in_flight", "HTTP requests being handled now", registry=r)
        self.computing = Gauge("llgd_inference_running", "POST /grasp requests computing now", registry=r)
        self.queued = Gauge("llgd_inference_queued", "POST /grasp requests waiting for a computing slot", registry=r)
        self.shed = Counter("llgd_requests_shed", "POST /grasp requests refused with 503 because the queue was full", registry=r)
        self.model = Gauge("llgd_model_info", "1 for the bundle served, labelled with its name, version, precision and device",
                           ["name", "version", "precision", "device"], registry=r)
        self.ready = Gauge("llgd_ready", "1 when the bundle is loaded and warmed up and the service is not shutting down", registry=r)
        for stage in STAGES:  # export every series from the start, with zero counts
            self.stages.labels(stage)

    def observe_request(self, path: str, status: int, seconds: float) -> None:
        route = route_label(path)
        self.requests.labels(route, str(status)).inc()
        self.latency.labels(route).observe(seconds)

    def observe_stages(self, timings_ms: dict[str, float]) -> None:
        for stage, ms in timings_ms.items():
            if stage in STAGES:
                self.stages.labels(stage).observe(ms / 1000.0)

    def render(self) -> tuple[bytes, str]:
        return generate_latest(self.registry), CONTENT_TYPE_LATEST
