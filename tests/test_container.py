"""The container image and docker/compose.yaml, for real: Podman builds the image, podman-compose
brings the compose file up, and the service in the container answers /detect.

Opt-in (it takes minutes the first time and installs Podman): GDN_CONTAINER_TESTS=1, as root.
test_replicas_behind_the_load_balancer does the same for the `replicas` profile (2 replicas behind
HAProxy): requests reach both, a replica's 503 passes through, SIGTERM on one loses no request.

    GDN_CONTAINER_TESTS=1 .venv/bin/python -m pytest -m container -s tests/test_container.py

What it does (docker/README.md says the same for a person):
  1. bash docker/podman-setup.sh     Podman, runc, podman-compose, the local base images (cached)
  2. pip download torch==2.13.0 --no-deps -d docker/wheels   the CPU wheel into the build context
  3. podman-compose build (GDN_TORCH_SOURCE=wheels), then up -d on a free host port
  4. polls GET /v2/health/ready on 127.0.0.1, POSTs a cloud to /detect, checks the grasps
     (and against the in-process Detector on the same cloud when torch is installed here),
     runs `podman healthcheck run`, checks the user is not root
  5. podman-compose down (always)
Timings are printed (run with -s) and, when GDN_CONTAINER_REPORT names a file, written there.
"""

from __future__ import annotations

import hashlib
import json
import os
import shutil
import socket
import subprocess
import sys
import threading
import time
from pathlib import Path

import numpy as np
import pytest

from model.gripper import DEFAULT_GRIPPER

ROOT = Path(__file__).resolve().parents[1]
DOCKER = ROOT / "docker"
STATE = Path(os.environ.get("GDN_PODMAN_DIR", "/tmp/gdn-podman"))
WHEELS = DOCKER / "wheels"
TORCH_VERSION = "2.13.0"
READY_TIMEOUT_S = float(os.environ.get("GDN_CONTAINER_READY_TIMEOUT", "300"))

pytestmark = [
    pytest.mark.container,
    pytest.mark.slow,
    pytest.mark.timeout(1800),
    pytest.mark.skipif(
        os.environ.get("GDN_CONTAINER_TESTS") != "1",
        reason="container test is opt-in: GDN_CONTAINER_TESTS=1 (builds and runs the image with Podman)",
    ),
]

TIMINGS: dict[str, float | str] = {}


def _run(
    cmd: list[str], *, env: dict, cwd: Path = ROOT, timeout: float = 1200, check: bool = True, log: Path | None = None
) -> subprocess.CompletedProcess:
    proc = subprocess.run(cmd, cwd=cwd, env=env, timeout=timeout, capture_output=True, text=True)
    if log is not None:
        log.write_text(f"$ {' '.join(cmd)}\n--- stdout\n{proc.stdout}\n--- stderr\n{proc.stderr}")
    if check and proc.returncode != 0:
        raise AssertionError(
            f"{' '.join(cmd)} exited {proc.returncode}\n--- stdout (tail)\n{proc.stdout[-4000:]}"
            f"\n--- stderr (tail)\n{proc.stderr[-4000:]}"
        )
    return proc


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def _podman_env() -> dict:
    """The environment docker/podman-setup.sh prepares (env.sh), on top of ours."""
    out = subprocess.run(
        ["bash", "-c", f"source {STATE / 'env.sh'} && env -0"], capture_output=True, check=True
    ).stdout.decode()
    return dict(item.split("=", 1) for item in out.split("\0") if "=" in item)


@pytest.fixture(scope="module")
def podman_env() -> dict:
    if os.geteuid() != 0:
        pytest.skip("the container test runs Podman as root")
    t = time.perf_counter()
    _run(
        ["bash", str(DOCKER / "podman-setup.sh")],
        env=dict(os.environ),
        timeout=900,
        log=STATE.parent / "gdn-podman-setup.log" if STATE.parent.is_dir() else None,
    )
    TIMINGS["setup_s (podman-setup.sh; base images cached after the first run)"] = round(time.perf_counter() - t, 1)
    env = _podman_env()
    assert shutil.which("podman-compose", path=env["PATH"]), "podman-setup.sh did not install podman-compose"
    return env


@pytest.fixture(scope="module")
def torch_wheel() -> Path:
    wheels = sorted(WHEELS.glob(f"torch-{TORCH_VERSION}*.whl"))
    if not wheels:
        _run(
            [sys.executable, "-m", "pip", "download", f"torch=={TORCH_VERSION}", "--no-deps", "-d", str(WHEELS)],
            env=dict(os.environ),
            timeout=900,
        )
        wheels = sorted(WHEELS.glob(f"torch-{TORCH_VERSION}*.whl"))
    assert wheels, f"no torch {TORCH_VERSION} wheel in {WHEELS}"
    assert "+cpu" in wheels[0].name, f"{wheels[0].name} is not the CPU build"
    return wheels[0]


@pytest.fixture(scope="module")
def stack(podman_env: dict, torch_wheel: Path):
    """Build with podman-compose, bring the compose file up from docker/, yield, tear down."""
    weights = ROOT / "model" / "checkpoints" / "default" / "model.safetensors"
    assert weights.is_file(), f"no shipped checkpoint at {weights}: the image would have nothing to serve"
    project = f"gdntest{os.getpid()}"
    port = _free_port()
    env = {**podman_env, "GDN_TORCH_SOURCE": "wheels", "GDN_HOST_PORT": str(port), "GDN_TORCH_THREADS": "1"}
    compose = ["podman-compose", "-p", project, "-f", "compose.yaml"]

    t = time.perf_counter()
    _run([*compose, "build", "service"], env=env, cwd=DOCKER, timeout=1500, log=STATE / "last-build.log")
    TIMINGS["image_build_s"] = round(time.perf_counter() - t, 1)
    image = "localhost/gdn-grasp-service:latest"
    size = int(_run(["podman", "image", "inspect", "--format", "{{.Size}}", image], env=env).stdout.strip())
    TIMINGS["image_size_mb"] = round(size / 1e6, 1)

    try:
        t = time.perf_counter()
        _run([*compose, "up", "-d"], env=env, cwd=DOCKER, timeout=300)
        names = _run(
            ["podman", "ps", "-a", "--filter", f"label=io.podman.compose.project={project}", "--format", "{{.Names}}"],
            env=env,
        ).stdout.split()
        assert len(names) == 1, f"expected one container (eval is behind a profile), got {names}"
        yield {"env": env, "port": port, "container": names[0], "image": image, "up_started": t, "compose": compose}
    finally:
        # a graceful stop first: SIGTERM reaches uvicorn as PID 1 (exec-form CMD), which drains
        # and exits at once when idle; a command that swallowed it would take stop_grace_period
        t_stop = time.perf_counter()
        stopped = _run([*compose, "stop"], env=env, cwd=DOCKER, timeout=120, check=False)
        TIMINGS["graceful_stop_s"] = round(time.perf_counter() - t_stop, 1)
        logs = _run(["podman", "logs", "--tail", "200", f"{project}_service_1"], env=env, check=False)
        (STATE / "last-service.log").write_text(logs.stdout + logs.stderr)
        t_down = time.perf_counter()
        _run([*compose, "down", "-t", "0", "-v"], env=env, cwd=DOCKER, timeout=300, check=False)
        TIMINGS["down_s"] = round(time.perf_counter() - t_down, 1)
        left = _run(
            ["podman", "ps", "-a", "--filter", f"label=io.podman.compose.project={project}", "--format", "{{.Names}}"],
            env=env,
            check=False,
        ).stdout.split()
        _report()
        assert not left, f"containers left after down: {left}"
        assert stopped.returncode == 0 and TIMINGS["graceful_stop_s"] < 20, (
            f"graceful stop took {TIMINGS['graceful_stop_s']} s (rc {stopped.returncode}): SIGTERM not handled?"
        )


def _report() -> None:
    text = json.dumps(TIMINGS, indent=2)
    print(f"\ncontainer test timings:\n{text}")
    if os.environ.get("GDN_CONTAINER_REPORT"):
        Path(os.environ["GDN_CONTAINER_REPORT"]).write_text(text + "\n")


def _wait_ready(stack: dict) -> dict:
    import httpx

    url = f"http://127.0.0.1:{stack['port']}/v2/health/ready"
    deadline = time.monotonic() + READY_TIMEOUT_S
    last = ""
    while time.monotonic() < deadline:
        try:
            r = httpx.get(url, timeout=5)
            if r.status_code == 200:
                TIMINGS["up_to_ready_s"] = round(time.perf_counter() - stack["up_started"], 1)
                return r.json()
            last = f"HTTP {r.status_code}: {r.text[:200]}"
        except httpx.TransportError as exc:
            last = f"{type(exc).__name__}: {exc}"
        state = _run(
            ["podman", "inspect", "--format", "{{.State.Status}}", stack["container"]], env=stack["env"], check=False
        ).stdout.strip()
        if state not in ("running", "created", "configured"):
            logs = _run(["podman", "logs", "--tail", "80", stack["container"]], env=stack["env"], check=False)
            raise AssertionError(f"container is {state!r} before ready\n{logs.stdout}{logs.stderr}")
        time.sleep(1.0)
    logs = _run(["podman", "logs", "--tail", "80", stack["container"]], env=stack["env"], check=False)
    raise AssertionError(f"not ready after {READY_TIMEOUT_S:.0f} s ({last})\n{logs.stdout}{logs.stderr}")


def _box_cloud(n: int = 2048, seed: int = 0) -> np.ndarray:
    """Points on the five visible faces of a 6 x 4 x 10 cm box standing on a table (z up)."""
    rng = np.random.default_rng(seed)
    half = np.array([0.03, 0.02, 0.05])
    centre = np.array([0.0, 0.0, 0.05])
    faces = rng.integers(0, 5, n)  # +-x, +-y, +z (the bottom rests on the table)
    uv = rng.uniform(-1.0, 1.0, (n, 3))
    axis = np.array([0, 0, 1, 1, 2])[faces]
    sign = np.array([1.0, -1.0, 1.0, -1.0, 1.0])[faces]
    uv[np.arange(n), axis] = sign
    return (centre + uv * half).astype(np.float32)


def _shipped_weights_hash() -> str | None:
    """sha256 of the shipped checkpoint's weights file, as the service reports it."""
    weights = ROOT / "model" / "checkpoints" / "default" / "model.safetensors"
    return hashlib.sha256(weights.read_bytes()).hexdigest() if weights.is_file() else None


def test_image_and_compose(stack: dict) -> None:
    import httpx

    ready = _wait_ready(stack)
    base = f"http://127.0.0.1:{stack['port']}"
    env = stack["env"]

    # the image: non-root user, exec-form command, HEALTHCHECK kept in the image config
    cfg = json.loads(
        _run(["podman", "image", "inspect", "--format", "{{json .Config}}", stack["image"]], env=env).stdout
    )
    assert cfg.get("User") not in (None, "", "root", "0"), cfg.get("User")
    assert cfg.get("Cmd") == ["python", "-m", "service"], cfg.get("Cmd")
    health = json.loads(
        _run(["podman", "image", "inspect", "--format", "{{json .HealthCheck}}", stack["image"]], env=env).stdout
        or "null"
    )
    assert health and "/v2/health/ready" in " ".join(health.get("Test", [])), health
    uid = _run(["podman", "exec", stack["container"], "id", "-u"], env=env).stdout.strip()
    assert uid != "0", "the service runs as root"

    # /detect on a real cloud
    meta = httpx.get(f"{base}/v2/models/gdn", timeout=30).json()
    points = _box_cloud()
    t = time.perf_counter()
    r = httpx.post(f"{base}/detect", json={"points": points.tolist(), "top_k": 10}, timeout=120)
    TIMINGS["detect_json_2048_s"] = round(time.perf_counter() - t, 3)
    assert r.status_code == 200, r.text[:500]
    assert r.headers.get("x-request-id")
    body = r.json()
    grasps = body["grasps"]
    TIMINGS["detect_grasps"] = len(grasps)
    TIMINGS["detect_server_timings"] = json.dumps(body.get("timings", {}))
    assert 1 <= len(grasps) <= 10, f"{len(grasps)} grasps for a box"
    assert body["points_received"] == len(points)
    assert 0 < body["points_used"] <= len(points)
    assert body["checkpoint_hash"] and body["checkpoint_hash"] == meta.get("checkpoint_hash", body["checkpoint_hash"])
    shipped = _shipped_weights_hash()
    if shipped is not None:
        assert body["checkpoint_hash"] == shipped, "the container does not serve the shipped checkpoint"

    scores = [g["score"] for g in grasps]
    assert scores == sorted(scores, reverse=True) and np.isfinite(scores).all()
    lo, hi = points.min(0) - 0.15, points.max(0) + 0.15
    for g in grasps:
        R = np.asarray(g["rotation"])
        assert np.allclose(R @ R.T, np.eye(3), atol=1e-4) and np.linalg.det(R) == pytest.approx(1.0, abs=1e-4)
        assert np.allclose(g["approach"], R[:, 0], atol=1e-5) and np.allclose(g["closing"], R[:, 1], atol=1e-5)
        q = np.asarray(g["quaternion"])
        assert np.linalg.norm(q) == pytest.approx(1.0, abs=1e-5) and q[3] >= 0
        p = np.asarray(g["position"])
        assert ((p >= lo) & (p <= hi)).all(), f"grasp at {p} far from the cloud"
        assert 0.0 <= g["width"] <= DEFAULT_GRIPPER.max_opening + 1e-6

    # the same cloud in-process, with the same checkpoint: the container serves the same model
    try:
        from model.detector import Detector
    except ImportError:  # no torch on this machine: the checks above stand alone
        TIMINGS["in_process_compare"] = "skipped (no torch here)"
    else:
        det = Detector.load(None).detect(points, top_k=10)
        ours = np.asarray([g["position"] for g in grasps])
        theirs = det.grasps.position
        assert len(ours) == len(theirs), (len(ours), len(theirs))
        # the best grasp agrees to a millimetre (same wheel of torch, same deterministic preprocessing)
        assert np.linalg.norm(ours[0] - theirs[0]) < 1e-3, (ours[0], theirs[0])
        TIMINGS["in_process_compare"] = "same grasp count, best grasp within 1 mm"

    # the image's HEALTHCHECK, run by hand (no systemd timer runs it under Podman here)
    hc = _run(["podman", "healthcheck", "run", stack["container"]], env=env, check=False)
    assert hc.returncode == 0, f"podman healthcheck run: rc {hc.returncode} {hc.stdout} {hc.stderr}"
    assert ready  # the readiness body parsed as JSON


@pytest.mark.skipif(
    os.environ.get("GDN_CONTAINER_EVAL") != "1",
    reason="the eval profile's image is another ~1 GB build: GDN_CONTAINER_EVAL=1",
)
def test_eval_profile_runs_against_the_service(stack: dict) -> None:
    """`--profile eval`: the evaluator's image runs a short single-object task against `service`."""
    _wait_ready(stack)
    env = {**stack["env"]}
    if not sorted(WHEELS.glob("pybullet-*.whl")):  # a wheel saves a long source build, if one is at hand
        _run(
            [
                sys.executable,
                "-m",
                "pip",
                "download",
                "pybullet==3.2.7",
                "--no-deps",
                "--only-binary",
                ":all:",
                "-d",
                str(WHEELS),
            ],
            env=dict(os.environ),
            timeout=600,
            check=False,
        )
    compose = [*stack["compose"], "--profile", "eval"]
    t = time.perf_counter()
    _run([*compose, "build", "eval"], env=env, cwd=DOCKER, timeout=1500, log=STATE / "last-eval-build.log")
    TIMINGS["eval_image_build_s"] = round(time.perf_counter() - t, 1)
    size = int(
        _run(
            ["podman", "image", "inspect", "--format", "{{.Size}}", "localhost/gdn-grasp-eval:latest"], env=env
        ).stdout.strip()
    )
    TIMINGS["eval_image_size_mb"] = round(size / 1e6, 1)

    t = time.perf_counter()
    proc = _run(
        [
            *compose,
            "run",
            "--rm",
            "--no-deps",
            "eval",
            "single",
            "--url",
            "http://service:8000",
            "--trials",
            "2",
            "--workers",
            "1",
            "--out",
            "/home/gdn/results",
            "--wait-ready",
            "120",
            "--no-progress",
        ],
        env=env,
        cwd=DOCKER,
        timeout=900,
        check=False,
        log=STATE / "last-eval-run.log",
    )
    TIMINGS["eval_single_2_trials_s"] = round(time.perf_counter() - t, 1)
    assert proc.returncode == 0, f"eval exited {proc.returncode}\n{proc.stdout[-3000:]}\n{proc.stderr[-3000:]}"
    summary = [line for line in proc.stdout.splitlines() if line.startswith("single : success")]
    assert summary, proc.stdout[-2000:]
    TIMINGS["eval_single_summary"] = summary[-1]
    # trials ran (a failed grasp is the model's business; an error is the image's)
    assert summary[-1].endswith("errors 0"), proc.stdout[-3000:]


@pytest.fixture(scope="module")
def replicas(podman_env: dict, torch_wheel: Path):
    """compose.yaml's `replicas` profile: 2 service replicas (1 inference slot, no queue, so an
    overload is a replica's 503) behind the HAProxy image, up from docker/; torn down after."""
    project = f"gdnlb{os.getpid()}"
    port = _free_port()
    env = {**podman_env, "GDN_TORCH_SOURCE": "wheels", "GDN_LB_PORT": str(port), "GDN_TORCH_THREADS": "1"}
    env |= {"GDN_REPLICAS": "2", "GDN_QUEUE_SIZE": "0"}  # past 2 requests at once, a replica answers 503
    compose = ["podman-compose", "-p", project, "-f", "compose.yaml", "--profile", "replicas"]
    t = time.perf_counter()
    _run([*compose, "build", "replica", "lb"], env=env, cwd=DOCKER, timeout=1500, log=STATE / "last-lb-build.log")
    TIMINGS["replicas_build_s"] = round(time.perf_counter() - t, 1)
    try:
        _run([*compose, "up", "-d", "lb"], env=env, cwd=DOCKER, timeout=300)
        yield {"env": env, "base": f"http://127.0.0.1:{port}", "project": project}
    finally:
        for name in ("lb_1", "replica_1", "replica_2"):
            logs = _run(["podman", "logs", "--tail", "200", f"{project}_{name}"], env=env, check=False)
            (STATE / f"last-{name}.log").write_text(logs.stdout + logs.stderr)
        _run([*compose, "down", "-t", "0", "-v"], env=env, cwd=DOCKER, timeout=300, check=False)
        _report()


def test_replicas_behind_the_load_balancer(replicas: dict) -> None:
    """Requests reach both replicas; a replica's 503 passes through; SIGTERM on one loses none."""
    from concurrent.futures import ThreadPoolExecutor

    import httpx

    base, env = replicas["base"], replicas["env"]
    body = {"points": _box_cloud(1024).tolist(), "top_k": 5}
    # Both replicas ready: the balancer's readiness answers come from two servers.
    served: set[str] = set()
    deadline = time.monotonic() + READY_TIMEOUT_S
    while len(served) < 2 and time.monotonic() < deadline:
        try:
            r = httpx.get(f"{base}/v2/health/ready", timeout=5)
            if r.status_code == 200:
                served.add(r.headers["x-served-by"])
        except httpx.TransportError:
            pass
        time.sleep(0.5)
    assert len(served) == 2, f"ready replicas seen through the balancer: {served}"

    with httpx.Client(base_url=base, timeout=120) as http:
        answers = [http.post("/detect", json=body) for _ in range(6)]
    assert all(r.status_code == 200 and r.json()["grasps"] for r in answers), [r.status_code for r in answers]
    assert len({r.headers["x-served-by"] for r in answers}) == 2, "one replica took every request"

    # More requests at once than the 2 inference slots: a replica's own 503 + Retry-After reaches
    # the client (X-Served-By: a replica answered it, not the balancer).
    with ThreadPoolExecutor(6) as pool:
        burst = list(pool.map(lambda _: httpx.post(f"{base}/detect", json=body, timeout=120), range(6)))
    refused = [r for r in burst if r.status_code == 503]
    assert refused and all(r.headers.get("retry-after") and r.headers.get("x-served-by") for r in refused)
    assert all(r.status_code in (200, 503) for r in burst), [r.status_code for r in burst]

    # SIGTERM on one replica (podman stop) while requests keep coming, one at a time: none is lost.
    statuses: list[int] = []
    enough = threading.Event()

    def keep_asking() -> None:
        with httpx.Client(base_url=base, timeout=120) as http:
            while not enough.is_set():
                statuses.append(http.post("/detect", json=body).status_code)

    with ThreadPoolExecutor(1) as pool:
        asking = pool.submit(keep_asking)
        time.sleep(1.0)
        t = time.perf_counter()
        _run(["podman", "stop", "-t", "35", f"{replicas['project']}_replica_1"], env=env, timeout=120)
        TIMINGS["replica_sigterm_stop_s"] = round(time.perf_counter() - t, 1)
        n_at_stop = len(statuses)
        deadline = time.monotonic() + 120
        while len(statuses) < n_at_stop + 3 and not asking.done() and time.monotonic() < deadline:
            time.sleep(0.2)  # a few more once it is gone
        enough.set()
        asking.result(timeout=300)
    TIMINGS["requests_across_the_stop"] = len(statuses)
    assert statuses and all(s == 200 for s in statuses), statuses
    assert len(statuses) > n_at_stop, "no request after the replica stopped"
    with httpx.Client(base_url=base, timeout=120) as http:
        after = [http.post("/detect", json=body) for _ in range(3)]
    assert all(r.status_code == 200 for r in after) and len({r.headers["x-served-by"] for r in after}) == 1
