"""Shared fixtures: a real GDN service process on a free port, reached over real HTTP.

For any test that needs the service (the evaluator's end-to-end tests included):

    def test_something(live_server):            # session-scoped: one server for the whole run
        with live_server.client() as http:      # an httpx.Client with base_url set
            r = http.post("/detect", json={"points": cloud.tolist(), "top_k": 10})
        live_server.url                         # "http://127.0.0.1:PORT"
        live_server.log()                       # the server's stdout+stderr so far

The session server runs `python -m service` with the default settings and the shipped checkpoint,
except: bound to 127.0.0.1, 1 torch thread (the CPU is shared), and GDN_CHECKPOINT taken from
the environment when set. For other settings, start a private one (function- or module-scoped):

    with serve(tmp_path, GDN_MAX_CONCURRENT="1", GDN_QUEUE_SIZE="0") as server:
        ...

`serve` waits for /v2/health/ready (so the checkpoint is loaded and warmed up) and, on exit,
stops the process with SIGTERM (uvicorn's graceful shutdown), killing it only if it hangs.
"""

from __future__ import annotations

import contextlib
import os
import re
import shutil
import signal
import socket
import subprocess
import sys
import time
from dataclasses import dataclass
from pathlib import Path
from typing import TYPE_CHECKING

import httpx
import pytest

if TYPE_CHECKING:
    import numpy as np

REPO = Path(__file__).resolve().parent.parent
READY_TIMEOUT_S = 120.0  # torch import + checkpoint load + warm-up on a busy 2-core machine


def free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


@dataclass
class LiveServer:
    url: str
    process: subprocess.Popen
    log_path: Path

    def client(self, timeout: float = 60.0, **kwargs) -> httpx.Client:
        return httpx.Client(base_url=self.url, timeout=timeout, **kwargs)

    def log(self) -> str:
        return self.log_path.read_text(errors="replace")

    def wait_for_log(self, pattern: str, timeout: float = 10.0) -> re.Match | None:
        """The first match of `pattern` in the log, waiting for it: access lines are written after
        the response has gone out, so a client can read its answer before the line exists."""
        deadline = time.monotonic() + timeout
        while True:
            match = re.search(pattern, self.log())
            if match or time.monotonic() > deadline:
                return match
            time.sleep(0.05)

    def stop(self, timeout: float = 30.0) -> int:
        """SIGTERM, then wait; returns the exit code (killed if it does not exit in time)."""
        if self.process.poll() is None:
            self.process.send_signal(signal.SIGTERM)
            try:
                self.process.wait(timeout)
            except subprocess.TimeoutExpired:
                self.process.kill()
                self.process.wait()
        return self.process.returncode


def start_server(log_dir: Path, **env: str) -> LiveServer:
    """Start `python -m service` with GDN_* overrides and wait until it is ready."""
    port = free_port()
    # Only GDN_CHECKPOINT passes from the caller's environment: other GDN_* settings would make
    # the server differ from the defaults that the tests (and openapi.json) assume.
    inherited = {k: v for k, v in os.environ.items() if not k.startswith("GDN_") or k == "GDN_CHECKPOINT"}
    settings = {"GDN_HOST": "127.0.0.1", "GDN_PORT": str(port), "GDN_TORCH_THREADS": "1", **env}
    log_path = Path(log_dir) / f"server-{port}.log"
    with open(log_path, "wb") as log:
        process = subprocess.Popen(
            [sys.executable, "-m", "service"],
            cwd=REPO,
            env={**inherited, **settings},
            stdout=log,
            stderr=subprocess.STDOUT,
        )
    server = LiveServer(f"http://127.0.0.1:{port}", process, log_path)
    deadline = time.monotonic() + READY_TIMEOUT_S
    while time.monotonic() < deadline:
        if process.poll() is not None:
            raise RuntimeError(
                f"the service exited with {process.returncode} before it was ready:\n{server.log()[-3000:]}"
            )
        with contextlib.suppress(httpx.TransportError):
            if httpx.get(server.url + "/v2/health/ready", timeout=2).status_code == 200:
                return server
        time.sleep(0.1)
    server.stop()
    raise RuntimeError(f"the service was not ready after {READY_TIMEOUT_S:.0f} s:\n{server.log()[-3000:]}")


@contextlib.contextmanager
def serve(log_dir: Path, **env: str):
    server = start_server(log_dir, **env)
    try:
        yield server
    finally:
        server.stop()


@pytest.fixture(scope="session")
def live_server(tmp_path_factory) -> LiveServer:
    """One service process with the default settings for the whole test session."""
    with serve(tmp_path_factory.mktemp("live_server")) as server:
        yield server


def box_scene(n: int = 2048, seed: int = 0) -> np.ndarray:
    """A deterministic test cloud: a 6×4×10 cm box standing on a 30×30 cm table (z up, metres).

    float32, and every coordinate a multiple of 2⁻¹⁶, so shifting the cloud by a multiple of 2⁻⁴
    is exact in float32 (translation tests then compare like with like).
    """
    import numpy as np

    rng = np.random.default_rng(seed)
    n_table = n // 3
    table = np.column_stack([rng.uniform(-0.15, 0.15, (n_table, 2)), np.zeros(n_table)])
    half = np.array([0.03, 0.02, 0.05])
    faces = rng.integers(0, 6, n - n_table)
    box = rng.uniform(-1, 1, (n - n_table, 3))
    box[np.arange(len(box)), faces % 3] = np.where(faces < 3, -1.0, 1.0)
    box = box * half + np.array([0.0, 0.0, half[2]])
    cloud = np.concatenate([table, box])
    return (np.round(cloud * 2**16) / 2**16).astype(np.float32)


SEEN_FROM = (0.35, 0.1, 0.3)  # a camera up and to the side of box_scene's box


def seen_faces(cloud):
    """box_scene's points a camera at SEEN_FROM sees: the box's +x, +y and top faces, and the table."""
    return cloud[(cloud[:, 0] > 0.0299) | (cloud[:, 1] > 0.0199) | (cloud[:, 2] > 0.0999) | (cloud[:, 2] == 0)]


def lying_cylinder_scene(n: int = 3000, seed: int = 0, radius: float = 0.03) -> np.ndarray:
    """A 12 cm cylinder lying along x on a 30 × 30 cm table, its upper half seen from above (float32)."""
    import numpy as np

    rng = np.random.default_rng(seed)
    t, x = rng.uniform(0, np.pi, n), rng.uniform(-0.06, 0.06, n)
    cylinder = np.column_stack([x, radius * np.cos(t), radius + radius * np.sin(t)])
    table = np.column_stack([rng.uniform(-0.15, 0.15, (n // 2, 2)), np.zeros(n // 2)])
    return np.concatenate([cylinder, table]).astype(np.float32)


def thin_rod_scene(seed: int = 0) -> tuple[np.ndarray, np.ndarray]:
    """(scene, the rod's points): a 10 cm rod of 5 mm radius lying along x, its upper half seen, on a table
    seen densely around it, as a render posts them (a few hundred points of a thin object, thousands of
    table points around it). float32."""
    import numpy as np

    rng, r = np.random.default_rng(seed), THIN_ROD_RADIUS
    t, x = rng.uniform(0, np.pi, 400), rng.uniform(-0.05, 0.05, 400)
    rod = np.column_stack([x, r * np.cos(t), r + r * np.sin(t)])
    table = np.column_stack([rng.uniform(-0.07, 0.07, 3000), rng.uniform(-0.03, 0.03, 3000), np.zeros(3000)])
    table = table[(np.abs(table[:, 1]) > r) | (np.abs(table[:, 0]) > 0.05)]  # none under the rod
    return np.concatenate([rod, table]).astype(np.float32), rod.astype(np.float32)


THIN_ROD_RADIUS = 0.005  # m

CARD_HALF = (0.03, 0.02, 0.004)  # m: card_scene's card, 60 x 40 x 8 mm


def card_scene(seed: int = 0, disc: bool = False) -> tuple[np.ndarray, np.ndarray]:
    """(scene, the card's points): a 60 x 40 x 8 mm card (or, with `disc`, a disc of 30 mm radius as thick)
    lying on a 30 x 30 cm table, as a camera straight above sees it: its top face and the table around it,
    none of its sides. float32."""
    import numpy as np

    rng = np.random.default_rng(seed)
    hx, hy, hz = CARD_HALF
    top = rng.uniform(-1, 1, (3000, 2)) * [hx, hy] if not disc else rng.uniform(-1, 1, (3000, 2)) * hx
    under = (np.abs(top[:, 0]) <= hx) & (np.abs(top[:, 1]) <= hy) if not disc else np.hypot(*top.T) <= hx
    top = np.column_stack([top[under], np.full(under.sum(), 2 * hz)])
    table = np.column_stack([rng.uniform(-0.15, 0.15, (6000, 2)), np.zeros(6000)])
    if disc:
        table = table[np.hypot(table[:, 0], table[:, 1]) > hx]
    else:
        table = table[(np.abs(table[:, 0]) > hx) | (np.abs(table[:, 1]) > hy)]
    return np.concatenate([top, table]).astype(np.float32), top.astype(np.float32)


PLATE_THICKNESS = 0.0045  # m


def plate_scene() -> np.ndarray:
    """A 5 x 4.5 cm plate, 4.5 mm thick, on a 30 x 30 cm table: the shipped model centres the hand on it, where
    the fingertips dip into the table, so the collision check leaves no grasp and the service backs off.
    The thickness matters: at 5 mm f61451e9 found grasps clear of the table (5dbfd450 did not), and at 4 mm
    the cloud reads as planar (service.sanity), so a new checkpoint may need it retuned."""
    import numpy as np

    t, rng = PLATE_THICKNESS, np.random.default_rng(0)
    top = np.column_stack([rng.uniform(-0.025, 0.025, 1500), rng.uniform(-0.0225, 0.0225, 1500), np.full(1500, t)])
    side = np.column_stack([np.full(200, 0.025), rng.uniform(-0.0225, 0.0225, 200), rng.uniform(0, t, 200)])
    table = np.column_stack([rng.uniform(-0.15, 0.15, (1500, 2)), np.zeros(1500)])
    table = table[(np.abs(table[:, 0]) > 0.025) | (np.abs(table[:, 1]) > 0.0225)]
    return np.concatenate([top, side, table]).astype(np.float32)


CHROMIUM = shutil.which("chromium") or shutil.which("chromium-browser") or shutil.which("google-chrome")


def hand_enters_keep_out(grasps, keep_out) -> np.ndarray:
    """(M,) bool: the service's keep_out test, the open hand at full opening swept to its pre-grasp pose
    overlapping one of the boxes [(lower, upper), ...]: what a keep-out request must have dropped."""
    import numpy as np

    from model.gripper import DEFAULT_GRIPPER, PRE_GRASP_BACKOFF, hand_hull, hull_enters_boxes

    boxes = [(np.asarray(lo, dtype=float), np.asarray(hi, dtype=float)) for lo, hi in keep_out]
    return hull_enters_boxes(grasps, boxes, *hand_hull(DEFAULT_GRIPPER, None, PRE_GRASP_BACKOFF))


def chromium_dump_dom(url: str, profile: Path, *flags: str, timeout: float = 120) -> subprocess.CompletedProcess:
    """The DOM of `url` after headless Chromium ran its scripts (`--dump-dom`); `profile` is a fresh
    user-data folder. Every host but 127.0.0.1 resolves to nothing: a page that needs the network stays blank."""
    return subprocess.run(
        [
            CHROMIUM,
            "--headless",
            "--no-sandbox",
            "--disable-gpu",
            "--disable-dev-shm-usage",
            f"--user-data-dir={profile}",
            "--host-resolver-rules=MAP * ~NOTFOUND, EXCLUDE 127.0.0.1",
            *flags,
            "--dump-dom",
            url,
        ],
        check=False,
        capture_output=True,
        text=True,
        timeout=timeout,
    )


def run_evaluator(*args: str, env: dict | None = None, timeout: float = 300) -> subprocess.CompletedProcess:
    """`python -m evaluator ARGS` from the repository, as a user runs it (extra `env` on top of this
    process's); stdout and stderr captured as text, the exit code left to the caller."""
    return subprocess.run(
        [sys.executable, "-m", "evaluator", *args],
        cwd=REPO,
        env={**os.environ, **(env or {})},
        capture_output=True,
        text=True,
        timeout=timeout,
        check=False,
    )


def standing_cylinder_scene(camera, seed: int = 0, radius: float = 0.04, height: float = 0.1):
    """(scene, the cylinder's seen points, its unseen side's points): a standing cylinder on a 30 × 30 cm
    table, as `camera` (3,) sees it: the surfaces facing it, and the table where the cylinder does not hide
    it (the rays tested at 50 points). float32 (the unseen side float64, for distances)."""
    import numpy as np

    rng = np.random.default_rng(seed)
    t, z = rng.uniform(0, 2 * np.pi, 6000), rng.uniform(0, height, 6000)
    side = np.column_stack([radius * np.cos(t), radius * np.sin(t), z])
    facing = ((camera - side) * np.column_stack([np.cos(t), np.sin(t), np.zeros_like(t)])).sum(1) > 0
    r = radius * np.sqrt(rng.uniform(0, 1, 2000))
    a = rng.uniform(0, 2 * np.pi, 2000)
    top = np.column_stack([r * np.cos(a), r * np.sin(a), np.full(2000, height)])
    table = np.column_stack([rng.uniform(-0.15, 0.15, (6000, 2)), np.zeros(6000)])
    s = np.linspace(0, 1, 50)[None, :, None]
    rays = camera + s * (table[:, None, :] - camera)  # camera to each table point
    hidden = ((np.linalg.norm(rays[..., :2], axis=2) < radius) & (rays[..., 2] < height)).any(1)
    seen = np.concatenate([side[facing], top])
    return np.concatenate([seen, table[~hidden]]).astype(np.float32), seen.astype(np.float32), side[~facing]
