"""Schemathesis against the live service: generated requests, positive and negative, all checks.

The test runs the schemathesis CLI on the live server's /openapi.json (examples, coverage and
fuzzing phases; positive and negative data; a fixed seed and a bounded number of examples per
operation). Every response must not be a 5xx and must match the documented status codes,
content types, headers and schemas; schema-valid requests must be accepted and
schema-violating ones rejected.

(The CLI rather than the pytest plugin: schemathesis 4.32's fixture-based plugin fails on
pytest 9, 'Function' object has no attribute '_nodeid'.)

The server runs the real Detector on a small untrained checkpoint ("tiny" network config) made
here: the HTTP contract does not depend on the weights, and the shipped network's worst cases
(a max_opening that few grasps fit makes Detector measure widths for every candidate, 10-20 s
a request on this CPU) would take the run far past a minute.

This module is also the CLI's hooks module (SCHEMATHESIS_HOOKS): two things the schema cannot
state are taught to the generator rather than excused in the checks. The binary bodies (N×3
float32, .npy) get strategies that make valid clouds, and positive cases are kept only when they
respect the cross-field rules the service documents (workspace_min <= workspace_max, keep_out
boxes of 6 numbers with their lower corners below their upper ones, `up` not
zero, clouds not all one point or one line, the camera parameters only with depth images, complete_hidden only
with camera_position, and no
scene options: they may leave fewer than min_points points, refused as documented). PLY, PCD and
PNG bodies get strategies too.
"""

from __future__ import annotations

import io
import os
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
import schemathesis
from conftest import serve
from hypothesis import strategies as st
from hypothesis.extra.numpy import arrays

MIN_POINTS = 64  # at least the model's min_points; checked against the live metadata
MAX_EXAMPLES = 8
SEED = 20201116


def _clouds(max_points: int = 300):
    # unique coordinates: hypothesis likes to repeat one value, and a cloud of one point is refused (degenerate)
    coords = st.floats(-1.0, 1.0, allow_nan=False, width=32)
    return st.integers(MIN_POINTS, max_points).flatmap(
        lambda n: arrays(np.float32, (n, 3), elements=coords, unique=True)
    )


def _npy(cloud: np.ndarray) -> bytes:
    buf = io.BytesIO()
    np.save(buf, cloud)
    return buf.getvalue()


schemathesis.openapi.media_type("application/octet-stream", _clouds().map(lambda c: c.astype("<f4").tobytes()))


def _ply(cloud: np.ndarray) -> bytes:
    header = (
        f"ply\nformat binary_little_endian 1.0\nelement vertex {len(cloud)}\n"
        + "".join(f"property float {axis}\n" for axis in "xyz")
        + "end_header\n"
    )
    return header.encode() + cloud.astype("<f4").tobytes()


def _pcd(cloud: np.ndarray) -> bytes:
    header = (
        f"VERSION 0.7\nFIELDS x y z\nSIZE 4 4 4\nTYPE F F F\nCOUNT 1 1 1\nWIDTH {len(cloud)}\nHEIGHT 1\n"
        f"VIEWPOINT 0 0 0 1 0 0 0\nPOINTS {len(cloud)}\nDATA binary\n"
    )
    return header.encode() + cloud.astype("<f4").tobytes()


def _png(depth: np.ndarray) -> bytes:
    from PIL import Image

    buf = io.BytesIO()
    Image.fromarray(depth).save(buf, format="PNG")
    return buf.getvalue()


schemathesis.openapi.media_type("application/x-npy", _clouds().map(_npy))
schemathesis.openapi.media_type("application/x-ply", _clouds().map(_ply))
schemathesis.openapi.media_type("application/x-pcd", _clouds().map(_pcd))
# 16-bit depth images of 8×8 to 16×16 pixels, every pixel 0.3 to 2 m (in millimetres)
schemathesis.openapi.media_type(
    "image/png",
    st.tuples(st.integers(8, 16), st.integers(8, 16))
    .flatmap(lambda hw: arrays(np.uint16, hw, elements=st.integers(300, 2000)))
    .map(_png),
)
DEPTH_ONLY = ("fx", "fy", "cx", "cy", "camera_pose")


def _degenerate(cloud: list) -> bool:
    from service.sanity import MIN_SPREAD_M

    try:
        points = np.asarray(cloud, dtype=np.float64).reshape(-1, 3)
    except (ValueError, TypeError):
        return False  # not a cloud: the service refuses it for its own reason
    if len(points) < 3:
        return False
    spread = np.linalg.svd(points - points.mean(axis=0), compute_uv=False) / np.sqrt(len(points))
    return bool(spread[1] < MIN_SPREAD_M)


@schemathesis.hook
def filter_case(context, case):
    """Positive cases must obey the rules the schema cannot express (checked by Detector.check)."""
    if case.meta is None or case.meta.generation.mode.is_negative:
        return True
    query = case.query if isinstance(case.query, dict) else {}
    depth = case.media_type == "image/png" or (
        case.media_type == "application/x-npy" and any(k in query for k in DEPTH_ONLY)
    )
    if depth and not all(query.get(k) is not None for k in ("fx", "fy", "cx", "cy")):
        return False  # a depth image needs its intrinsics
    if not depth and any(query.get(k) is not None for k in DEPTH_ONLY):
        return False  # the camera means nothing for a cloud
    if case.media_type == "application/x-npy" and depth:
        return False  # the generated .npy bodies are clouds, not depth images
    if query.get("camera_pose") is not None:
        return False  # a pose must be rigid: random numbers are not
    for options in (case.query, case.body):
        if not isinstance(options, dict):
            continue
        lo, hi = options.get("workspace_min"), options.get("workspace_max")
        if isinstance(lo, list) and isinstance(hi, list) and any(a > b for a, b in zip(lo, hi)):
            return False
        boxes = options.get("keep_out")
        if isinstance(boxes, list) and boxes:  # 6 numbers a box, each lower corner below its upper one
            if len(boxes) % 6 or any(
                boxes[k + i] > boxes[k + 3 + i] for k in range(0, len(boxes), 6) for i in range(3)
            ):
                return False
        clouds = [options["points"]] if "points" in options else options.get("clouds") or []
        if any(_degenerate(c) for c in clouds if isinstance(c, list)):
            return False  # identical or collinear points: refused as documented (422, degenerate)
        if options.get("voxel_size") is not None or options.get("remove_table") in (True, "true"):
            return False  # they may leave fewer than min_points points: refused as documented
        up = options.get("up")
        if isinstance(up, list) and len(up) == 3 and np.linalg.norm(np.asarray(up, dtype=float)) < 1e-6:
            return False
        if options.get("complete_hidden") in (True, "true") and options.get("camera_position") is None:
            return False  # the guess needs the camera: refused as documented
    return True


@pytest.fixture(scope="module")
def tiny_server(tmp_path_factory):
    import torch

    from model.checkpoint import save_checkpoint
    from model.gripper import DEFAULT_GRIPPER
    from model.network import GDN, named_config

    torch.manual_seed(0)
    checkpoint = tmp_path_factory.mktemp("tiny_checkpoint")
    save_checkpoint(checkpoint, GDN(named_config("tiny")), DEFAULT_GRIPPER, {"name": "untrained-tiny"})
    with serve(checkpoint, GDN_CHECKPOINT=str(checkpoint)) as server:
        yield server


def test_schemathesis_finds_no_failures(tiny_server, tmp_path):
    live_server = tiny_server
    with live_server.client() as http:
        assert http.get("/v2/models/gdn").json()["min_points"] <= MIN_POINTS
    cli = Path(sys.executable).parent / "schemathesis"
    command = [
        str(cli),
        "run",
        live_server.url + "/openapi.json",
        "--mode",
        "all",
        "--phases",
        "examples,coverage,fuzzing",
        "--max-examples",
        str(MAX_EXAMPLES),
        "--seed",
        str(SEED),
        "--workers",
        "1",
        "--request-timeout",
        "60",
        "--no-shrink",
        "--report",
        "junit",
        "--report-dir",
        str(tmp_path),
    ]
    path = os.pathsep.join(p for p in (str(Path(__file__).parent), os.environ.get("PYTHONPATH")) if p)
    env = {**os.environ, "SCHEMATHESIS_HOOKS": Path(__file__).stem, "PYTHONPATH": path}
    run = subprocess.run(command, env=env, capture_output=True, text=True, timeout=600)
    print(run.stdout[-6000:])
    assert run.returncode == 0, (
        f"schemathesis failed (exit {run.returncode}):\n{run.stdout[-12000:]}\n{run.stderr[-3000:]}"
    )
