"""evaluator.client.GraspClient, the documented Python client, against real servers."""

from __future__ import annotations

import numpy as np
import open3d as o3d
import pytest
from conftest import REPO, box_scene, plate_scene, serve

from evaluator.client import GraspClient, RequestRejected
from service.formats import back_project

CLOUD = box_scene(2048, seed=0)
EXAMPLES = REPO / "examples"


@pytest.fixture(scope="module")
def client(live_server):
    with GraspClient(live_server.url) as c:
        yield c


def test_every_input_form_gives_the_grasps_of_the_array(client):
    reference = client.detect(CLOUD, top_k=4)
    assert len(reference.grasps) == 4 and reference.warnings == []
    as_open3d = o3d.geometry.PointCloud(o3d.utility.Vector3dVector(CLOUD.astype(np.float64)))
    np.testing.assert_array_equal(client.detect(as_open3d, top_k=4).grasps.position, reference.grasps.position)
    batch = client.detect_batch([CLOUD, as_open3d], top_k=4)
    assert [len(d.grasps) for d in batch] == [4, 4]
    np.testing.assert_array_equal(batch[1].grasps.rotation, reference.grasps.rotation)
    from_file = client.detect_file(EXAMPLES / "cloud.ply", top_k=4)
    np.testing.assert_array_equal(
        from_file.grasps.position, client.detect(np.load(EXAMPLES / "cloud.npy"), top_k=4).grasps.position
    )
    assert len(from_file.response["grasps"][0]["pose"]) == 4


def test_depth_images_as_arrays_with_a_camera_pose(client):
    depth = np.full((120, 160), 0.6, dtype=np.float32)
    depth[40:80, 60:100] = 0.52
    pose = np.array([[1, 0, 0, 0], [0, -1, 0, 0], [0, 0, -1, 0.6], [0, 0, 0, 1]], dtype=np.float64)
    got = client.detect_depth(depth, 200.0, 200.0, 79.5, 59.5, camera_pose=pose, top_k=3)
    points = back_project(depth.astype(np.float64), 200.0, 200.0, 79.5, 59.5, pose)
    expected = client.detect(points, top_k=3)
    assert len(got.grasps) == 3 and got.warnings == []
    np.testing.assert_array_equal(got.grasps.position, expected.grasps.position)


def test_refusals_and_health(client):
    assert client.health() == {"live": True, "ready": True}
    with pytest.raises(RequestRejected, match="422"):
        client.detect(np.ones((100, 3)))
    with pytest.raises(ValueError, match="not a file the service reads"):
        client.detect_file(EXAMPLES / "make_examples.py")


def test_bearer_token(tmp_path):
    with serve(tmp_path, GDN_API_KEYS="secret-1") as server:
        with GraspClient(server.url, api_key="secret-1") as client:
            assert len(client.detect(CLOUD, top_k=2).grasps) == 2
        with GraspClient(server.url) as client, pytest.raises(RequestRejected, match="401"):
            client.detect(CLOUD, top_k=2)


def test_the_evaluator_reads_no_grasp_or_a_backed_off_one_as_no_clearance_kept(client):
    """evaluator.grasping asks again with its approach test's 2 mm margin when nothing kept --clearance: what it
    reads is an empty answer or the service's `backed_off` warning."""
    from evaluator.grasping import COLLISION_MARGIN, kept_clearance

    workspace = {"workspace_min": [-0.25, -0.25, 0.002], "workspace_max": [0.25, 0.25, 0.3]}

    def ask(cloud, margin):
        return client.detect(cloud, top_k=10, collision_check=True, collision_margin=margin, **workspace)

    box = ask(CLOUD, 0.006)
    assert len(box.grasps) == 10 and kept_clearance(box)
    # The 5 mm plate: 6 mm of clearance under the fingertips leaves them above it, holding nothing; at 2 mm the
    # service backs its grasps off the table.
    kept_none = ask(plate_scene(), 0.006)
    assert len(kept_none.grasps) == 0 and not kept_clearance(kept_none)
    backed = ask(plate_scene(), COLLISION_MARGIN)
    assert len(backed.grasps) > 0 and not kept_clearance(backed)
