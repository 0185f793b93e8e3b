"""Labeller, dataset builder (resume, broken meshes) and the committed tiny dataset (issue 3)."""

import json
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest
import trimesh

from evaluator.world import build_dataset, objects, scene
from evaluator.world.labels import LabelParams, label_object
from model.gripper import DEFAULT_GRIPPER, closing_region_mask, gripper_collides

ROOT = Path(__file__).resolve().parent.parent
TINY = ROOT / "tests" / "data" / "tiny_dataset"
# Few candidates and executions; no perturbed collision test (tests/test_world_verify.py has it):
# most of these low boxes' few quick candidates come within 5 mm of the table.
QUICK = [
    "n_anchors=600",
    "max_rounds=1",
    "n_points=800",
    "target_good=100",
    "max_bad=50",
    "physics_good=15",
    "physics_bad=10",
    "perturbations=1",
    "collision_perturbations=0",
]


def check_contract(folder: Path, n_views: int) -> dict:
    """docs/contracts.md, key by key."""
    m = json.loads((folder / "manifest.json").read_text())
    assert {"generator_version", "params", "seed", "complete", "objects", "failures"} <= set(m)
    for o in m["objects"]:
        assert {"name", "split", "file", "n_good", "n_bad", "n_views"} <= set(o) and o["split"] in ("train", "val")
        with np.load(folder / o["file"]) as z:
            G, V = len(z["grasp_good"]), len(z["camera_pose"])
            assert z["grasp_position"].shape == (G, 3) and z["grasp_position"].dtype == np.float32
            assert z["grasp_rotation"].shape == (G, 3, 3) and z["grasp_rotation"].dtype == np.float32
            assert z["grasp_width"].shape == (G,) and z["grasp_width"].dtype == np.float32
            assert (
                z["grasp_good"].dtype == bool
                and int(z["grasp_good"].sum()) == o["n_good"]
                and G == o["n_good"] + o["n_bad"]
            )
            assert z["view_points"].dtype == np.float32 and z["view_points"].shape[1] == 3
            off = z["view_offsets"]
            assert off.dtype == np.int64 and off.shape == (V + 1,) and off[0] == 0 and off[-1] == len(z["view_points"])
            assert np.all(np.diff(off) > 0), "every view sees the object"
            assert z["camera_pose"].shape == (V, 4, 4) and V == n_views == o["n_views"]
            assert z["object_pose"].shape == (7,) and z["object_pose"].dtype == np.float64
            R = z["grasp_rotation"].astype(np.float64)
            np.testing.assert_allclose(R @ R.transpose(0, 2, 1), np.broadcast_to(np.eye(3), R.shape), atol=1e-5)
            np.testing.assert_allclose(np.cross(R[:, :, 0], R[:, :, 1]), R[:, :, 2], atol=1e-5)
            assert (z["grasp_width"] <= DEFAULT_GRIPPER.max_opening).all()
            # World frame: views above the table, grasps at the object.
            assert (z["view_points"][:, 2] > 0).all()
            assert np.linalg.norm(z["grasp_position"][:, :2] - z["object_pose"][:2], axis=1).max() < 0.15
    return m


def test_committed_tiny_dataset_meets_the_contract():
    m = check_contract(TINY, n_views=20)
    assert m["complete"] and not m["failures"]
    assert {o["split"] for o in m["objects"]} == {"train", "val"}
    assert sum(f.stat().st_size for f in TINY.rglob("*") if f.is_file()) < 5e6
    assert all(o["n_good"] >= 100 for o in m["objects"])


def test_labels_are_seeded_and_respect_the_gripper():
    model = objects.load_object(objects.random_urdfs_objects()[1])
    sc = scene.make_single_object_scene(model, seed=2)
    pose = sc.pose(sc.bodies[0])
    sc.close()
    params = LabelParams(n_anchors=800, max_rounds=1, n_points=800, seed=5)
    a, b = label_object(model, pose, params), label_object(model, pose, params)
    np.testing.assert_array_equal(a.grasps.position, b.grasps.position)
    np.testing.assert_array_equal(a.good, b.good)
    assert a.n_good >= 15 and a.n_bad >= 15
    c = label_object(model, pose, LabelParams(n_anchors=800, max_rounds=1, n_points=800, seed=6))
    assert not np.array_equal(c.grasps.position[:10], a.grasps.position[:10])
    # On a denser surface sample than the labeller used: no labelled hand collides, all enclose.
    R, t = scene.object_pose_matrix(pose)
    dense, _ = model.sample_surface(4000, seed=99)
    dense = dense @ R.T + t
    assert gripper_collides(dense, a.grasps).mean() < 0.05
    assert closing_region_mask(dense, a.grasps).any(1).all()
    # Good labels were tested at mu = 0.4: their contact angles are all below atan(0.4).
    assert (a.grasps.score[a.good] <= np.rad2deg(np.arctan(0.4)) + 1e-6).all()


def make_object_folder(folder: Path) -> None:
    folder.mkdir()
    trimesh.creation.box([0.04, 0.05, 0.03]).export(folder / "box_a.obj")
    trimesh.creation.box([0.03, 0.03, 0.06]).export(folder / "box_b.obj")
    (folder / "broken.obj").write_text("v nan nan nan\nv 1 0 0\nv 0 1 0\nf 1 2 3\nthis is not an obj file\n")


def test_builder_resumes_after_being_killed_and_records_a_broken_mesh(tmp_path):
    meshes, out = tmp_path / "meshes", tmp_path / "ds"
    make_object_folder(meshes)
    args = [
        "--out",
        str(out),
        "--objects",
        str(meshes),
        "--scale",
        "1.0",
        "--split",
        "all",
        "--views",
        "4",
        "--max-view-points",
        "256",
        *sum((["--label-param", q] for q in QUICK), []),
    ]
    env = dict(os.environ, OMP_NUM_THREADS="1", GDN_WORLD_CACHE=str(tmp_path / "cache"))
    proc = subprocess.Popen(
        [sys.executable, "-m", "evaluator.world.build_dataset", *args],
        cwd=ROOT,
        env=env,
        stdout=subprocess.DEVNULL,
        stderr=subprocess.DEVNULL,
    )
    deadline = time.time() + 90
    while time.time() < deadline and not list((out / "objects").glob("*.npz")) and proc.poll() is None:
        time.sleep(0.05)
    proc.send_signal(signal.SIGKILL)  # interrupted, at the latest right after its first object
    proc.wait()
    first = sorted((out / "objects").glob("*.npz"))
    assert first, "the killed build wrote nothing"
    if len(first) < 2:
        assert not (out / "manifest.json").exists(), "a manifest only appears at the end"
    stamp = {f.name: f.stat().st_mtime_ns for f in first}

    os.environ["GDN_WORLD_CACHE"] = env["GDN_WORLD_CACHE"]
    try:
        m = build_dataset.build(build_dataset.parse_args(args))
    finally:
        del os.environ["GDN_WORLD_CACHE"]
    assert m["complete"]
    assert {f.name: f.stat().st_mtime_ns for f in first} == stamp, "finished objects were rebuilt"
    assert [f["name"] for f in m["failures"]] == ["broken"] and m["failures"][0]["reason"]
    assert sorted(o["name"] for o in m["objects"]) == ["box_a", "box_b"]
    check_contract(out, n_views=4)
    # A box's good grasps close across it: never narrower than its smallest size (3 cm), and
    # the ones square to a face close on one of its sizes.
    with np.load(out / "objects" / "box_a.npz") as z:
        w, R = z["grasp_width"][z["grasp_good"]], z["grasp_rotation"][z["grasp_good"]]
        box_axes = scene.object_pose_matrix(z["object_pose"])[0]
    assert len(w) > 10 and w.min() > 0.03 - 0.002
    square = np.abs(R[:, :, 1] @ box_axes).max(1) > np.cos(np.deg2rad(8))
    assert square.sum() >= 1  # of the 15 verified labels (QUICK), a few close square to a face
    assert np.all(np.min(np.abs(w[square, None] - np.array([0.03, 0.04, 0.05])), 1) < 0.008)
    # A folder built with other per-object parameters is refused.
    with pytest.raises(SystemExit, match="other parameters"):
        build_dataset.build(build_dataset.parse_args([*args[:-2], "--label-param", "max_bad=51"]))


def test_a_rebuild_takes_its_labels_from_the_label_store_and_gives_the_same_files(tmp_path, monkeypatch):
    from evaluator.world import export_labels

    meshes = tmp_path / "meshes"
    make_object_folder(meshes)
    (meshes / "broken.obj").unlink()

    def build(out, cache, *extra):
        monkeypatch.setenv("GDN_WORLD_CACHE", str(cache))
        args = ["--out", str(out), "--objects", str(meshes), "--scale", "1.0", "--views", "2"]
        args += ["--max-view-points", "128", *sum((["--label-param", q] for q in [*QUICK, *extra]), [])]
        return build_dataset.build(build_dataset.parse_args(args))

    def judged(cache):  # label files the build judged in physics and cached
        return sorted(f.name for f in (cache / "labels").glob("*.npz"))

    first = build(tmp_path / "a", tmp_path / "cache_a")
    assert len(judged(tmp_path / "cache_a")) == 2
    store = tmp_path / "store"
    result = export_labels.export(tmp_path / "a", store / "a.npz")
    assert result == {"exported": 2, "missing": []}

    # Elsewhere: another folder for the meshes (the store names an object by its bytes), an empty cache.
    moved = tmp_path / "elsewhere"
    meshes.rename(moved)
    meshes = moved
    monkeypatch.setenv("GDN_LABEL_STORE", str(store))
    again = build(tmp_path / "b", tmp_path / "cache_b")
    assert judged(tmp_path / "cache_b") == [], "the labels should come from the store"
    assert [o["n_good"] for o in again["objects"]] == [o["n_good"] for o in first["objects"]]
    for name in ("box_a", "box_b"):
        with (
            np.load(tmp_path / "a" / "objects" / f"{name}.npz") as a,
            np.load(tmp_path / "b" / "objects" / f"{name}.npz") as b,
        ):
            assert a.files == b.files
            for key in a.files:
                np.testing.assert_array_equal(a[key], b[key])
    # Other label parameters name other entries: judged anew, not taken from the store.
    build(tmp_path / "c", tmp_path / "cache_c", "physics_bad=9")
    assert len(judged(tmp_path / "cache_c")) == 2
