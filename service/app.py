"""The HTTP face of Detector: `uvicorn service.app:app` serves it (settings from GDN_* variables).

Stateless: nothing survives a request, so any number of replicas can run behind a balancer.
Startup loads the checkpoint (a bad checkpoint fails startup loudly); a warm-up detection then
runs in the background and only after it does /v2/health/ready answer 200.
"""

from __future__ import annotations

import asyncio
import logging
import os
import time
from contextlib import asynccontextmanager
from importlib.metadata import version
from typing import Annotated

import numpy as np
from fastapi import FastAPI, Query, Request
from fastapi.exceptions import RequestValidationError
from fastapi.responses import JSONResponse, Response
from prometheus_client import CONTENT_TYPE_LATEST, generate_latest
from starlette.concurrency import run_in_threadpool
from starlette.exceptions import HTTPException

from .inference import InferencePool, Limits, ServiceError, check_options, check_points, detect_clouds, invalid
from .observability import Metrics, ObservabilityMiddleware, configure_logging, request_id_var
from .payload import JSON, NPY, RAW, MAX_ERRORS, as_cloud, media_type, parse_json, parse_npy, parse_raw, read_body
from .schemas import (
    FRAME_DOC, BatchRequest, BatchResponse, DetectOptions, DetectRequest, DetectResponse, ErrorResponse, Liveness,
    ModelMetadata, Readiness,
)
from .settings import Settings

# Idle OpenMP workers sleep instead of spinning: on a shared or oversubscribed CPU a spinning
# worker holds the core the next inference needs (4-5x slower detections measured on a busy
# 2-core machine). torch is imported later, in ServiceState.load. OMP_WAIT_POLICY=ACTIVE overrides.
os.environ.setdefault("OMP_WAIT_POLICY", "PASSIVE")

log = logging.getLogger("service")
MODEL_NAME = "gdn"
INLINE_PARSE_BYTES = 256 * 1024
WARMUP_POINTS = 2048


class ServiceState:
    """The loaded detector and the worker pool: read-only per request, hence stateless serving."""

    def __init__(self, settings: Settings, metrics: Metrics):
        self.settings, self.metrics = settings, metrics
        self.detector = None
        self.limits: Limits | None = None
        self.ready = False
        self.broken = False  # the warm-up failed: not live, so an orchestrator restarts us
        self.pool = InferencePool(settings.max_concurrent, settings.queue_size, settings.retry_after_s, metrics.admitted.set)
        self._warmup: asyncio.Task | None = None

    def load(self) -> None:
        """Load the checkpoint and derive the request limits (blocking; no warm-up)."""
        from model.detector import Detector  # imports torch: only when serving

        path = self.settings.checkpoint
        d = self.detector = Detector.load(path, threads=self.settings.torch_threads or None)
        self.limits = Limits(d.min_points, self.settings.max_points, d.gripper.max_opening, self.settings.max_batch_clouds)
        self.metrics.model.info({"name": d.name, "checkpoint_hash": d.checkpoint_hash})
        log.info("loaded checkpoint %s (%s, sha256 %s)", path or "shipped default", d.name, d.checkpoint_hash[:12])

    async def start(self) -> None:
        await asyncio.get_running_loop().run_in_executor(None, self.load)
        self._warmup = asyncio.create_task(self._warm_up())

    async def _warm_up(self) -> None:
        cloud = np.random.default_rng(0).uniform(-0.05, 0.05, (max(WARMUP_POINTS, self.limits.min_points), 3)).astype(np.float32)
        started = time.perf_counter()
        try:
            with self.pool.admission():
                await self.pool.run(detect_clouds, self.detector, [cloud], DetectOptions())
        except Exception:
            self.broken = True
            log.exception("warm-up detection failed; the service stays not ready and reports not live")
            return
        self.ready = True
        log.info("warm-up done in %.2f s; ready", time.perf_counter() - started)

    async def stop(self) -> None:
        self.ready = False
        if self._warmup is not None and not self._warmup.done():
            self._warmup.cancel()
        # In-flight requests have finished (uvicorn drains them first); let the workers end too.
        await asyncio.get_running_loop().run_in_executor(None, self.pool.shutdown)

    def require_ready(self) -> None:
        if not self.ready:
            raise ServiceError(503, "the model is still warming up; retry shortly", headers={"Retry-After": str(self.settings.retry_after_s)})


def error_body(detail: str, errors: list[dict] | None = None) -> dict:
    return {"detail": detail, "errors": errors or [], "request_id": request_id_var.get()}


ERROR_RESPONSES = {
    code: {"model": ErrorResponse, "description": text}
    for code, text in {
        400: "Malformed body: not JSON, not N×3 float32, or an unreadable .npy.",
        413: "Body over the size limit (GDN_MAX_BODY_BYTES): refused from Content-Length before it is read, or as it streams.",
        415: "Content-Type not accepted.",
        422: "Valid syntax but invalid values: shape, non-finite numbers, point count, options.",
        503: "Not ready yet, or every inference slot is taken; see Retry-After.",
    }.items()
}


def _request_body(description: str, binary: bool) -> dict:
    """The requestBody of an operation; FastAPI does not parse bodies itself here (we stream them)."""
    name = "DetectRequest" if binary else "BatchRequest"
    content = {JSON: {"schema": {"$ref": f"#/components/schemas/{name}"}}}
    if binary:
        blob = {"schema": {"type": "string", "format": "binary"}}
        content[RAW] = blob
        content[NPY] = blob
    return {"requestBody": {"required": True, "description": description, "content": content}}


DETECT_BODY_DOC = (
    "The cloud, in one of three forms. application/json: a DetectRequest (points and options). "
    "application/octet-stream: N×3 little-endian float32, row after row (x, y, z), 12 bytes per "
    "point, options as query parameters. application/x-npy: a .npy file (format 1.0 or 2.0) with "
    "one real (N, 3) array, options as query parameters. Every form is converted to float32, so "
    "the same cloud gives the same grasps in every form. With JSON, options in the body override "
    "the same query parameters."
)


def create_app(settings: Settings | None = None) -> FastAPI:
    settings = settings or Settings()
    configure_logging(settings.log_level)
    metrics = Metrics()
    state = ServiceState(settings, metrics)

    @asynccontextmanager
    async def lifespan(app: FastAPI):
        await state.start()
        yield
        await state.stop()

    app = FastAPI(
        title="GDN grasp detection",
        version=version("gdn-grasp"),
        description="A point cloud in, ranked 6-DoF parallel-jaw grasps out (GDN, CoRL 2020).\n\n" + FRAME_DOC,
        lifespan=lifespan,
    )
    app.state.service = state
    app.add_middleware(ObservabilityMiddleware, metrics=metrics)

    @app.exception_handler(ServiceError)
    async def service_error(request: Request, exc: ServiceError):
        return JSONResponse(error_body(exc.detail, exc.errors), exc.status, headers=exc.headers)

    @app.exception_handler(RequestValidationError)
    async def query_error(request: Request, exc: RequestValidationError):
        errors = [{"loc": list(e["loc"]), "msg": e["msg"], "type": e["type"]} for e in exc.errors()[:MAX_ERRORS]]
        first = errors[0]
        return JSONResponse(error_body(f"invalid {'.'.join(map(str, first['loc']))}: {first['msg']}", errors), 422)

    @app.exception_handler(HTTPException)
    async def http_error(request: Request, exc: HTTPException):
        return JSONResponse(error_body(str(exc.detail)), exc.status_code, headers=exc.headers)

    def observe(timings: dict, clouds: int) -> None:
        for stage, seconds in timings.items():
            if stage != "total_s":
                metrics.stage.labels(stage.removesuffix("_s")).observe(seconds)
        metrics.clouds.inc(clouds)

    def parse_detect(kind: str, body: bytes, query: DetectOptions) -> tuple[DetectOptions, list[np.ndarray]]:
        check_options(query, state.limits)  # even where a JSON body overrides them, so none pass unchecked
        if kind == JSON:
            req = parse_json(body, DetectRequest)
            opts = query.model_copy(update={k: getattr(req, k) for k in req.model_fields_set - {"points"}})
            check_options(opts, state.limits)
            points, loc = np.asarray(req.points, dtype=np.float64).reshape(-1, 3), ["body", "points"]
        else:
            opts, points, loc = query, (parse_raw(body) if kind == RAW else parse_npy(body)), ["body"]
        check_points(points, state.limits, loc)
        return opts, [as_cloud(points)]

    def parse_batch(kind: str, body: bytes) -> tuple[DetectOptions, list[np.ndarray]]:
        req = parse_json(body, BatchRequest)
        if len(req.clouds) > state.limits.max_batch_clouds:
            raise invalid(f"{len(req.clouds)} clouds posted; at most {state.limits.max_batch_clouds} per batch", ["body", "clouds"], "too_long")
        opts = DetectOptions.model_validate(req.model_dump(exclude={"clouds"}))
        check_options(opts, state.limits)
        clouds = []
        for i, pts in enumerate(req.clouds):
            points = np.asarray(pts, dtype=np.float64).reshape(-1, 3)
            check_points(points, state.limits, ["body", "clouds", i])
            clouds.append(as_cloud(points))
        return opts, clouds

    async def run(request: Request, accepted: tuple[str, ...], parse):
        """Shared by /detect and /detect/batch: read, parse off the loop, infer in the pool."""
        started = time.perf_counter()
        state.require_ready()
        kind = media_type(request, accepted)
        with state.pool.admission():
            body = await read_body(request, settings.max_body_bytes)
            # A small body parses in about a millisecond on the loop; a hop to a thread costs several
            # on a busy CPU. A large one goes to a thread so that it never stalls the loop.
            if len(body) <= INLINE_PARSE_BYTES:
                opts, clouds = parse(kind, body)
            else:
                opts, clouds = await run_in_threadpool(parse, kind, body)
            parsed = time.perf_counter()
            outcome, queue_s = await state.pool.run(detect_clouds, state.detector, clouds, opts)
        timings = {"parse_s": parsed - started, "queue_s": queue_s, **outcome.timings, "total_s": time.perf_counter() - started}
        observe(timings, len(clouds))
        d = state.detector
        return {"model": d.name, "checkpoint_hash": d.checkpoint_hash, "timings": timings}, outcome.results

    @app.post(
        "/detect", response_model=DetectResponse, responses=ERROR_RESPONSES, openapi_extra=_request_body(DETECT_BODY_DOC, True),
        summary="Grasps for one point cloud",
    )
    async def detect(request: Request, options: Annotated[DetectOptions, Query()]):
        """Top-k grasps after NMS, best first, in the frame of the posted points (see the API description)."""
        head, results = await run(request, (JSON, RAW, NPY), lambda kind, body: parse_detect(kind, body, options))
        return {**head, **results[0]}

    @app.post(
        "/detect/batch", response_model=BatchResponse, responses=ERROR_RESPONSES,
        openapi_extra=_request_body("A BatchRequest: several clouds with shared options, one network pass.", False),
        summary="Grasps for several clouds in one network pass",
    )
    async def detect_batch(request: Request):
        head, results = await run(request, (JSON,), parse_batch)
        return {**head, "results": results}

    @app.get("/v2/health/live", response_model=Liveness, responses={503: {"model": Liveness}})
    async def live():
        """200 while the process can serve; 503 when the warm-up failed (restart it)."""
        return JSONResponse({"live": not state.broken}, 503 if state.broken else 200)

    @app.get("/v2/health/ready", response_model=Readiness, responses={503: {"model": Readiness}})
    async def ready():
        """200 once the checkpoint is loaded and a warm-up detection has run; 503 before, and while stopping."""
        return JSONResponse({"ready": state.ready}, 200 if state.ready else 503)

    @app.get(f"/v2/models/{MODEL_NAME}", response_model=ModelMetadata)
    async def model_metadata():
        """Open Inference Protocol model metadata, with the grid, gripper and model card."""
        d = state.detector
        config = d.config
        return {
            "name": MODEL_NAME,
            "versions": [d.checkpoint_hash[:12]],
            "platform": "pytorch",
            "inputs": [{"name": "points", "datatype": "FP32", "shape": [-1, 3]}],
            "outputs": [
                {"name": "position", "datatype": "FP32", "shape": [-1, 3]},
                {"name": "rotation", "datatype": "FP32", "shape": [-1, 3, 3]},
                {"name": "width", "datatype": "FP32", "shape": [-1]},
                {"name": "score", "datatype": "FP32", "shape": [-1]},
            ],
            "checkpoint_hash": d.checkpoint_hash,
            "min_points": state.limits.min_points,
            "max_points": state.limits.max_points,
            "config": config,
            "grid": grid_of(config),
            "gripper": d.gripper.to_dict(),
            "model_card": d.model_card,
        }

    @app.get(
        "/metrics", response_class=Response,
        responses={200: {"content": {"text/plain": {"schema": {"type": "string"}}}, "description": "Prometheus text format"}},
    )
    async def prometheus():
        """Request counts by status, latency histograms, network time per stage, in-flight requests."""
        return Response(generate_latest(metrics.registry), media_type=CONTENT_TYPE_LATEST)

    from .openapi import build_openapi

    app.openapi = lambda: build_openapi(app, state.limits)
    return app


def grid_of(config: dict) -> dict:
    """The C2F grid from a checkpoint's config (DESIGN.md: Ny intervals of r_y, Nz of r_z)."""
    net = config.get("network", config)
    ny, nz = net["grid"] if net.get("c2f", True) else (1, 1)
    return {"ny": ny, "nz": nz, "r_y_range": [-np.pi / 2, np.pi / 2], "r_z_range": [-np.pi, np.pi], "cells": ny * nz}


app = create_app()
