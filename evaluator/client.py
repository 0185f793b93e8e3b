"""The Python client of the grasp service (public API), and the only way the evaluator reaches
the detector.

    from evaluator.client import GraspClient

    with GraspClient("http://127.0.0.1:8000", api_key=None) as client:
        client.health()                                  # {"live": True, "ready": True}
        d = client.detect(points, top_k=5)              # (N, 3) metres, or an open3d.geometry.PointCloud
        d.grasps.position, d.grasps.rotation, d.grasps.width, d.grasps.score, d.warnings
        client.detect_file("examples/cloud.ply")        # .ply, .pcd, .npy as they are on disk
        client.detect_depth(depth, fx=..., fy=..., cx=..., cy=..., camera_pose=None)  # (H, W) metres
        client.detect_file("examples/depth.png", fx=..., fy=..., cx=..., cy=...)      # 16-bit millimetres
        client.detect_batch([cloud_a, cloud_b], top_k=5)  # one request, a Detection per cloud

Options are the service's (top_k, up, workspace_min, workspace_max, collision_check,
keep_out, max_opening, remove_table, voxel_size, format; see openapi.json).
`api_key` is one of the server's GDN_API_KEYS.

It fails fast with a clear message when the service is unreachable or not ready, retries
transient errors (connection resets, timeouts, 502/503/504) with exponential backoff that honours
Retry-After, and posts clouds in the binary form (raw little-endian float32 N×3, options in the
query string), which is smaller and faster to parse than JSON. A refused request (4xx) raises
RequestRejected with the service's message; an unreachable or failing service, ServiceError.
"""

from __future__ import annotations

import io
import time
from dataclasses import dataclass, field
from pathlib import Path

import httpx
import numpy as np

from model.geometry import Grasps

DEFAULT_URL = "http://127.0.0.1:8000"
READY_PATH = "/v2/health/ready"
MODEL_PATH = "/v2/models/gdn"
DETECT_PATH = "/detect"
BATCH_PATH = "/detect/batch"
LIVE_PATH = "/v2/health/live"
# The body's media type for each file suffix the service reads as it is.
FILE_TYPES = {
    ".ply": "application/x-ply",
    ".pcd": "application/x-pcd",
    ".npy": "application/x-npy",
    ".png": "image/png",
}
# Statuses worth a retry: the server is busy (503 + Retry-After) or a proxy hiccuped.
RETRY_STATUS = {502, 503, 504}


class ServiceError(RuntimeError):
    """The service is unreachable, not ready, or failing (5xx): not a trial's fault, so a run stops."""


class RequestRejected(ValueError):
    """The service refused this request (4xx, e.g. too few points): that trial's problem alone."""


@dataclass
class Detection:
    grasps: Grasps  # in the frame of the posted points, best first
    points_used: int
    latency_s: float  # round trip measured by the client
    server_timings: dict = field(default_factory=dict)
    warnings: list[dict] = field(default_factory=list)  # what the service found odd about the cloud: {code, message}
    response: dict = field(default_factory=dict)  # the whole result as the service sent it (pose, hand_base, graspnet)


def grasps_from_json(items: list[dict]) -> Grasps:
    """The service's grasp list -> Grasps (the rotation matrix is authoritative)."""
    if not items:
        return Grasps.empty()
    return Grasps(
        np.array([g["position"] for g in items], dtype=np.float64),
        np.array([g["rotation"] for g in items], dtype=np.float64),
        np.array([g["width"] for g in items], dtype=np.float64),
        np.array([g["score"] for g in items], dtype=np.float64),
    )


class GraspClient:
    """A connection to one grasp service; see the module's docstring for the calls."""

    def __init__(
        self,
        url: str = DEFAULT_URL,
        timeout: float = 60.0,
        retries: int = 5,
        backoff: float = 0.5,
        max_backoff: float = 10.0,
        api_key: str | None = None,
    ):
        self.url = url.rstrip("/")
        self.retries = retries
        self.backoff = backoff
        self.max_backoff = max_backoff
        headers = {"Authorization": f"Bearer {api_key}"} if api_key else {}
        self._http = httpx.Client(base_url=self.url, timeout=timeout, headers=headers)

    def close(self) -> None:
        self._http.close()

    def __enter__(self) -> GraspClient:
        return self

    def __exit__(self, *exc) -> None:
        self.close()

    # ------------------------------------------------------------------ plumbing

    def _request(self, method: str, path: str, **kwargs) -> httpx.Response:
        """One request with retries on transient failures; raises ServiceError at the end."""
        last = ""
        for attempt in range(self.retries + 1):
            try:
                response = self._http.request(method, path, **kwargs)
            except (httpx.TransportError, httpx.TimeoutException) as exc:
                last = f"{type(exc).__name__}: {exc}"
                wait = self.backoff * 2**attempt
            else:
                if response.status_code not in RETRY_STATUS:
                    return response
                last = f"HTTP {response.status_code}: {response.text[:200]}"
                wait = _retry_after(response, self.backoff * 2**attempt)
            if attempt < self.retries:
                time.sleep(min(wait, self.max_backoff))
        raise ServiceError(f"{method} {self.url}{path} failed after {self.retries + 1} attempts: {last}")

    # ------------------------------------------------------------------ API

    def wait_ready(self, timeout: float = 0.0, interval: float = 0.5) -> dict:
        """Check (or wait up to `timeout` s) that the service is up and ready; returns its model metadata.

        Raises ServiceError naming the URL and what failed, so a CLI can stop before any trial runs.
        """
        deadline = time.monotonic() + timeout
        while True:
            try:
                response = self._http.get(READY_PATH)
                problem = (
                    None
                    if response.status_code == 200
                    else f"not ready (GET {READY_PATH} answered {response.status_code})"
                )
            except httpx.TransportError as exc:
                problem = f"unreachable ({type(exc).__name__}: {exc})"
            if problem is None:
                break
            if time.monotonic() >= deadline:
                raise ServiceError(
                    f"grasp service at {self.url} is {problem}. Start it with `python -m service` "
                    f"(or `make serve`) and pass its address with --url."
                )
            time.sleep(interval)
        return self.model_info()

    def model_info(self) -> dict:
        response = self._request("GET", MODEL_PATH)
        if response.status_code != 200:
            raise ServiceError(f"GET {MODEL_PATH} answered {response.status_code}: {response.text[:200]}")
        return response.json()

    def health(self) -> dict:
        """{"live": bool, "ready": bool}: the two probes, no retries (an unreachable service raises ServiceError)."""
        try:
            live, ready = (self._http.get(path).status_code == 200 for path in (LIVE_PATH, READY_PATH))
            return {"live": live, "ready": ready}
        except httpx.TransportError as exc:
            raise ServiceError(f"grasp service at {self.url} is unreachable ({type(exc).__name__}: {exc})") from None

    def detect(self, points: np.ndarray, top_k: int = 10, **options) -> Detection:
        """Post one cloud (N×3, metres; or an open3d.geometry.PointCloud) and return the grasps in the same frame.

        `options` go to the query string as the service names them (e.g. collision_check=True).
        """
        points = np.asarray(points.points) if hasattr(points, "points") else points  # Open3D's clouds
        body = np.ascontiguousarray(np.asarray(points, dtype="<f4").reshape(-1, 3)).tobytes()
        return self._post(body, "application/octet-stream", top_k, options)

    def detect_file(self, path: str | Path, top_k: int = 10, **options) -> Detection:
        """Post a .ply, .pcd or .npy cloud, or a 16-bit .png depth image (give fx, fy, cx, cy), as it is on disk."""
        path = Path(path)
        media_type = FILE_TYPES.get(path.suffix.lower())
        if media_type is None:
            raise ValueError(f"{path}: not a file the service reads (one of {', '.join(FILE_TYPES)})")
        return self._post(path.read_bytes(), media_type, top_k, options)

    def detect_depth(
        self,
        depth: np.ndarray,
        fx: float,
        fy: float,
        cx: float,
        cy: float,
        camera_pose=None,
        top_k: int = 10,
        **options,
    ) -> Detection:
        """Post an (H, W) depth image in metres (0 or NaN: no depth) with its pinhole intrinsics (pixels) and,
        optionally, the camera's 4×4 pose in the frame the grasps should come back in."""
        buffer = io.BytesIO()
        np.save(buffer, np.asarray(depth, dtype="<f4"))
        camera = {"fx": fx, "fy": fy, "cx": cx, "cy": cy}
        if camera_pose is not None:
            camera["camera_pose"] = np.asarray(camera_pose, dtype=np.float64).reshape(-1)
        return self._post(buffer.getvalue(), "application/x-npy", top_k, {**camera, **options})

    def detect_batch(self, clouds: list, top_k: int = 10, **options) -> list[Detection]:
        """Several clouds (each N×3 or an Open3D cloud) with shared options, in one request (JSON)."""
        arrays = [np.asarray(c.points) if hasattr(c, "points") else np.asarray(c) for c in clouds]
        body = {
            "clouds": [np.asarray(a, dtype=np.float32).reshape(-1, 3).tolist() for a in arrays],
            "top_k": top_k,
            **{k: (v.tolist() if isinstance(v, np.ndarray) else v) for k, v in options.items() if v is not None},
        }
        data, latency = self._send(BATCH_PATH, json=body)
        return [_detection(result, latency, data.get("timings", {})) for result in data["results"]]

    def _post(self, body: bytes, media_type: str, top_k: int, options: dict) -> Detection:
        params = {"top_k": top_k, **{k: _query_value(v) for k, v in options.items() if v is not None}}
        data, latency = self._send(DETECT_PATH, content=body, params=params, headers={"Content-Type": media_type})
        return _detection(data, latency, data.get("timings", {}))

    def _send(self, path: str, **kwargs) -> tuple[dict, float]:
        start = time.perf_counter()
        response = self._request("POST", path, **kwargs)
        latency = time.perf_counter() - start
        if 400 <= response.status_code < 500:
            raise RequestRejected(f"POST {path} answered {response.status_code}: {_detail(response)}")
        if response.status_code != 200:
            raise ServiceError(f"POST {path} answered {response.status_code}: {_detail(response)}")
        return response.json(), latency


def _detection(result: dict, latency: float, timings: dict) -> Detection:
    return Detection(
        grasps_from_json(result["grasps"]),
        int(result.get("points_used", 0)),
        latency,
        timings,
        result.get("warnings", []),
        result,
    )


def _detail(response: httpx.Response) -> str:
    try:
        return str(response.json().get("detail", response.text))[:300]
    except ValueError:
        return response.text[:300]


def _retry_after(response: httpx.Response, default: float) -> float:
    try:
        return max(0.0, float(response.headers.get("Retry-After", default)))
    except ValueError:  # an HTTP date: not worth parsing, use our own backoff
        return default


def _query_value(value) -> str | list[str]:
    if isinstance(value, bool):
        return "true" if value else "false"
    if isinstance(value, (list, tuple, np.ndarray)):  # FastAPI reads a list as a repeated key
        return [str(float(v)) for v in value]
    return str(value)
