"""Clutter scenes in the training data (evaluator/world/scene_dataset.py, build_dataset --scenes)."""

import json

import numpy as np
import pytest
from test_world_dataset import QUICK

from evaluator.world import build_dataset, export_scenes, objects, scene, scene_dataset, sources
from evaluator.world.labels import LabelParams
from model.data import GraspDataset, read_object_file
from model.geometry import Grasps, quaternion_to_matrix
from model.gripper import DEFAULT_GRIPPER, closing_region_mask, gripper_collides


def test_carried_labels_keep_each_grasp_where_it_was_on_the_object():
    rng = np.random.default_rng(3)
    g = Grasps(
        rng.normal(size=(6, 3)) * 0.05,
        quaternion_to_matrix(scene.random_quaternion(rng))[None].repeat(6, 0),
        np.full(6, 0.05),
        np.zeros(6),
    )
    before = np.r_[0.01, 0.02, 0.03, scene.random_quaternion(rng)]
    after = np.r_[-0.05, 0.04, 0.02, scene.random_quaternion(rng)]
    moved, _ = scene_dataset.carried_labels(g, np.ones(6, bool), before, after)
    (r0, t0), (r1, t1) = scene.object_pose_matrix(before), scene.object_pose_matrix(after)
    # In the object's own frame the grasps are the same before and after.
    np.testing.assert_allclose((g.position - t0) @ r0, (moved.position - t1) @ r1, atol=1e-12)
    np.testing.assert_allclose(r0.T @ g.rotation, r1.T @ moved.rotation, atol=1e-12)


def test_yawed_turns_about_the_vertical_only():
    q = scene.random_quaternion(np.random.default_rng(5))
    turned = quaternion_to_matrix(scene_dataset.yawed(q, 0.7))
    original = quaternion_to_matrix(q)
    np.testing.assert_allclose(turned[2], original[2], atol=1e-12)  # heights of the object's axes unchanged
    assert not np.allclose(turned, original)


def test_tray_points_lie_on_the_walls_all_around():
    pts = scene_dataset.tray_points()
    inner, t, h = scene.TRAY_INNER_HALF, scene.TRAY_WALL_THICKNESS, scene.TRAY_WALL_HEIGHT
    assert pts[:, 2].min() == pytest.approx(0.0) and pts[:, 2].max() == pytest.approx(h)
    reach = np.abs(pts[:, :2]).max(1)
    assert reach.min() >= inner - 1e-9 and reach.max() <= inner + t + 1e-9
    for axis in (0, 1):  # walls on all four sides
        assert (pts[:, axis] > inner).any() and (pts[:, axis] < -inner).any()


def test_a_label_with_a_neighbour_between_its_open_fingers_is_not_clear():
    # A top-down grasp at the origin, closing along y; a small block 3 cm to its side, between the
    # open fingers (they stand at ±4.9 cm) and clear of the hand's body.
    approach, closing = np.array([0.0, 0.0, -1.0]), np.array([0.0, 1.0, 0.0])
    rotation = np.column_stack([approach, closing, np.cross(approach, closing)])[None]
    g = Grasps(np.array([[0.0, 0.0, 0.05]]), rotation, np.full(1, 0.05), np.zeros(1))
    block = np.stack(np.meshgrid(*[np.linspace(-0.005, 0.005, 5)] * 3), -1).reshape(-1, 3) + [0.0, 0.03, 0.05]
    assert not gripper_collides(block, g, DEFAULT_GRIPPER)[0]
    params = LabelParams()
    assert not scene_dataset.clear_of(block, g, params)[0]
    assert scene_dataset.clear_of(block + [0.0, 0.05, 0.0], g, params)[0]  # beyond the finger: clear


@pytest.mark.slow
def test_builder_adds_clutter_scenes_whose_good_grasps_clear_the_pile(tmp_path, monkeypatch):
    monkeypatch.setenv("GDN_SCENE_STORE", str(tmp_path / "no_scenes"))
    out = tmp_path / "ds"
    args = [
        "--out",
        str(out),
        "--objects",
        "household:5",
        "--views",
        "3",
        "--max-view-points",
        "256",
        "--scenes",
        "2",
        *sum((["--label-param", q] for q in QUICK), []),
    ]
    m = build_dataset.build(build_dataset.parse_args(args))
    assert m["complete"] and [s["name"] for s in m["scenes"]] == ["scene_0000", "scene_0001"]
    specs, _ = sources.select("household:5")
    params = LabelParams(**{k: v for k, v in m["params"]["labels"].items() if k in LabelParams.__dataclass_fields__})
    for rec in m["scenes"]:
        assert rec["split"] == "train"
        path = out / rec["file"]
        read_object_file(path)  # an object file's contract
        with np.load(path) as z:
            names, poses = list(z["object_names"]), z["object_poses"]
            grasps, good = Grasps.from_npz(z), z["grasp_good"]
            assert len(z["view_offsets"]) - 1 == scene_dataset.SCENE_VIEWS == rec["n_views"]
            assert rec["n_good"] == good.sum() and len(names) == rec["n_objects"] >= 2
        assert set(names) <= {o["name"] for o in m["objects"] if o["split"] == "train"}
        surfaces = []
        for n, pose in zip(names, poses):
            r, t = scene.object_pose_matrix(pose)
            surfaces.append(objects.load_object(specs[n]).mesh.sample(4000, seed=9) @ r.T + t)
        good_grasps = grasps[good]
        # Every good grasp: the open hand touches no wall and no other object of the pile (its own
        # object is the one nearest its centre), and never dips below the table.
        walls = scene_dataset.tray_points()
        for i in range(len(good_grasps)):
            gi = good_grasps[i : i + 1]
            own = np.argmin([np.linalg.norm(s - gi.position[0], axis=1).min() for s in surfaces])
            others = np.concatenate([walls, *(s for j, s in enumerate(surfaces) if j != own)])
            assert not gripper_collides(others, gi, DEFAULT_GRIPPER)[0]
            # ... and none lies between its open fingers (5 mm in from each: the builder's own points differ)
            assert not closing_region_mask(others, gi, DEFAULT_GRIPPER, DEFAULT_GRIPPER.max_opening - 0.01).any()
        assert scene_dataset.clear_of(walls, good_grasps, params).all()
    assert sum(s["n_good"] for s in m["scenes"]) > 0
    # Scenes are read with the objects for training, and apart from them.
    both = GraspDataset(out, "train", records="all")
    assert both.n_scenes == sum(1 for s in m["scenes"] if s["n_good"] > 0) and both.summary()["scenes"] == both.n_scenes
    assert len(GraspDataset(out, "train")) == len(both) - both.n_scenes
    # Resumed: a built scene is kept; a deleted one comes back the same (seeded).
    first = out / "scenes" / "scene_0000.npz"
    before = {k: v for k, v in np.load(first).items()}
    stamp = (out / "scenes" / "scene_0001.npz").stat().st_mtime_ns
    first.unlink()
    m2 = build_dataset.build(build_dataset.parse_args(args))
    assert m2["complete"] and (out / "scenes" / "scene_0001.npz").stat().st_mtime_ns == stamp
    after = dict(np.load(first).items())
    assert before.keys() == after.keys() and all(np.array_equal(before[k], after[k]) for k in before)
    assert json.loads((out / "manifest.json").read_text())["scenes"] == m["scenes"]
    # A scene built by an older scene labeller (no labels_version) is built again, with today's labels.
    old = {k: v for k, v in np.load(first).items() if k != "labels_version"}
    np.savez_compressed(first, **old)
    assert scene_dataset.scene_labels_version(first) == 1
    build_dataset.build(build_dataset.parse_args(args))
    assert scene_dataset.scene_labels_version(first) == scene_dataset.SCENE_LABELS_VERSION
    assert all(np.array_equal(after[k], v) for k, v in np.load(first).items())
    assert (out / "scenes" / "scene_0001.npz").stat().st_mtime_ns == stamp

    # With the piles in the scene store, a fresh build settles nothing and writes the same scenes.
    store = tmp_path / "scene_store"
    assert export_scenes.export(out, store / "s.npz") == 2
    monkeypatch.setenv("GDN_SCENE_STORE", str(store))
    built = {f.name: dict(np.load(f).items()) for f in sorted((out / "scenes").glob("*.npz"))}
    for f in (out / "scenes").glob("*.npz"):
        f.unlink()

    def settling(*args, **kwargs):
        raise AssertionError("a stored pile was settled again")

    monkeypatch.setattr(scene, "make_clutter_scene", settling)
    m3 = build_dataset.build(build_dataset.parse_args(args))
    assert m3["complete"] and not m3["failures"] and m3["scenes"] == m["scenes"]
    for name, before in built.items():
        again = dict(np.load(out / "scenes" / name).items())
        assert again.keys() == before.keys()
        for k in before:
            if k == "object_poses":  # PyBullet's round trip of a pose moves its last bit
                np.testing.assert_allclose(again[k], before[k], rtol=0, atol=1e-12)
            else:  # labels, clouds and cameras: bit for bit
                np.testing.assert_array_equal(again[k], before[k], err_msg=k)
    # A pile settled under other physics is not that pile: the entry changes with the physics.
    names = [str(n) for n in built["scene_0000.npz"]["object_names"]]
    members = [(specs[n], out / "objects" / f"{n}.npz") for n in names]
    params = json.loads((out / "build_params.json").read_text())["params"]
    monkeypatch.setattr(scene.physics, "ROLLING_FRICTION", 0.002)
    assert "settled again" in scene_dataset.build_scene(0, members, str(tmp_path / "elsewhere"), params, 0)["reason"]
