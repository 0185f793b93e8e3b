"""The service under hostile clients (issue 11), each case against a real server process.

Slow uploads, amplifying bodies, error floods, log and metrics injection, broken checkpoints, a
cut-short drain, costly requests, the OpenAPI document against what is refused, bearer auth.
One private server with a short body timeout, few reading places and API keys serves most
cases; the broken checkpoints and the drain need their own.
"""

from __future__ import annotations

import json
import re
import signal
import socket
import threading
import time
from urllib.parse import urlsplit

import httpx
import numpy as np
import psutil
import pytest
from conftest import box_scene, serve, start_server
from test_service_concurrency import SLOW, Background, wait_for_admitted

from model.checkpoint import WEIGHTS, save_checkpoint
from model.gripper import DEFAULT_GRIPPER

KEY = "test-key-1"
AUTH = {"Authorization": f"Bearer {KEY}"}
GOOD = box_scene(256, seed=3)
BODY_TIMEOUT_S = 2.0
READERS = 12


@pytest.fixture(scope="module")
def server(tmp_path_factory):
    with serve(
        tmp_path_factory.mktemp("hostile"),
        GDN_API_KEYS=f"other-key, {KEY}",
        GDN_BODY_TIMEOUT_S=str(BODY_TIMEOUT_S),
        GDN_MAX_BODY_READERS=str(READERS),
        GDN_RETRY_AFTER_S="2",
    ) as s:
        yield s


@pytest.fixture(scope="module")
def http(server):
    with server.client(headers=AUTH) as client:
        yield client


def assert_serves(http):
    r = http.post("/detect", json={"points": GOOD.tolist(), "top_k": 2})
    assert r.status_code == 200, r.text
    assert r.json()["grasps"]


def stalled_upload(url: str, declared: int = 24576, sent: bytes = b"[[0, 0, 0]") -> socket.socket:
    """A POST /detect that declares `declared` bytes, sends a few, then nothing."""
    parts = urlsplit(url)
    s = socket.create_connection((parts.hostname, parts.port), timeout=30)
    s.sendall(
        f"POST /detect HTTP/1.1\r\nHost: x\r\nAuthorization: Bearer {KEY}\r\nContent-Type: application/json\r\n"
        f"Content-Length: {declared}\r\n\r\n".encode()
        + sent
    )
    return s


def read_reply(s: socket.socket) -> bytes:
    reply = b""
    while b"\r\n\r\n" not in reply or not reply.rstrip().endswith(b"}"):
        data = s.recv(65536)
        if not data:
            break
        reply += data
    return reply


def test_stalled_uploads_neither_block_good_requests_nor_hold_forever(server, http):
    """Issue 11.1: nine stalled uploads made every good request 503 for as long as they stayed open."""
    sockets = [stalled_upload(server.url) for _ in range(9)]
    try:
        time.sleep(0.3)  # the server has seen them all
        for _ in range(3):
            assert_serves(http)
        replies = [read_reply(s) for s in sockets]  # each is cut off by the body timeout
    finally:
        for s in sockets:
            s.close()
    for reply in replies:
        assert reply.startswith(b"HTTP/1.1 408"), reply[:200]
        assert b"did not arrive within 2 s" in reply
    assert_serves(http)


def test_bodies_read_at_once_are_bounded_with_a_retryable_503(server, http):
    sockets = [stalled_upload(server.url) for _ in range(READERS)]
    try:
        deadline = time.monotonic() + 10
        while True:  # until every reading place is taken
            m = re.search(r"^gdn_bodies_reading (\S+)$", http.get("/metrics").text, re.MULTILINE)
            if float(m.group(1)) >= READERS or time.monotonic() > deadline:
                break
            time.sleep(0.02)
        refused = http.post("/detect", json={"points": GOOD.tolist()})
        assert refused.status_code == 503, refused.text
        assert refused.headers["retry-after"] == "2" and "body reading places" in refused.json()["detail"]
        assert http.get("/v2/health/live").status_code == 200
    finally:
        for s in sockets:
            s.close()
    time.sleep(0.2)  # the closed uploads give their places back
    assert_serves(http)


def peak_rss_while(pid: int, action) -> tuple[object, int]:
    """(action's result, the process's peak resident memory above its level before, in bytes)."""
    process = psutil.Process(pid)
    before = process.memory_info().rss
    peak, done = [before], threading.Event()

    def sample():
        while not done.is_set():
            peak[0] = max(peak[0], process.memory_info().rss)
            time.sleep(0.002)

    sampler = threading.Thread(target=sample, daemon=True)
    sampler.start()
    try:
        result = action()
    finally:
        done.set()
        sampler.join()
    return result, peak[0] - before


def test_json_over_the_point_limit_is_refused_before_it_is_built(server, http):
    """Issue 11.2: 4 M points of JSON took +1.5 GB and 31 s before the 422."""
    body = b'{"points": [' + b"[0,0,0]," * 3_900_000 + b"[0,0,0]]}"  # 31 MB
    r, grown = peak_rss_while(
        server.process.pid, lambda: http.post("/detect", content=body, headers={"content-type": "application/json"})
    )
    assert r.status_code == 422, r.text
    assert "more points than the limit of 200000" in r.json()["detail"]
    assert grown < 3 * len(body), f"the server grew by {grown / 1e6:.0f} MB for a {len(body) / 1e6:.0f} MB body"
    assert_serves(http)


def test_a_big_valid_json_cloud_costs_a_small_multiple_of_its_size(server, http):
    cloud = np.resize(GOOD, (200_000, 3)) + np.float32(1e-3)
    # ~12 MB, at the point limit, with every option that is an array: they are not counted as points
    options = {
        "workspace_min": [-1, -1, -1],
        "workspace_max": [1, 1, 1],
        "up": [0, 0, 1],
        "keep_out": [5, 5, 5, 6, 6, 6],
        "camera_position": [0.5, 0, 0.5],
    }
    body = json.dumps({"points": cloud.tolist(), "top_k": 1, **options}).encode()
    r, grown = peak_rss_while(
        server.process.pid, lambda: http.post("/detect", content=body, headers={"content-type": "application/json"})
    )
    assert r.status_code == 200, r.text
    assert r.json()["points_received"] == 200_000
    assert grown < 7 * len(body), f"the server grew by {grown / 1e6:.0f} MB for a {len(body) / 1e6:.0f} MB body"


def test_a_flood_of_bad_elements_gets_one_error_while_probes_answer(server, http):
    """Issue 11.3: a million bad elements built a million errors (6-20 s), stalling liveness probes."""
    body = b'{"points": [' + b"0, " * 999_999 + b"0]}"
    probes: list[int] = []

    def probe():
        with httpx.Client(base_url=server.url, timeout=5) as c:
            for _ in range(10):
                probes.append(c.get("/v2/health/live").status_code)

    t = threading.Thread(target=probe)
    t.start()
    r = http.post("/detect", content=body, headers={"content-type": "application/json"})
    t.join()
    assert r.status_code == 422, r.text
    error = r.json()
    assert error["errors"] == [{"loc": ["body", "points", 0], "msg": error["detail"], "type": "list_type"}]
    assert "points.0: Input should be a valid array" in error["detail"]
    assert probes == [200] * 10


def test_the_access_log_escapes_control_characters(server, http):
    """Issue 11.4: a percent-encoded newline forged a whole access line; ESC reached the terminal."""
    forged = "2026-12-16 05:00:00,000 INFO service.access [x] GET /admin 200 1.0 ms"
    http.get("/x%0a" + forged.replace(" ", "%20"))
    http.get("/y%1b[31mred")
    assert server.wait_for_log(r"GET /y\\x1b\[31mred 404")
    log = server.log()
    assert "\x1b" not in log
    assert not any(line.startswith(forged) for line in log.splitlines())
    assert "GET /x\\x0a" + forged + " 404" in log


def test_metric_labels_stay_bounded_whatever_the_client_sends(server, http):
    """Issue 11.5: every invented method became a label value (8.8 MB of /metrics)."""
    for i in range(20):
        http.request(f"X{i}", "/v2/health/live")
        http.get(f"/no/such/path/{i}")
    text = http.get("/metrics").text
    methods = set(re.findall(r'gdn_http_requests_total\{method="([^"]+)"', text))
    assert methods <= {"GET", "POST", "other"} and "other" in methods
    assert not re.search(r"X1\d|/no/such", text)
    assert re.search(r"^gdn_event_loop_lag_seconds_count [1-9]", text, re.MULTILINE), "the loop watcher runs"


def tiny_checkpoint(directory, nan: bool = False):
    import torch

    from model.network import GDN, named_config

    torch.manual_seed(0)
    model = GDN(named_config("tiny"))
    if nan:
        with torch.no_grad():
            for p in model.parameters():
                p.fill_(float("nan"))
    return save_checkpoint(directory, model, DEFAULT_GRIPPER, {"name": "broken" if nan else "tiny"})


def test_nan_weights_fail_startup_naming_the_file(tmp_path):
    """Issue 11.6: all-NaN weights loaded, reported ready, and answered 200 with no grasps."""
    checkpoint = tiny_checkpoint(tmp_path / "nan", nan=True)
    with pytest.raises(RuntimeError, match="exited") as failed:
        start_server(tmp_path, GDN_CHECKPOINT=str(checkpoint))
    assert f"cannot serve: {checkpoint / WEIGHTS}: tensor" in str(failed.value)
    assert "NaN or infinite values; expected finite weights" in str(failed.value)


def test_unreadable_weights_fail_startup_naming_the_file_and_what_was_expected(tmp_path):
    """Issue 11.9: a bad weights file ended 35 lines later in `SafetensorError: header too large`."""
    checkpoint = tiny_checkpoint(tmp_path / "garbage")
    (checkpoint / WEIGHTS).write_bytes(b"\xff" * 8 + b"garbage")
    with pytest.raises(RuntimeError, match="exited") as failed:
        start_server(tmp_path, GDN_CHECKPOINT=str(checkpoint))
    assert f"cannot serve: {checkpoint}: cannot load the checkpoint" in str(failed.value)
    assert f"expected {WEIGHTS} in safetensors format" in str(failed.value)


def test_a_cut_short_drain_answers_503_with_retry_after_never_500(tmp_path):
    """Issue 11.7: with GDN_SHUTDOWN_TIMEOUT_S=0.5, requests still running got 500."""
    with serve(tmp_path, GDN_SHUTDOWN_TIMEOUT_S="0.5", GDN_RETRY_AFTER_S="4") as server, server.client() as http:
        running = [Background(server.url, "/detect/batch", SLOW) for _ in range(3)]
        wait_for_admitted(http, 3)
        server.process.send_signal(signal.SIGTERM)
        answers = [b.result() for b in running]
        assert server.process.wait(60) in (0, -signal.SIGTERM)
    assert all(r.status_code in (200, 503) for r in answers), [r.status_code for r in answers]
    cut = [r for r in answers if r.status_code == 503]
    assert cut, "0.5 s cannot drain three batches of 16 clouds"
    for r in cut:
        assert r.headers["retry-after"] == "4" and "shutting down" in r.json()["detail"]
    assert "Exception in ASGI application" not in server.log()


def test_a_collision_check_over_its_budget_is_refused_by_name(server, http):
    """Issue 11.7: 200,000 points, top_k=100 and collision_check took 7.4 s; nothing bounded it."""
    cloud = np.resize(GOOD, (200_000, 3)).astype("<f4")
    r = http.post(
        "/detect",
        params={"top_k": 100, "collision_check": "true"},
        content=cloud.tobytes(),
        headers={"content-type": "application/octet-stream"},
    )
    assert r.status_code == 422, r.text
    error = r.json()
    assert (
        "collision_check on 200000 points with top_k 100 needs 20000000 point tests, over the limit of 10000000"
        in error["detail"]
    )
    assert error["errors"][0]["loc"] == ["top_k"] and error["errors"][0]["type"] == "too_costly"
    assert_serves(http)


BAD_FOR_THE_DOCUMENT = [
    ("binary not 12-byte rows", "/detect", {"content-type": "application/octet-stream"}, GOOD.tobytes()[:-4], 400),
    ("empty binary", "/detect", {"content-type": "application/octet-stream"}, b"", 422),
    (
        "inverted workspace",
        "/detect",
        {"content-type": "application/json"},
        json.dumps({"points": GOOD.tolist(), "workspace_min": [0, 0, 1], "workspace_max": [1, 1, 0]}).encode(),
        422,
    ),
    (
        "zero up in a batch",
        "/detect/batch",
        {"content-type": "application/json"},
        json.dumps({"clouds": [GOOD.tolist()], "up": [0, 0, 0]}).encode(),
        422,
    ),
    (
        "inverted workspace in a batch",
        "/detect/batch",
        {"content-type": "application/json"},
        json.dumps({"clouds": [GOOD.tolist()], "workspace_min": [0, 0, 1], "workspace_max": [1, 1, 0]}).encode(),
        422,
    ),
]


@pytest.mark.parametrize(
    "name,path,headers,content,status", BAD_FOR_THE_DOCUMENT, ids=[c[0] for c in BAD_FOR_THE_DOCUMENT]
)
def test_what_the_document_cannot_express_is_refused(server, http, name, path, headers, content, status):
    """Issue 11.8: the document accepted bodies and options that the service refuses."""
    r = http.post(path, content=content, headers=headers)
    assert r.status_code == status, r.text
    assert_serves(http)


def test_the_openapi_document_states_what_is_refused(server, http):
    doc = http.get("/openapi.json").json()
    min_points = http.get("/v2/models/gdn").json()["min_points"]
    detect = doc["paths"]["/detect"]["post"]["requestBody"]
    raw = detect["content"]["application/octet-stream"]["schema"]
    assert raw["minLength"] == 12 * min_points and raw["maxLength"] == 12 * 200_000
    assert detect["content"]["application/x-npy"]["schema"]["minLength"] > 12 * min_points
    assert "multiple of 12" in detect["description"]
    batch = doc["paths"]["/detect/batch"]["post"]["requestBody"]
    for body in (detect, batch):
        assert "workspace_min above workspace_max" in body["description"] and "shorter than 1e-6" in body["description"]
    for name in ("DetectRequest", "BatchRequest"):
        assert "at least 1e-06" in doc["components"]["schemas"][name]["properties"]["up"]["description"]


def test_a_batch_shares_one_collision_budget(server, http):
    clouds = [np.resize(GOOD, (10_000, 3)).tolist()] * 16  # each 10,000 × 100 = 1e6 tests: alone fine, 16 of them not
    r = http.post("/detect/batch", json={"clouds": clouds, "top_k": 100, "collision_check": True})
    assert r.status_code == 422, r.text
    assert "over the limit of 625000" in r.json()["detail"] and r.json()["errors"][0]["loc"] == ["top_k"]


def test_bearer_keys_guard_detection_and_metrics_but_not_health(server, http):
    with server.client() as anonymous:
        for path, method in (("/detect", "POST"), ("/detect/batch", "POST"), ("/metrics", "GET")):
            r = anonymous.request(method, path, json={"points": GOOD.tolist()})
            assert r.status_code == 401, (path, r.text)
            assert r.headers["www-authenticate"] == "Bearer" and "bearer token" in r.json()["detail"]
            wrong = anonymous.request(
                method, path, json={"points": GOOD.tolist()}, headers={"Authorization": "Bearer nope"}
            )
            assert wrong.status_code == 401
        assert anonymous.get("/v2/health/live").status_code == 200
        assert anonymous.get("/v2/health/ready").status_code == 200
        assert anonymous.get("/v2/models/gdn").status_code == 200
        doc = anonymous.get("/openapi.json").json()
    assert doc["components"]["securitySchemes"]["bearer"]["scheme"] == "bearer"
    assert (
        doc["paths"]["/detect"]["post"]["security"] == [{"bearer": []}]
        and "401" in doc["paths"]["/metrics"]["get"]["responses"]
    )
    with server.client(headers={"Authorization": "Bearer other-key"}) as other:
        assert other.get("/metrics").status_code == 200
    assert_serves(http)


def test_python_m_service_binds_loopback_unless_told(monkeypatch, server):
    from service.settings import Settings

    monkeypatch.delenv("GDN_HOST", raising=False)
    assert Settings().host == "127.0.0.1"
    assert re.search(r"Uvicorn running on http://127\.0\.0\.1:\d+", server.log())
