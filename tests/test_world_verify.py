"""Labels verified by physics (issue 16): real PyBullet, the project's sim gripper, a simple object.

The object is a "house": a 4 cm cube with a gable roof (ridge 1.5 cm above the walls, along x).
Closing along x squeezes the two vertical gable walls: it holds. Closing along y with the fingers
above the walls squeezes only the roof's slopes (their normals 53 degrees off the closing line,
far outside the friction cone): the object is pushed out of the fingers and slips.
"""

from dataclasses import replace

import numpy as np
import pytest
import trimesh

from evaluator.world import labels, objects, physics
from evaluator.world.labels import (
    LabelParams,
    Labels,
    _clear_when_perturbed,
    _surface,
    cached_labels,
    label_object,
    verify_labels,
)
from evaluator.world.verify import GraspWorld, light_execution, perturbed, verify_grasps
from model.geometry import Grasps, rotation_from_approach_closing
from model.gripper import DEFAULT_GRIPPER, gripper_collides

WALL, RIDGE = 0.04, 0.015  # m: cube side, roof height above the walls
QUICK = LabelParams(
    n_anchors=300,
    n_points=600,
    max_rounds=1,
    target_good=40,
    max_bad=20,
    physics_good=3,
    physics_bad=3,
    perturbations=1,
    seed=3,
)


def _convex_object(tmp_path_factory, name: str, corners: list):
    """(model, pose at rest on the table, cache folder) of the convex hull of corners."""
    root = tmp_path_factory.mktemp(name)
    trimesh.convex.convex_hull(np.array(corners)).export(root / f"{name}.obj")
    mp = pytest.MonkeyPatch()
    mp.setenv("GDN_WORLD_CACHE", str(root / "cache"))
    model = objects.load_object(objects.folder_objects(root, scale=1.0)[0])
    pose = np.array([0.0, 0.0, -model.mesh.bounds[0, 2], 0, 0, 0, 1])  # upright, bottom on the table
    return (model, pose, root / "cache"), mp


BOX = [(x, y, z) for x in (-WALL / 2, WALL / 2) for y in (-WALL / 2, WALL / 2) for z in (0.0, WALL)]


@pytest.fixture(scope="module")
def house(tmp_path_factory):
    made, mp = _convex_object(tmp_path_factory, "house", BOX + [(x, 0.0, WALL + RIDGE) for x in (-WALL / 2, WALL / 2)])
    yield made
    mp.undo()


@pytest.fixture  # per test: undoing it gives the house's cache folder back to the tests after it
def cube(tmp_path_factory):
    made, mp = _convex_object(tmp_path_factory, "cube", BOX)
    yield made
    mp.undo()


def grasp(pose, closing, fingertips_z):
    """A top-down grasp over the house's centre whose fingertips end at height fingertips_z."""
    depth = 0.04  # DEFAULT_GRIPPER.finger_depth: the centre lies half of it above the fingertips
    R = rotation_from_approach_closing(np.array([[0.0, 0, -1]]), np.array([closing], dtype=float))
    return np.array([[pose[0], pose[1], fingertips_z + depth / 2]]), R


def test_verifier_accepts_a_grasp_that_holds_and_rejects_one_that_slips(house):
    model, pose, _ = house
    holds = grasp(pose, (1, 0, 0), 0.030)  # fingers on the gable walls, palm 15 mm above the ridge
    slips = grasp(pose, (0, 1, 0), WALL + 0.003)  # fingertips 3 mm above the walls: only the roof
    position, rotation = np.concatenate([holds[0], slips[0]]), np.concatenate([holds[1], slips[1]])
    with GraspWorld(model, pose) as world:  # the evaluator's own execution
        full = [world.execute(position[i], rotation[i]) for i in range(2)]
    assert full[0].success and not full[1].success, [o.reason for o in full]
    with GraspWorld(model, pose, *light_execution(LabelParams())) as world:
        held = verify_grasps(world, position, rotation, 2, 0.005, 5.0, np.random.default_rng(0))
    np.testing.assert_array_equal(held, [3, 0])  # holds at its pose and 2 perturbed ones; slips at once


def test_hands_that_hit_the_object_when_a_little_off_are_dropped_before_physics(house):
    model, pose, _ = house
    roomy = grasp(pose, (1, 0, 0), 0.030)  # palm 15 mm above the ridge
    tight = grasp(pose, (1, 0, 0), WALL + RIDGE - 0.04 + 0.003)  # palm 3 mm above it: 5 mm off hits the roof
    g = Grasps(np.concatenate([roomy[0], tight[0]]), np.concatenate([roomy[1], tight[1]]), 0.0986, 0.0)
    assert not gripper_collides(_surface(model, pose, QUICK)[0], g, margin=QUICK.collision_margin).any()
    np.testing.assert_array_equal(_clear_when_perturbed(model, pose, g, np.arange(2), QUICK, DEFAULT_GRIPPER), [0])
    none = replace(QUICK, collision_perturbations=0)
    np.testing.assert_array_equal(_clear_when_perturbed(model, pose, g, np.arange(2), none, DEFAULT_GRIPPER), [0, 1])


def test_perturbations_have_the_stated_size_and_follow_the_seed():
    rng = np.random.default_rng(1)
    R = rotation_from_approach_closing(rng.normal(size=(5, 3)), rng.normal(size=(5, 3)))
    pos = rng.normal(size=(5, 3))
    p1, r1 = perturbed(pos, R, 4, 0.005, 5.0, np.random.default_rng(7))
    p2, r2 = perturbed(pos, R, 4, 0.005, 5.0, np.random.default_rng(7))
    np.testing.assert_array_equal(p1, p2)
    np.testing.assert_array_equal(r1, r2)
    assert not np.allclose(p1, perturbed(pos, R, 4, 0.005, 5.0, np.random.default_rng(8))[0])
    np.testing.assert_allclose(np.linalg.norm(p1 - pos[:, None], axis=-1), 0.005)
    turn = r1 @ R[:, None].transpose(0, 1, 3, 2)
    angle = np.degrees(np.arccos(np.clip((np.trace(turn, axis1=-2, axis2=-1) - 1) / 2, -1, 1)))
    np.testing.assert_allclose(angle, 5.0, atol=1e-4)
    np.testing.assert_allclose(r1 @ r1.transpose(0, 1, 3, 2), np.broadcast_to(np.eye(3), r1.shape), atol=1e-9)
    p3, _ = perturbed(pos, R, 200, 0.005, 5.0, np.random.default_rng(7), within=True)
    d = np.linalg.norm(p3 - pos[:, None], axis=-1)
    assert d.max() <= 0.005 and d.min() < 0.004  # sizes drawn inside the ball


def test_physics_labels_are_seeded_and_judged_by_physics(house):
    model, pose, _ = house
    candidates = label_object(model, pose, QUICK)
    assert candidates.n_good >= 10 and candidates.n_bad >= 5
    a, b = verify_labels(model, pose, candidates, QUICK), verify_labels(model, pose, candidates, QUICK)
    np.testing.assert_array_equal(a.grasps.position, b.grasps.position)
    np.testing.assert_array_equal(a.good, b.good)
    assert a.n_good == QUICK.physics_good and 0 < a.n_bad <= QUICK.physics_bad and a.n_executed > a.n_good * 2
    # Every label is one of the candidates; a good one was an analytic good one and holds when
    # executed again at its own pose with the lighter execution.
    cand = {tuple(np.round(p, 9)) for p in candidates.grasps.position[candidates.good]}
    assert all(tuple(np.round(p, 9)) in cand for p in a.grasps.position[a.good])
    with GraspWorld(model, pose, *light_execution(QUICK)) as world:
        assert all(world.execute(a.grasps.position[i], a.grasps.rotation[i]).success for i in np.flatnonzero(a.good))
        bad = np.flatnonzero(~a.good)
        assert not any(world.execute(a.grasps.position[i], a.grasps.rotation[i]).success for i in bad)
    c = verify_labels(model, pose, candidates, replace(QUICK, seed=4))
    assert not np.array_equal(c.grasps.position, a.grasps.position)


def test_undecided_candidates_fill_the_budget_only_with_grasps_that_hold(cube):
    model, pose, _ = cube
    on = replace(QUICK, judge_undecided=True, target_good=200, physics_good=60)
    off = replace(on, judge_undecided=False)
    # Off, nothing changes: the same candidates, the same keys as before the field existed.
    assert "judge_undecided" not in off.to_dict() and "undecided_perturbations" not in off.to_dict()
    assert on.to_dict()["judge_undecided"] is True and on.to_dict()["undecided_perturbations"] == 4
    cand_on, cand_off = label_object(model, pose, on), label_object(model, pose, off)
    np.testing.assert_array_equal(cand_on.grasps.position, cand_off.grasps.position)
    assert len(cand_off.undecided) == 0 and len(cand_on.undecided) > 50
    a, b = verify_labels(model, pose, cand_on, on), verify_labels(model, pose, cand_off, off)
    assert b.n_good < on.physics_good  # the analytic good candidates left budget over
    # The good labels gained are undecided candidates that hold again; the bad labels are unchanged.
    undecided = {tuple(np.round(p, 9)) for p in cand_on.undecided.position}
    gained = [i for i in np.flatnonzero(a.good) if tuple(np.round(a.grasps.position[i], 9)) in undecided]
    assert len(gained) == a.n_good - b.n_good > 0
    np.testing.assert_array_equal(a.grasps.position[~a.good], b.grasps.position[~b.good])
    with GraspWorld(model, pose, *light_execution(on)) as world:
        assert all(world.execute(a.grasps.position[i], a.grasps.rotation[i]).success for i in gained)


def test_label_cache_is_read_back_and_keyed_by_version_and_physics(house, monkeypatch):
    model, pose, cache = house
    params = replace(QUICK, physics_good=2, physics_bad=1)
    first = cached_labels(model, pose, params)
    files = sorted((cache / "labels").glob("house-*.npz"))
    assert len(files) == 1
    # Mark the cached file: a second call must return what is on disk, not label again.
    with np.load(files[0]) as z:
        marked = dict(z)
    marked["grasp_good"] = ~marked["grasp_good"]
    np.savez(files[0], **marked)
    again = cached_labels(model, pose, params)
    np.testing.assert_array_equal(again.good, ~first.good)
    np.testing.assert_array_equal(again.grasps.position, first.grasps.position)
    assert again.n_executed == first.n_executed
    # Another labeller version or other physics constants: another cache entry, labelled afresh.
    monkeypatch.setattr(labels, "LABELLER_VERSION", labels.LABELLER_VERSION + 1)
    np.testing.assert_array_equal(cached_labels(model, pose, params).good, first.good)
    monkeypatch.setattr(physics, "FINGER_FRICTION", physics.FINGER_FRICTION * 0.5)
    assert isinstance(cached_labels(model, pose, replace(params, physics=False)), Labels)
    assert len(list((cache / "labels").glob("house-*.npz"))) == 3  # physics=False ignores physics, its own key
    cached_labels(model, pose, params)
    assert len(list((cache / "labels").glob("house-*.npz"))) == 4
