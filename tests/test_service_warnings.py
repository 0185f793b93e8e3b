"""Silent nonsense made loud: millimetres, flat or degenerate clouds and a wrong `up`, over real HTTP."""

from __future__ import annotations

import numpy as np
import pytest
from conftest import box_scene, serve

CLOUD = box_scene(2048, seed=0)
# The same scene seen by a camera 0.6 m above the table looking down, in the camera's frame (z forward).
CAMERA_ROTATION = np.array([[1, 0, 0], [0, -1, 0], [0, 0, -1]], dtype=np.float32)
IN_CAMERA_FRAME = (CLOUD - np.float32([0, 0, 0.6])) @ CAMERA_ROTATION


@pytest.fixture(scope="module")
def http(live_server):
    with live_server.client() as client:
        yield client


def codes(http, cloud, **options) -> list[str]:
    r = http.post("/detect", json={"points": cloud.tolist(), "top_k": 3, **options})
    assert r.status_code == 200, r.text
    warnings = r.json()["warnings"]
    assert all(w["message"] for w in warnings)
    return [w["code"] for w in warnings]


def wide_box_on_a_sparse_table(seed: int = 0) -> np.ndarray:
    """A 12 x 12 x 5 cm box seen from above on a table sampled sparsely around it, as a cloud cropped near
    the objects is: the box's top face holds more points than the table, and everything else lies below it."""
    rng = np.random.default_rng(seed)
    top = np.column_stack([rng.uniform(-0.06, 0.06, (1500, 2)), np.full(1500, 0.05)])
    u, h = rng.uniform(-0.06, 0.06, 1200), rng.uniform(0.0, 0.05, 1200)
    side = np.repeat([0.06, -0.06], 600)
    sides = np.concatenate([np.column_stack([side, u, h])[:600], np.column_stack([u, side, h])[600:]])
    table = np.column_stack([rng.uniform(-0.2, 0.2, (3000, 2)), np.zeros(3000)])
    table = table[(np.abs(table[:, :2]) > 0.06).any(axis=1)][:800]
    return np.concatenate([top, sides, table]).astype(np.float32)


def flat_box_in_a_tray(seed: int = 0) -> np.ndarray:
    """A 3 cm tray (1 cm walls round a 30 cm square) on a sparsely seen table, holding an 8 cm box as tall as its
    walls, seen from above: the plane through the walls' tops and the box's top holds the most points."""
    rng = np.random.default_rng(seed)

    def square(n, lo, hi, z):  # n points on the horizontal rectangle lo..hi at height z
        return np.column_stack([rng.uniform(lo, hi, (n, 2)), np.full(n, z)])

    table = square(1500, -0.2, 0.2, 0.0)
    rims = [square(600, (-0.15, -0.15), (0.15, -0.14), 0.03), square(600, (-0.15, 0.14), (0.15, 0.15), 0.03)]
    rims += [square(600, (-0.15, -0.15), (-0.14, 0.15), 0.03), square(600, (0.14, -0.15), (0.15, 0.15), 0.03)]
    walls = np.column_stack([rng.uniform(-0.14, 0.14, 800), np.repeat([-0.14, 0.14], 400), rng.uniform(0, 0.03, 800)])
    box = square(800, -0.04, 0.04, 0.03)
    sides = np.column_stack([np.repeat([-0.04, 0.04], 200), rng.uniform(-0.04, 0.04, 400), rng.uniform(0, 0.03, 400)])
    return np.concatenate([table, *rims, walls, box, sides]).astype(np.float32)


def test_a_sound_scene_has_no_warnings(http):
    assert codes(http, CLOUD) == []
    assert codes(http, IN_CAMERA_FRAME, up=[0, 0, -1]) == []
    # The largest plane is the box's top, not a table (it spans a third of the cloud): no claim about `up`.
    assert codes(http, wide_box_on_a_sparse_table()) == []
    # The largest plane is the tray's rim, with the table under it: no claim either.
    assert codes(http, flat_box_in_a_tray()) == []


@pytest.mark.parametrize(
    "cloud, options, expected",
    [
        (CLOUD * 1000, {}, ["millimetres"]),
        (CLOUD * np.float32([1, 1, 0]), {}, ["planar"]),
        (CLOUD, {"up": [0, 0, -1]}, ["up_reversed"]),
        (CLOUD, {"up": [1, 0, 0]}, ["up_tilted"]),
        (IN_CAMERA_FRAME, {}, ["up_reversed"]),  # a camera-frame cloud posted without `up`
    ],
)
def test_usual_mistakes_are_named(http, cloud, options, expected):
    assert codes(http, cloud, **options) == expected


def test_the_warning_says_which_up_to_pass(http):
    r = http.post("/detect", json={"points": IN_CAMERA_FRAME.tolist(), "top_k": 3})
    assert "pass up = [0.0, 0.0, -1.0]" in r.json()["warnings"][0]["message"]


@pytest.mark.parametrize(
    "cloud, says",
    [
        (np.ones((500, 3), dtype=np.float32), "the same point"),
        (np.outer(np.linspace(0, 0.2, 500), [1, 2, 3]).astype(np.float32), "one line"),
    ],
)
def test_degenerate_clouds_are_refused_saying_so(http, cloud, says):
    r = http.post("/detect", json={"points": cloud.tolist()})
    assert r.status_code == 422 and says in r.json()["detail"]
    assert r.json()["errors"][0]["loc"] == ["body", "points"] and r.json()["errors"][0]["type"] == "degenerate"


def test_batch_results_carry_their_own_warnings(http):
    r = http.post("/detect/batch", json={"clouds": [CLOUD.tolist(), (CLOUD * 1000).tolist()], "top_k": 2})
    assert r.status_code == 200, r.text
    assert [[w["code"] for w in x["warnings"]] for x in r.json()["results"]] == [[], ["millimetres"]]


def test_a_search_the_collision_budget_cut_short_says_so(http, tmp_path):
    """Room for exactly top_k collision tests (GDN_MAX_COLLISION_TESTS = points x top_k): with a 1 cm clearance
    some of the 10 best candidates collide, so fewer come back, and the result says why; the default budget
    finds all 10 and says nothing."""
    ask = {"points": CLOUD.tolist(), "top_k": 10, "collision_check": True, "collision_margin": 0.01}
    roomy = http.post("/detect", json=ask).json()
    assert len(roomy["grasps"]) == 10 and roomy["warnings"] == []
    with serve(tmp_path, GDN_MAX_COLLISION_TESTS=str(len(CLOUD) * 10)) as tight:
        with tight.client() as client:
            r = client.post("/detect", json=ask)
    assert r.status_code == 200, r.text
    assert 0 < len(r.json()["grasps"]) < 10
    spent = [w for w in r.json()["warnings"] if w["code"] == "collision_budget_spent"]
    assert len(spent) == 1 and "GDN_MAX_COLLISION_TESTS" in spent[0]["message"]
