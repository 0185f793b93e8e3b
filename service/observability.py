"""Request ids, access logs and Prometheus metrics, as one ASGI middleware around the app."""

from __future__ import annotations

import contextvars
import json
import logging
import re
import time
import uuid

from prometheus_client import CollectorRegistry, Counter, Gauge, Histogram, Info
from prometheus_client.process_collector import ProcessCollector

REQUEST_ID_HEADER = "X-Request-ID"
# A client's id is echoed only when it is short and plain, so it is safe in logs and headers.
_CLIENT_ID = re.compile(r"^[A-Za-z0-9._:/+=-]{1,128}$")
_QUIET_ROUTES = ("/v2/health/live", "/v2/health/ready", "/metrics")

request_id_var: contextvars.ContextVar[str] = contextvars.ContextVar("request_id", default="-")
log = logging.getLogger("service")
access_log = logging.getLogger("service.access")


class RequestIdFilter(logging.Filter):
    def filter(self, record: logging.LogRecord) -> bool:
        record.request_id = request_id_var.get()
        return True


def configure_logging(level: str) -> None:
    """Our loggers print the request id; uvicorn's own access log is replaced by service.access."""
    logger = logging.getLogger("service")
    logger.setLevel(level.upper())
    if not logger.handlers:
        handler = logging.StreamHandler()
        handler.addFilter(RequestIdFilter())
        handler.setFormatter(logging.Formatter("%(asctime)s %(levelname)s %(name)s [%(request_id)s] %(message)s"))
        logger.addHandler(handler)
        logger.propagate = False


class Metrics:
    """The service's metrics on their own registry, so two apps in one process never clash."""

    def __init__(self) -> None:
        self.registry = CollectorRegistry()
        ProcessCollector(registry=self.registry)  # resident memory, CPU seconds, open fds
        r = self.registry
        self.requests = Counter("gdn_http_requests", "HTTP requests answered", ["method", "route", "status"], registry=r)
        self.latency = Histogram(
            "gdn_http_request_duration_seconds", "Time from request to the end of the response", ["method", "route"],
            buckets=(0.005, 0.01, 0.025, 0.05, 0.1, 0.25, 0.5, 1, 2.5, 5, 10, 30), registry=r,
        )
        self.in_flight = Gauge("gdn_http_requests_in_flight", "HTTP requests being handled", registry=r)
        self.stage = Histogram(
            "gdn_inference_stage_seconds", "Time per stage of an inference (network = the forward pass)", ["stage"],
            buckets=(0.001, 0.0025, 0.005, 0.01, 0.025, 0.05, 0.1, 0.25, 0.5, 1, 2.5, 5), registry=r,
        )
        self.admitted = Gauge("gdn_inferences_admitted", "Inferences running or waiting for a worker", registry=r)
        self.clouds = Counter("gdn_clouds", "Point clouds run through the detector", registry=r)
        self.model = Info("gdn_model", "The loaded checkpoint", registry=r)


class ObservabilityMiddleware:
    """Sets the request id (the client's X-Request-ID or a new one), echoes it, logs and counts."""

    def __init__(self, app, metrics: Metrics):
        self.app, self.metrics = app, metrics

    async def __call__(self, scope, receive, send):
        if scope["type"] != "http":
            return await self.app(scope, receive, send)
        client_id = next((v.decode("latin-1") for k, v in scope["headers"] if k == b"x-request-id"), "")
        request_id = client_id if _CLIENT_ID.match(client_id) else uuid.uuid4().hex
        token = request_id_var.set(request_id)
        status, started_response = 500, False
        started = time.perf_counter()

        async def send_with_id(message):
            nonlocal status, started_response
            if message["type"] == "http.response.start":
                status, started_response = message["status"], True
                message["headers"] = [*message.get("headers", []), (b"x-request-id", request_id.encode())]
            await send(message)

        self.metrics.in_flight.inc()
        try:
            await self.app(scope, receive, send_with_id)
        except Exception:
            # A bug, never bad input: log it with the request id and still answer in JSON.
            log.exception("unhandled error")
            if started_response:
                raise
            await send_with_id({"type": "http.response.start", "status": 500, "headers": [(b"content-type", b"application/json")]})
            body = json.dumps({"detail": "internal error", "errors": [], "request_id": request_id})
            await send_with_id({"type": "http.response.body", "body": body.encode()})
        finally:
            elapsed = time.perf_counter() - started
            self.metrics.in_flight.dec()
            # The route template, never the raw path, keeps the label set small.
            route = getattr(scope.get("route"), "path", "unmatched")
            self.metrics.requests.labels(scope["method"], route, str(status)).inc()
            self.metrics.latency.labels(scope["method"], route).observe(elapsed)
            level = logging.DEBUG if route in _QUIET_ROUTES and status < 400 else logging.INFO
            access_log.log(level, "%s %s %d %.1f ms", scope["method"], scope["path"], status, elapsed * 1e3)
            request_id_var.reset(token)
