"""What the service does around Detector: checks, workspace crop, collision filter, the bounded pool.

No HTTP here: the app parses requests into numpy clouds and DetectOptions, this module turns
them into grasps, and ServiceError carries any refusal back to the HTTP layer.
"""

from __future__ import annotations

import asyncio
import contextlib
import contextvars
import logging
import time
from concurrent.futures import ThreadPoolExecutor
from dataclasses import dataclass, field

import numpy as np

from model.geometry import Grasps
from model.gripper import gripper_collides

from .schemas import MAX_ABS_COORDINATE, DetectOptions

log = logging.getLogger("service")

# With the collision filter on, ask the detector for this many times top_k candidates, so that
# dropping colliding grasps still leaves top_k when the scene allows.
COLLISION_CANDIDATES = 4
MIN_UP_NORM = 1e-6


class ServiceError(Exception):
    """A refusal with an HTTP status and a message naming the problem."""

    def __init__(self, status: int, detail: str, errors: list[dict] | None = None, headers: dict | None = None):
        super().__init__(detail)
        self.status, self.detail, self.errors, self.headers = status, detail, errors or [], headers or {}


def invalid(detail: str, loc: list, type_: str = "value_error") -> ServiceError:
    return ServiceError(422, detail, [{"loc": loc, "msg": detail, "type": type_}])


@dataclass(frozen=True)
class Limits:
    """The bounds a request must respect: from the settings and from the loaded model."""

    min_points: int
    max_points: int
    max_opening: float
    max_batch_clouds: int


def check_points(points: np.ndarray, limits: Limits, loc: list) -> None:
    """Refuse a cloud (already (N, 3)) with non-finite or absurd values or a bad point count."""
    bad = ~np.isfinite(points).all(axis=1)
    if bad.any():
        row = int(np.argmax(bad))
        raise invalid(f"points hold {int(bad.sum())} rows with NaN or infinite values (first: row {row})", loc + [row], "finite_number")
    far = (np.abs(points) > MAX_ABS_COORDINATE).any(axis=1)
    if far.any():
        row = int(np.argmax(far))
        raise invalid(f"coordinates must lie within ±{MAX_ABS_COORDINATE:g} m (row {row} does not)", loc + [row])
    n = len(points)
    if n < limits.min_points:
        raise invalid(f"{n} points posted; the model needs at least {limits.min_points}", loc, "too_short")
    if n > limits.max_points:
        raise invalid(f"{n} points posted; at most {limits.max_points} are accepted", loc, "too_long")


def check_options(opts: DetectOptions, limits: Limits) -> None:
    """The rules the schema cannot state: an ordered box, a non-zero up, the model's opening."""
    lo, hi = np.asarray(opts.workspace_min), np.asarray(opts.workspace_max)
    if (lo > hi).any():
        raise invalid(f"workspace_min {opts.workspace_min} exceeds workspace_max {opts.workspace_max}", ["workspace_min"])
    if np.linalg.norm(opts.up) < MIN_UP_NORM:
        raise invalid(f"up {opts.up} has no direction (length below {MIN_UP_NORM:g})", ["up"])
    if opts.max_opening is not None and opts.max_opening > limits.max_opening:
        raise invalid(
            f"max_opening {opts.max_opening} m exceeds the model's gripper opening {limits.max_opening} m", ["max_opening"], "less_than_equal"
        )


def crop(points: np.ndarray, opts: DetectOptions) -> np.ndarray:
    inside = np.all((points >= np.asarray(opts.workspace_min)) & (points <= np.asarray(opts.workspace_max)), axis=1)
    return points[inside]


def grasps_to_dicts(grasps: Grasps) -> list[dict]:
    """Grasps as JSON-ready dicts; a non-finite grasp (a model fault) is dropped and logged."""
    finite = (
        np.isfinite(grasps.position).all(1) & np.isfinite(grasps.rotation).all((1, 2))
        & np.isfinite(grasps.width) & np.isfinite(grasps.score)
    )
    if not finite.all():
        log.warning("dropped %d non-finite grasps from the detector", int((~finite).sum()))
        grasps = grasps[np.flatnonzero(finite)]
    columns = zip(
        grasps.position.tolist(), grasps.rotation.tolist(), grasps.quaternion().tolist(),
        grasps.approach.tolist(), grasps.closing.tolist(), grasps.width.tolist(), grasps.score.tolist(),
    )
    keys = ("position", "rotation", "quaternion", "approach", "closing", "width", "score")
    return [dict(zip(keys, values)) for values in columns]


@dataclass
class Outcome:
    results: list[dict]  # CloudResult fields per cloud
    timings: dict[str, float] = field(default_factory=dict)


def detect_clouds(detector, clouds: list[np.ndarray], opts: DetectOptions) -> Outcome:
    """Crop, detect (one network pass for all clouds), filter collisions. Runs in a worker thread."""
    cropped = [crop(c, opts) for c in clouds]
    # A workspace with too few points is an empty answer, not an error: the caller chose the box.
    runnable = [i for i, c in enumerate(cropped) if len(c) >= detector.min_points]
    top_k = opts.top_k * COLLISION_CANDIDATES if opts.collision_check else opts.top_k
    kwargs = dict(top_k=top_k, up=tuple(opts.up), max_opening=opts.max_opening)
    if len(runnable) == 1:
        detections = [detector.detect(cropped[runnable[0]], **kwargs)]
    elif runnable:
        detections = detector.detect_batch([cropped[i] for i in runnable], **kwargs)
    else:
        detections = []
    by_cloud = dict(zip(runnable, detections))

    # Every detection of one pass reports the pass's times, so the first speaks for all.
    stages = ("preprocess_s", "network_s", "decode_nms_s")
    timings = {k: detections[0].timings[k] if detections else 0.0 for k in stages} | {"collision_s": 0.0}

    opening = opts.max_opening if opts.max_opening is not None else detector.gripper.max_opening
    results = []
    for i, cloud in enumerate(clouds):
        d = by_cloud.get(i)
        grasps = d.grasps if d is not None else Grasps.empty()
        if opts.collision_check and len(grasps):
            t0 = time.perf_counter()
            # Against the whole posted cloud: obstacles outside the workspace still hit the hand.
            grasps = grasps[np.flatnonzero(~gripper_collides(cloud, grasps, detector.gripper, opening=opening))]
            timings["collision_s"] += time.perf_counter() - t0
        results.append({
            "points_received": len(cloud),
            "points_in_workspace": len(cropped[i]),
            "points_used": d.points_used if d is not None else 0,
            "grasps": grasps_to_dicts(grasps[: opts.top_k]),
        })
    return Outcome(results, timings)


class InferencePool:
    """Runs inferences in max_concurrent worker threads; admits at most queue_size more waiting.

    A request is admitted before its body is read, so a full service refuses at once (503) and
    never holds more than `capacity` bodies in memory. The event loop never runs torch: it awaits
    the worker's future, so health checks and other requests are answered meanwhile. The
    admission count lives on the loop thread alone, hence no lock.
    """

    def __init__(self, max_concurrent: int, queue_size: int, retry_after_s: int, on_change=None):
        self.executor = ThreadPoolExecutor(max_concurrent, thread_name_prefix="gdn-infer")
        self.capacity = max_concurrent + queue_size
        self.retry_after_s = retry_after_s
        self.admitted = 0
        self.on_change = on_change or (lambda admitted: None)

    @contextlib.contextmanager
    def admission(self):
        if self.admitted >= self.capacity:
            raise ServiceError(
                503, f"all {self.capacity} inference slots are taken; retry later", headers={"Retry-After": str(self.retry_after_s)}
            )
        self.admitted += 1
        self.on_change(self.admitted)
        try:
            yield
        finally:
            self.admitted -= 1
            self.on_change(self.admitted)

    async def run(self, fn, *args):
        """fn(*args) in a worker (call within admission()); returns (result, seconds waited for a worker)."""
        submitted = time.perf_counter()
        ctx = contextvars.copy_context()  # the worker's log lines carry the request id

        def timed():
            started = time.perf_counter()
            return ctx.run(fn, *args), started - submitted

        return await asyncio.get_running_loop().run_in_executor(self.executor, timed)

    def shutdown(self) -> None:
        self.executor.shutdown(wait=True)
