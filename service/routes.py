"""The endpoints: each translates HTTP into a parse, a Detector call and a response, nothing more."""

from __future__ import annotations

import functools
import hmac
import json
import time
from typing import Annotated

import numpy as np
from fastapi import APIRouter, Depends, Query, Request
from fastapi.responses import JSONResponse, Response
from prometheus_client import CONTENT_TYPE_LATEST, generate_latest
from pydantic import BaseModel
from starlette.concurrency import run_in_threadpool

from model.detector import DetectorInputError

from .admission import read_body
from .conventions import grasp_records, graspnet_rows
from .errors import ERROR_RESPONSES, Refusal
from .formats import PCD, PLY, PNG
from .parse import (
    JSON,
    NPY,
    RAW,
    cloud_loc,
    detector_kwargs,
    detector_refusal,
    media_type,
    parse_batch,
    parse_detect,
)
from .sanity import check_cloud
from .scene import prepare_scene
from .schemas import (
    BatchResponse,
    DetectOptions,
    DetectResponse,
    Liveness,
    ModelMetadata,
    QueryOptions,
    Readiness,
)
from .state import ServiceState

MODEL_NAME = "gdn"
# A response of at most this many grasps is encoded on the event loop (~0.5 ms for 20): handing it
# to a worker thread and back cost more than that on a busy machine (0.6 ms per request measured).
INLINE_ENCODE_GRASPS = 20

router = APIRouter()


def service(request: Request) -> ServiceState:
    return request.app.state.service


async def require_key(request: Request) -> None:
    """With GDN_API_KEYS set, a valid bearer token or 401 (compared in constant time). The OpenAPI
    document declares the scheme only then (service.document), so it matches what is refused."""
    keys = service(request).settings.keys
    if not keys:
        return
    scheme, _, token = request.headers.get("authorization", "").partition(" ")
    given = token.strip().encode() if scheme.lower() == "bearer" else b""
    if not any(hmac.compare_digest(given, key.encode()) for key in keys):
        raise Refusal(
            401, "missing or invalid bearer token (Authorization: Bearer <key>)", headers={"WWW-Authenticate": "Bearer"}
        )


def _request_body(description: str, binary: bool) -> dict:
    """The requestBody of an operation; FastAPI does not parse bodies itself here (service.parse does)."""
    name = "DetectRequest" if binary else "BatchRequest"
    content = {JSON: {"schema": {"$ref": f"#/components/schemas/{name}"}}}
    if binary:  # service.document adds the length bounds, which depend on the settings
        for kind in (RAW, NPY, PLY, PCD, PNG):
            content[kind] = {"schema": {"type": "string", "format": "binary"}}
    return {"requestBody": {"required": True, "description": description, "content": content}}


DETECT_BODY_DOC = (
    "The cloud, in one of these forms. application/json: a DetectRequest (points and options). "
    "application/octet-stream: N×3 little-endian float32, row after row (x, y, z), 12 bytes per "
    "point (a length that is not a multiple of 12 is refused with 400), options as query parameters. "
    "application/x-npy: a .npy file (format 1.0 or 2.0) with one real (N, 3) array, options as query "
    "parameters. application/x-ply: a PLY file (ascii, binary little or big endian) whose first element "
    "is `vertex` with scalar properties x, y, z (others ignored). application/x-pcd: a PCD file (DATA "
    "ascii or binary; binary_compressed is refused) with fields x, y, z; points with a NaN coordinate "
    "are dropped. Depth images, with the intrinsics fx, fy, cx, cy (and optionally camera_pose, "
    "depth_scale) as query parameters: image/png, a 16-bit single-channel PNG (depth_scale metres per "
    "unit, default millimetres), or application/x-npy with an (H, W) array in metres; pixels with depth 0 "
    "or NaN are skipped and the others back-projected with the pinhole model, pixel (u, v) = (column, "
    "row), x = (u - cx) z / fx, y = (v - cy) z / fy (the camera frame of OpenCV and Open3D), then moved by "
    "camera_pose. Every form is converted to float32, so the same cloud gives the same grasps in every "
    "form. With JSON, options in the body override the same query parameters. Values the schema "
    "cannot state are refused with 422: workspace_min above workspace_max in any coordinate, keep_out not 6 "
    "numbers a box or a box whose lower corner is above its upper one, an `up` shorter than 1e-6, NaN or "
    "infinite coordinates, fewer than min_points points."
)


async def _run(request: Request, accepted: tuple[str, ...], parse, batch: bool, query: DetectOptions | None = None):
    """Shared by /detect and /detect/batch: read and parse (a reading place), then infer (a pool slot).

    `query`: the query's options, checked even where a JSON body overrides them, so none pass unchecked.
    """
    state = service(request)
    settings = state.settings
    started = time.perf_counter()
    state.require_ready()
    kind = media_type(request.headers.get("content-type", ""), accepted)
    with state.readers.enter():
        body = await read_body(
            request.stream(), request.headers.get("content-length"), settings.max_body_bytes, settings.body_timeout_s
        )

        def parse_and_check(body):
            opts, clouds = parse(kind, body, limits=state.limits)
            # The collision budget is per request: a batch's clouds share it.
            kwargs = detector_kwargs(opts, settings.max_collision_tests // max(1, len(clouds)))
            try:
                if query is not None:
                    state.detector.check([], **detector_kwargs(query, settings.max_collision_tests))
                state.detector.check(clouds, **kwargs)
                if opts.remove_table or opts.voxel_size:
                    clouds = [prepare_scene(c, opts.up, opts.remove_table, opts.voxel_size) for c in clouds]
                    state.detector.check(clouds, **kwargs)
            except DetectorInputError as exc:
                raise detector_refusal(exc, kind, batch) from None
            warnings = [check_cloud(c, opts.up, cloud_loc(kind, batch, i)) for i, c in enumerate(clouds)]
            return clouds, kwargs, warnings, opts.format

        # In a thread even for a small body: the parse is cheap, but the checks are not (check_cloud's plane
        # search and prepare_scene cost ~15 ms each for a 64 KiB cloud, with GIL hand-offs between their
        # numpy calls), and the event loop should do nothing but I/O.
        clouds, kwargs, warnings, output_format = await run_in_threadpool(parse_and_check, body)
        del body
    parsed = time.perf_counter()
    with state.pool.admission():
        detections, queue_s = await state.pool.run(functools.partial(state.detector.detect_batch, clouds, **kwargs))
    d = state.detector
    timings = {
        "parse_s": parsed - started,
        "queue_s": queue_s,
        **detections[0].timings,
        "total_s": time.perf_counter() - started,
    }
    for stage, seconds in timings.items():
        if stage != "total_s":
            state.metrics.stage.labels(stage.removesuffix("_s")).observe(seconds)
    state.metrics.clouds.inc(len(clouds))
    results = [
        {
            "points_received": r.points_received,
            "points_in_workspace": r.points_in_workspace,
            "points_used": r.points_used,
            "grasps": grasp_records(r.grasps, d.gripper),
            "warnings": cloud_warnings + backed_off_warning(r.backed_off) + budget_warning(r.budget_spent),
        }
        | ({"graspnet": graspnet_rows(r.grasps, d.gripper).tolist()} if output_format == "graspnet" else {})
        for r, cloud_warnings in zip(detections, warnings)
    ]
    return {"model": d.name, "checkpoint_hash": d.checkpoint_hash, "timings": timings}, results


def backed_off_warning(distance: float) -> list[dict]:
    """The `backed_off` warning of a detection whose grasps Detector moved back (none when it did not)."""
    if not distance:
        return []
    return [
        {
            "code": "backed_off",
            "message": f"no candidate's open hand was clear of the cloud: these grasps were moved back "
            f"{distance * 1000:.0f} mm along their approach, and hold the object less deep between the fingers",
        }
    ]


def budget_warning(spent: bool) -> list[dict]:
    """The `collision_budget_spent` warning of a detection whose search for free grasps the budget cut short."""
    if not spent:
        return []
    return [
        {
            "code": "collision_budget_spent",
            "message": "the collision check's budget (GDN_MAX_COLLISION_TESTS: posted points x grasps tested, "
            "shared by a batch's clouds) ran out before top_k free grasps were found, so fewer came back, or "
            "backed-off ones, where more may be free: send fewer points (voxel_size, a tighter workspace does "
            "not help: every posted point is tested) or ask for fewer grasps",
        }
    ]


def json_response(model: type[BaseModel], payload: dict) -> Response:
    """The response FastAPI would build for `payload` with response_model=`model` (validated, dumped by
    alias, compact JSON: the same bytes), for a worker thread unless small (INLINE_ENCODE_GRASPS). FastAPI
    does this on the event loop for an async endpoint: ~190 ms for a batch of 16 clouds of 100 grasps (2 MB)."""
    content = model.model_validate(payload).model_dump(mode="json", by_alias=True)
    return Response(compact_json(content).encode("utf-8"), media_type="application/json")


def compact_json(value, depth: int = 2) -> str:
    """json.dumps as JSONResponse renders (compact, UTF-8, no NaN), the outer `depth` levels of objects
    and arrays one call per item: one call holds the GIL throughout (60 ms for a 2 MB batch), and so
    the event loop, even from a worker thread."""
    if depth and isinstance(value, dict):
        return "{" + ",".join(f"{_dumps(key)}:{compact_json(v, depth - 1)}" for key, v in value.items()) + "}"
    if depth and isinstance(value, list):
        return "[" + ",".join(compact_json(v, depth - 1) for v in value) + "]"
    return _dumps(value)


_dumps = functools.partial(json.dumps, ensure_ascii=False, allow_nan=False, separators=(",", ":"))


@router.post(
    "/detect",
    response_model=DetectResponse,
    responses=ERROR_RESPONSES,
    openapi_extra=_request_body(DETECT_BODY_DOC, True),
    summary="Grasps for one point cloud",
    dependencies=[Depends(require_key)],
)
async def detect(request: Request, options: Annotated[QueryOptions, Query()]):
    """Top-k grasps after NMS, best first, in the frame of the posted points (see the API description)."""
    head, results = await _run(
        request, (JSON, RAW, NPY, PLY, PCD, PNG), functools.partial(parse_detect, query=options), False, options
    )
    payload = {**head, **results[0]}
    if len(payload["grasps"]) <= INLINE_ENCODE_GRASPS:
        return json_response(DetectResponse, payload)
    return await run_in_threadpool(json_response, DetectResponse, payload)


def _parse_batch(kind: str, body, limits):
    return parse_batch(body, limits)


@router.post(
    "/detect/batch",
    response_model=BatchResponse,
    responses=ERROR_RESPONSES,
    openapi_extra=_request_body(
        "A BatchRequest: several clouds with shared options in one request (as fast per cloud as single requests). "
        "Refused with 422 as for POST /detect: "
        "workspace_min above workspace_max in any coordinate, keep_out not 6 numbers a box or a box whose lower "
        "corner is above its upper one, an `up` shorter than 1e-6, NaN or infinite coordinates, "
        "a cloud with fewer than min_points points.",
        False,
    ),
    summary="Grasps for several clouds in one request",
    dependencies=[Depends(require_key)],
)
async def detect_batch(request: Request):
    head, results = await _run(request, (JSON,), _parse_batch, batch=True)
    return await run_in_threadpool(json_response, BatchResponse, {**head, "results": results})


@router.get("/v2/health/live", response_model=Liveness, responses={503: {"model": Liveness}})
async def live(request: Request):
    """200 while the process can serve; 503 when the warm-up failed (restart it)."""
    broken = service(request).broken
    return JSONResponse({"live": not broken}, 503 if broken else 200)


@router.get("/v2/health/ready", response_model=Readiness, responses={503: {"model": Readiness}})
async def ready(request: Request):
    """200 once the checkpoint is loaded and a warm-up detection has run; 503 before, and while stopping."""
    is_ready = service(request).ready
    return JSONResponse({"ready": is_ready}, 200 if is_ready else 503)


@router.get(f"/v2/models/{MODEL_NAME}", response_model=ModelMetadata)
async def model_metadata(request: Request):
    """Open Inference Protocol model metadata, with the grid, gripper and model card."""
    state = service(request)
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


@router.get(
    "/metrics",
    response_class=Response,
    dependencies=[Depends(require_key)],
    responses={
        200: {"content": {"text/plain": {"schema": {"type": "string"}}}, "description": "Prometheus text format"}
    },
)
async def prometheus(request: Request):
    """Request counts by status, latency histograms, network time per stage, in-flight requests."""
    # Rendered in a thread: the label sets are bounded, but the loop should not pay for a scrape.
    text = await run_in_threadpool(generate_latest, service(request).metrics.registry)
    return Response(text, media_type=CONTENT_TYPE_LATEST)


def grid_of(config: dict) -> dict:
    """The C2F grid from a checkpoint's config: Ny intervals of r_y, Nz of r_z."""
    net = config.get("network", config)
    ny, nz = net["grid"] if net.get("c2f", True) else (1, 1)
    return {"ny": ny, "nz": nz, "r_y_range": [-np.pi / 2, np.pi / 2], "r_z_range": [-np.pi, np.pi], "cells": ny * nz}
