"""`python -m service` as a user runs it: --help, the flags over GDN_*, and bad arguments."""

from __future__ import annotations

import contextlib
import os
import subprocess
import sys
import time

import httpx
import pytest
from conftest import READY_TIMEOUT_S, REPO, free_port


def run_cli(*args: str, **env: str) -> subprocess.CompletedProcess:
    clean = {k: v for k, v in os.environ.items() if not k.startswith("GDN_")}
    return subprocess.run(
        [sys.executable, "-m", "service", *args],
        cwd=REPO,
        env={**clean, **env},
        check=False,
        capture_output=True,
        text=True,
        timeout=60,
    )


def test_help_prints_usage_with_defaults_and_starts_nothing():
    proc = run_cli("--help", GDN_PORT="8123")
    assert proc.returncode == 0, proc.stderr
    assert "usage: gdn-serve" in proc.stdout and "--checkpoint" in proc.stdout
    # The default shown is the one in force: the variable's value, else the built-in one.
    assert "(default: 8123)" in proc.stdout and "(default: 127.0.0.1)" in proc.stdout
    assert "Uvicorn running" not in proc.stdout + proc.stderr


@pytest.mark.parametrize(
    "args, env, named",
    [
        (["--port", "abc"], {}, "argument --port (or GDN_PORT)"),
        (["--port", "70000"], {}, "argument --port (or GDN_PORT)"),
        ([], {"GDN_PORT": "-1"}, "argument --port (or GDN_PORT)"),
        (["--checkpoint", "/no/such/checkpoint"], {}, "argument --checkpoint (or GDN_CHECKPOINT): no such folder"),
        (["--log-level", "loud"], {}, "argument --log-level (or GDN_LOG_LEVEL)"),
        ([], {"GDN_MAX_POINTS": "many"}, "GDN_MAX_POINTS"),
        ([], {"GDN_DEVICE": "tpu"}, "GDN_DEVICE"),
        (["--portt", "1"], {}, "unrecognized arguments: --portt"),
    ],
)
def test_a_bad_argument_exits_2_with_one_line_naming_it(args, env, named):
    proc = run_cli(*args, **env)
    assert proc.returncode == 2 and "Traceback" not in proc.stderr
    last = proc.stderr.strip().splitlines()[-1]
    assert last.startswith("gdn-serve: error: ") and named in last, proc.stderr


def test_flags_override_the_environment(tmp_path):
    port = free_port()
    clean = {k: v for k, v in os.environ.items() if not k.startswith("GDN_")}
    env = {**clean, "GDN_PORT": str(free_port()), "GDN_HOST": "0.0.0.0", "GDN_TORCH_THREADS": "1"}
    checkpoint = REPO / "model" / "checkpoints" / "default"
    with open(tmp_path / "server.log", "wb") as log:
        process = subprocess.Popen(
            [
                sys.executable,
                "-m",
                "service",
                "--host",
                "127.0.0.1",
                "--port",
                str(port),
                "--checkpoint",
                str(checkpoint),
            ],
            cwd=REPO,
            env=env,
            stdout=log,
            stderr=subprocess.STDOUT,
        )
    try:
        deadline, status = time.monotonic() + READY_TIMEOUT_S, None
        while time.monotonic() < deadline and process.poll() is None and status != 200:
            with contextlib.suppress(httpx.TransportError):
                status = httpx.get(f"http://127.0.0.1:{port}/v2/health/ready", timeout=2).status_code
            time.sleep(0.1)
        assert status == 200, (tmp_path / "server.log").read_text()
        metadata = httpx.get(f"http://127.0.0.1:{port}/v2/models/gdn", timeout=10).json()
        assert metadata["checkpoint_hash"]
    finally:
        process.terminate()
        process.wait(30)


THREADS_PROBE = """
import os, service
import torch
from service.observability import Metrics
from service.settings import Settings
from service.state import ServiceState
ServiceState(Settings(), Metrics()).load()
print(torch.get_num_threads(), os.environ["OPENBLAS_NUM_THREADS"], os.environ["OMP_WAIT_POLICY"])
"""


@pytest.mark.parametrize("env, expected", [({}, "1 1 PASSIVE"), ({"GDN_TORCH_THREADS": "2"}, "2 1 PASSIVE")])
def test_a_loaded_service_runs_one_torch_and_one_blas_thread_unless_told(env, expected):
    clean = {
        k: v
        for k, v in os.environ.items()
        if not k.startswith("GDN_") and k not in ("OMP_WAIT_POLICY", "OPENBLAS_NUM_THREADS", "OMP_NUM_THREADS")
    }
    proc = subprocess.run(
        [sys.executable, "-c", THREADS_PROBE],
        cwd=REPO,
        env={**clean, **env},
        capture_output=True,
        text=True,
        timeout=120,
    )
    assert proc.returncode == 0, proc.stderr[-2000:]
    assert proc.stdout.split("\n")[-2] == expected


def test_a_cuda_device_that_is_not_there_stops_startup_naming_it():
    import torch

    if torch.cuda.is_available():
        pytest.skip("a CUDA device is present: the service would start on it")
    proc = run_cli("--port", str(free_port()), GDN_DEVICE="cuda", GDN_TORCH_THREADS="1")
    assert proc.returncode != 0
    assert "cannot serve: device 'cuda' asked for, but torch sees no CUDA device" in proc.stdout + proc.stderr
