"""The service's contract over real HTTP: forms, frames, options, batch, metadata, metrics, ids."""

from __future__ import annotations

import hashlib
import io
import json
import os
import re
from pathlib import Path

import numpy as np
import pytest
from conftest import (
    PLATE_THICKNESS,
    REPO,
    SEEN_FROM,
    box_scene,
    card_scene,
    hand_enters_keep_out,
    lying_cylinder_scene,
    plate_scene,
    seen_faces,
)

from model.contact_normals import PadCheck
from model.geometry import Grasps, quaternion_to_matrix
from model.gripper import DEFAULT_GRIPPER, closing_region_mask, gripper_collides, hand_corners
from model.occlusion import OcclusionMap

CLOUD = box_scene(2048, seed=0)


def detect(http, cloud=CLOUD, **options):
    r = http.post("/detect", json={"points": cloud.tolist(), **options})
    assert r.status_code == 200, r.text
    return r.json()


def detect_binary(http, cloud, params) -> dict:
    """The same request as `detect`, in the binary form: float32 bytes, the options as query parameters."""
    r = http.post(
        "/detect",
        content=cloud.astype("<f4").tobytes(),
        headers={"Content-Type": "application/octet-stream"},
        params=params,
    )
    assert r.status_code == 200, r.text
    return r.json()


def as_grasps(result) -> Grasps:
    g = result["grasps"]
    return Grasps(
        np.array([x["position"] for x in g]).reshape(-1, 3),
        np.array([x["rotation"] for x in g]).reshape(-1, 3, 3),
        np.array([x["width"] for x in g]),
        np.array([x["score"] for x in g]),
    )


@pytest.fixture(scope="module")
def http(live_server):
    with live_server.client() as client:
        yield client


@pytest.fixture(scope="module")
def reference(http):
    return detect(http, top_k=10)


def test_health_and_readiness(http, live_server):
    assert http.get("/v2/health/live").json() == {"live": True}
    assert http.get("/v2/health/ready").json() == {"ready": True}
    log = live_server.log()
    assert "loaded checkpoint" in log and "warm-up done" in log


def test_response_carries_consistent_grasp_frames(reference):
    assert reference["points_received"] == reference["points_in_workspace"] == reference["points_used"] == len(CLOUD)
    assert reference["model"] and re.fullmatch(r"[0-9a-f]{64}", reference["checkpoint_hash"])
    assert set(reference["timings"]) == {
        "parse_s",
        "queue_s",
        "preprocess_s",
        "network_s",
        "decode_nms_s",
        "collision_s",
        "total_s",
    }
    assert reference["timings"]["network_s"] > 0
    grasps = reference["grasps"]
    assert 0 < len(grasps) <= 10
    scores = [g["score"] for g in grasps]
    assert scores == sorted(scores, reverse=True)
    for g in grasps:
        R = np.array(g["rotation"])
        np.testing.assert_allclose(R @ R.T, np.eye(3), atol=1e-6)
        assert np.linalg.det(R) == pytest.approx(1.0, abs=1e-6)
        np.testing.assert_allclose(R[:, 0], g["approach"], atol=1e-9)  # x = approach
        np.testing.assert_allclose(R[:, 1], g["closing"], atol=1e-9)  # y = closing
        q = np.array(g["quaternion"])
        assert q[3] >= 0 and np.linalg.norm(q) == pytest.approx(1.0)
        np.testing.assert_allclose(quaternion_to_matrix(q), R, atol=1e-6)
        assert 0 < g["width"] <= DEFAULT_GRIPPER.max_opening + 1e-9


def test_binary_forms_give_the_same_grasps_as_json(http, reference):
    raw = http.post(
        "/detect",
        params={"top_k": 10},
        content=CLOUD.astype("<f4").tobytes(),
        headers={"content-type": "application/octet-stream"},
    )
    buf = io.BytesIO()
    np.save(buf, CLOUD)
    npy = http.post(
        "/detect", params={"top_k": 10}, content=buf.getvalue(), headers={"content-type": "application/x-npy"}
    )
    for r in (raw, npy):
        assert r.status_code == 200, r.text
        assert r.json()["grasps"] == reference["grasps"]


def test_grasps_come_back_in_the_frame_of_the_posted_points(http, reference):
    shift = np.array([0.5, -0.25, 1.0], dtype=np.float32)  # exact in float32 for this cloud
    moved = as_grasps(detect(http, CLOUD + shift, top_k=10))
    ref = as_grasps(reference)
    np.testing.assert_allclose(moved.position, ref.position + shift, atol=1e-6)
    np.testing.assert_allclose(moved.rotation, ref.rotation, atol=1e-6)


def test_up_vector_rotates_the_cloud_for_the_network_and_the_grasps_back(http, reference):
    from model.detector import rotation_to_z

    up = np.array([1.0, 0.0, 0.0])
    Q = rotation_to_z(up).T  # takes the gravity-aligned frame to one where `up` is +x; a signed permutation
    assert np.all(np.isin(Q, (-1.0, 0.0, 1.0)))
    posted = (CLOUD @ Q.T).astype(np.float32)
    turned = as_grasps(detect(http, posted, top_k=10, up=up.tolist()))
    ref = as_grasps(reference)
    np.testing.assert_allclose(turned.position, ref.position @ Q.T, atol=1e-6)
    np.testing.assert_allclose(turned.rotation, np.einsum("ij,njk->nik", Q, ref.rotation), atol=1e-6)


def test_top_k_bounds_the_number_of_grasps(http):
    assert len(detect(http, top_k=1)["grasps"]) == 1
    assert len(detect(http, top_k=3)["grasps"]) <= 3


def test_workspace_crop(http):
    lo, hi = [-0.1, -0.1, 0.005], [0.1, 0.1, 0.2]  # cuts the table away, keeps the box
    result = detect(http, workspace_min=lo, workspace_max=hi)
    inside = np.all((CLOUD >= np.float32(lo)) & (CLOUD <= np.float32(hi)), axis=1).sum()
    assert result["points_received"] == len(CLOUD)
    assert result["points_in_workspace"] == result["points_used"] == inside < len(CLOUD)
    empty = detect(http, workspace_min=[5, 5, 5], workspace_max=[6, 6, 6])
    assert empty["points_in_workspace"] == empty["points_used"] == 0 and empty["grasps"] == []


def test_collision_check_drops_exactly_the_colliding_grasps(http):
    # Detector walks the NMS-ranked grasps and keeps the first top_k whose gripper holds no point. Which
    # box scene puts colliding grasps among the 100 best depends on the model (03d6e4a1's: seed 1, 4096 points).
    cloud = box_scene(4096, seed=1)
    candidates = as_grasps(detect(http, cloud, top_k=100))
    collides = gripper_collides(cloud, candidates, DEFAULT_GRIPPER)
    assert collides.any(), "the scene should make some of the 100 best candidates hit the table or the box"
    # top_k reaches past the first colliding candidate (how far down it ranks depends on the model), so the
    # walk must skip it
    free = np.flatnonzero(~collides)
    top_k = int((free < np.flatnonzero(collides)[0]).sum()) + 5
    assert len(free) >= top_k, "too few free candidates among the 100 best"
    checked = as_grasps(detect(http, cloud, top_k=top_k, collision_check=True))
    expected = candidates[free[:top_k]]
    assert len(checked) == top_k
    np.testing.assert_allclose(checked.position, expected.position, atol=1e-9)
    assert not gripper_collides(cloud, checked, DEFAULT_GRIPPER).any()


def test_a_keep_out_box_drops_exactly_the_grasps_whose_hand_would_enter_a_bin_wall(http):
    # A bin's wall 1-1.5 cm from the box's +x face, in a keep-out box: a hand closing along x would hold it, one
    # coming in from +x would pass through it.
    rng = np.random.default_rng(0)
    wall = np.column_stack([rng.uniform(0.04, 0.045, 600), rng.uniform(-0.1, 0.1, 600), rng.uniform(0.0, 0.06, 600)])
    scene = np.concatenate([CLOUD, wall.astype(np.float32)])
    box = [0.039, -0.11, -0.01, 0.046, 0.11, 0.07]
    top_k = 20
    clear = as_grasps(detect(http, scene, top_k=top_k, keep_out=box))
    candidates = as_grasps(detect(http, scene, top_k=100))
    enters = hand_enters_keep_out(candidates, [(box[:3], box[3:])])
    assert enters[: np.flatnonzero(~enters)[top_k - 1]].any(), "some candidates should reach into the wall"
    assert enters[closing_region_mask(wall, candidates, DEFAULT_GRIPPER).any(1)].all(), "as all that would hold it"
    assert len(clear) == top_k
    np.testing.assert_allclose(clear.position, candidates[np.flatnonzero(~enters)[:top_k]].position, atol=1e-9)
    # A box is 6 numbers; anything else is refused, by name.
    r = http.post("/detect", json={"points": CLOUD.tolist(), "keep_out": box[:5]})
    assert r.status_code == 422 and "keep_out" in r.text


def test_camera_position_drops_exactly_the_grasps_whose_fingers_sweep_just_behind_what_it_saw(http):
    # The box scene as a camera up and to the side sees it: its far faces are not posted.
    camera = list(SEEN_FROM)
    scene = seen_faces(CLOUD)
    top_k = 10
    candidates = as_grasps(detect(http, scene, top_k=100))
    unseen = OcclusionMap(scene, camera).swept_unseen(candidates)
    assert unseen[: np.flatnonzero(~unseen)[top_k - 1]].any(), "some of the best grasps should sweep unseen space"
    checked = detect(http, scene, top_k=top_k, camera_position=camera)
    np.testing.assert_allclose(
        as_grasps(checked).position, candidates[np.flatnonzero(~unseen)[:top_k]].position, atol=1e-9
    )
    # The binary form takes it as a repeated query parameter, with the same answer.
    binary = detect_binary(http, scene, [("top_k", top_k), *(("camera_position", v) for v in camera)])
    assert binary["grasps"] == checked["grasps"]
    # Refused by name: a camera of 2 numbers, and a band no deeper than the surface itself.
    for bad, name in (
        ({"camera_position": camera[:2]}, "camera_position"),
        ({"occlusion_depth": 0.0}, "occlusion_depth"),
    ):
        r = http.post("/detect", json={"points": scene.tolist(), "camera_position": camera, **bad})
        assert r.status_code == 422 and name in r.text, r.text


def test_complete_hidden_is_taken_in_both_forms_and_refused_without_a_camera(http):
    camera = list(SEEN_FROM)
    scene = seen_faces(CLOUD)
    guessed = detect(http, scene, top_k=10, camera_position=camera, complete_hidden=True, collision_check=True)
    binary = detect_binary(
        http,
        scene,
        [
            ("top_k", 10),
            ("complete_hidden", "true"),
            ("collision_check", "true"),
            *(("camera_position", v) for v in camera),
        ],
    )
    assert binary["grasps"] == guessed["grasps"] and len(guessed["grasps"]) > 0
    r = http.post("/detect", json={"points": scene.tolist(), "complete_hidden": True})
    assert r.status_code == 422 and "complete_hidden" in r.text and "camera_position" in r.text, r.text
    assert http.get("/v2/health/ready").json() == {"ready": True}  # still serving


def test_antipodal_check_drops_exactly_the_grasps_whose_fingers_land_on_a_seen_slope(http):
    scene = lying_cylinder_scene()
    candidates = as_grasps(detect(http, scene, top_k=100))
    misaligned = PadCheck(scene).misaligned(candidates)
    top_k = int(np.flatnonzero(misaligned)[0]) + 5  # far enough down the ranking that some are dropped
    checked = detect(http, scene, top_k=top_k, antipodal_check=True)
    np.testing.assert_allclose(
        as_grasps(checked).position, candidates[np.flatnonzero(~misaligned)[:top_k]].position, atol=1e-9
    )
    # The binary form takes it as a query parameter, with the same answer.
    assert detect_binary(http, scene, {"top_k": top_k, "antipodal_check": "true"})["grasps"] == checked["grasps"]
    # Not a yes or no: refused by name.
    r = http.post("/detect", json={"points": scene.tolist(), "antipodal_check": "perhaps"})
    assert r.status_code == 422 and "antipodal_check" in r.text, r.text


def test_outline_check_drops_exactly_the_grasps_whose_pads_meet_a_seen_faces_outline_askew(http):
    scene, card = card_scene()
    crop = {"workspace_min": [-0.15, -0.15, 0.002], "workspace_max": [0.15, 0.15, 0.3]}
    candidates = as_grasps(detect(http, scene, top_k=100, **crop))
    misaligned = PadCheck(card, outlines=True).misaligned(candidates)
    top_k = int(np.flatnonzero(misaligned)[0]) + 5
    checked = detect(http, scene, top_k=top_k, outline_check=True, **crop)
    np.testing.assert_allclose(
        as_grasps(checked).position, candidates[np.flatnonzero(~misaligned)[:top_k]].position, atol=1e-9
    )
    box = [(name, v) for name, corner in crop.items() for v in corner]  # a list: one query parameter per value
    binary = detect_binary(http, scene, [("top_k", top_k), ("outline_check", "true"), *box])
    assert binary["grasps"] == checked["grasps"]


def test_a_flat_object_gets_grasps_backed_off_from_the_table_with_a_warning(http):
    """At the evaluator's 2 mm margin: the plate's table is sampled 7.7 mm apart, so with none a finger can pass
    between its points into the table (at 5 mm back, one did)."""
    scene = plate_scene()
    box = {"workspace_min": [-0.25, -0.25, 0.002], "workspace_max": [0.25, 0.25, 0.3]}
    result = detect(http, scene, top_k=10, collision_check=True, collision_margin=0.002, **box)
    assert [w["code"] for w in result["warnings"]] == ["backed_off"]
    g = as_grasps(result)
    assert len(g) > 0 and not gripper_collides(scene, g, DEFAULT_GRIPPER, margin=0.002).any()
    assert (closing_region_mask(scene[scene[:, 2] > 0.002], g, DEFAULT_GRIPPER).sum(1) >= 10).all()
    lowest = hand_corners(g)[:, :, 2].min()
    assert 0 < lowest < PLATE_THICKNESS, "the fingers reach below the plate's top and stay above the table"
    # Without the collision check the candidates come back as they are, with no warning.
    assert detect(http, scene, top_k=10, **box)["warnings"] == []


def test_max_opening_limits_widths(http):
    result = detect(http, top_k=10, max_opening=0.06)
    assert len(result["grasps"]) == 10, "a narrow opening must still give top_k grasps when that many fit"
    assert all(g["width"] <= 0.06 for g in result["grasps"])
    assert max(g["width"] for g in detect(http, top_k=10)["grasps"]) > 0.06, "the limit should drop some grasps"


def test_batch_matches_single_requests(http, reference):
    other = box_scene(1500, seed=1)
    r = http.post("/detect/batch", json={"clouds": [CLOUD.tolist(), other.tolist()], "top_k": 10})
    assert r.status_code == 200, r.text
    body = r.json()
    assert len(body["results"]) == 2 and body["checkpoint_hash"] == reference["checkpoint_hash"]
    for result, single in zip(body["results"], (reference, detect(http, other, top_k=10))):
        assert result["points_used"] == single["points_used"]
        a, b = as_grasps(result), as_grasps(single)
        assert len(a) == len(b)
        np.testing.assert_allclose(a.position, b.position, atol=1e-5)
        np.testing.assert_allclose(a.score, b.score, atol=1e-5)


def test_model_metadata(http, reference):
    meta = http.get("/v2/models/gdn").json()
    checkpoint = Path(os.environ.get("GDN_CHECKPOINT") or REPO / "model" / "checkpoints" / "default")
    weights_sha = hashlib.sha256((checkpoint / "model.safetensors").read_bytes()).hexdigest()
    config = json.loads((checkpoint / "config.json").read_text())
    assert meta["name"] == "gdn" and meta["checkpoint_hash"] == weights_sha == reference["checkpoint_hash"]
    assert meta["gripper"] == config["gripper"]
    ny, nz = config["network"]["grid"]
    assert (meta["grid"]["ny"], meta["grid"]["nz"], meta["grid"]["cells"]) == (ny, nz, ny * nz)
    assert meta["config"]["num_points"] == config["network"]["num_points"]
    assert meta["min_points"] == config["network"]["subsample"][-1]
    assert isinstance(meta["model_card"], dict) and meta["model_card"].get("name")
    assert meta["inputs"] == [{"name": "points", "datatype": "FP32", "shape": [-1, 3]}]


def _metric(text: str, name: str, **labels) -> float:
    """Sum of the samples of `name` whose labels include `labels`."""
    total, found = 0.0, False
    for line in text.splitlines():
        m = re.fullmatch(rf"{name}(?:\{{(.*)\}})? (\S+)", line)
        if m and all(f'{k}="{v}"' in (m.group(1) or "") for k, v in labels.items()):
            total, found = total + float(m.group(2)), True
    assert found, f"no sample {name} {labels}"
    return total


def test_metrics_count_requests_by_status_and_time_the_network(http):
    before = http.get("/metrics").text
    ok_before = (
        _metric(before, "gdn_http_requests_total", route="/detect", status="200") if 'status="200"' in before else 0.0
    )
    detect(http, top_k=1)
    assert http.post("/detect", content=b"{", headers={"content-type": "application/json"}).status_code == 400
    after = http.get("/metrics")
    assert after.headers["content-type"].startswith("text/plain")
    text = after.text
    assert _metric(text, "gdn_http_requests_total", route="/detect", status="200") == ok_before + 1
    assert _metric(text, "gdn_http_requests_total", route="/detect", status="400") >= 1
    assert _metric(text, "gdn_http_request_duration_seconds_count", route="/detect") >= 2
    assert _metric(text, "gdn_inference_stage_seconds_count", stage="network") >= 1
    assert _metric(text, "gdn_inference_stage_seconds_sum", stage="network") > 0
    assert _metric(text, "gdn_http_requests_in_flight") >= 1  # this very request
    assert _metric(text, "gdn_inferences_admitted") == 0


def test_request_id_is_echoed_or_made_and_logged(http, live_server):
    r = http.get("/v2/models/gdn", headers={"X-Request-ID": "robot-7:cycle-42"})
    assert r.headers["x-request-id"] == "robot-7:cycle-42"
    made = http.get("/v2/models/gdn").headers["x-request-id"]
    assert re.fullmatch(r"[0-9a-f]{32}", made)
    unsafe = http.get("/v2/models/gdn", headers={"X-Request-ID": "x" * 500}).headers["x-request-id"]
    assert re.fullmatch(r"[0-9a-f]{32}", unsafe)
    bad = http.post("/detect", content=b"{", headers={"content-type": "application/json", "X-Request-ID": "bad-body-1"})
    assert bad.headers["x-request-id"] == bad.json()["request_id"] == "bad-body-1"
    assert live_server.wait_for_log(r"\[robot-7:cycle-42\] GET /v2/models/gdn 200")
    assert live_server.wait_for_log(r"\[bad-body-1\] POST /detect 400")


def test_openapi_json_is_in_sync_and_states_the_frame(http):
    served = http.get("/openapi.json").json()
    on_disk = json.loads((REPO / "openapi.json").read_text())
    assert served == on_disk, "openapi.json is out of sync with the app: run `python -m service.openapi`"
    assert "x axis = approach" in served["info"]["description"]
    schemas = served["components"]["schemas"]
    assert "frame of the points" in schemas["Grasp"]["properties"]["position"]["description"]
    assert "approach (x), closing (y)" in schemas["Grasp"]["properties"]["rotation"]["description"]
    body = served["paths"]["/detect"]["post"]["requestBody"]["content"]
    assert set(body) == {
        "application/json",
        "application/octet-stream",
        "application/x-npy",
        "application/x-ply",
        "application/x-pcd",
        "image/png",
    }
    points = schemas["DetectRequest"]["properties"]["points"]
    assert points["minItems"] == served_min_points(http) and points["maxItems"] == 200_000


def served_min_points(http) -> int:
    return http.get("/v2/models/gdn").json()["min_points"]
