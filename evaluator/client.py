"""HTTP client of the grasp service: the only way the evaluator reaches the detector.

It fails fast with a clear message when the service is unreachable or not ready, retries
transient errors (connection resets, timeouts, 502/503/504) with exponential backoff that honours
Retry-After, and posts clouds in the binary form (raw little-endian float32 N×3, options in the
query string), which is smaller and faster to parse than JSON.
"""

from __future__ import annotations

import time
from dataclasses import dataclass, field

import httpx
import numpy as np

from model.geometry import Grasps

DEFAULT_URL = "http://127.0.0.1:8000"
READY_PATH = "/v2/health/ready"
MODEL_PATH = "/v2/models/gdn"
DETECT_PATH = "/detect"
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
    def __init__(self, url: str = DEFAULT_URL, timeout: float = 60.0, retries: int = 5, backoff: float = 0.5, max_backoff: float = 10.0):
        self.url = url.rstrip("/")
        self.retries = retries
        self.backoff = backoff
        self.max_backoff = max_backoff
        self._http = httpx.Client(base_url=self.url, timeout=timeout)

    def close(self) -> None:
        self._http.close()

    def __enter__(self) -> "GraspClient":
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
                problem = None if response.status_code == 200 else f"not ready (GET {READY_PATH} answered {response.status_code})"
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

    def detect(self, points: np.ndarray, top_k: int = 10, **options) -> Detection:
        """Post one cloud (N×3, metres) and return the grasps in the same frame.

        `options` go to the query string as the service names them (e.g. collision_check=True).
        """
        body = np.ascontiguousarray(np.asarray(points, dtype="<f4").reshape(-1, 3)).tobytes()
        params = {"top_k": top_k, **{k: _query_value(v) for k, v in options.items() if v is not None}}
        start = time.perf_counter()
        response = self._request("POST", DETECT_PATH, content=body, params=params, headers={"Content-Type": "application/octet-stream"})
        latency = time.perf_counter() - start
        if 400 <= response.status_code < 500:
            raise RequestRejected(f"POST {DETECT_PATH} answered {response.status_code}: {_detail(response)}")
        if response.status_code != 200:
            raise ServiceError(f"POST {DETECT_PATH} answered {response.status_code}: {_detail(response)}")
        data = response.json()
        return Detection(grasps_from_json(data["grasps"]), int(data.get("points_used", len(points))), latency, data.get("timings", {}))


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
