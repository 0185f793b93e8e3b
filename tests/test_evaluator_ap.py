"""The `ap` task scores the clouds the model's own validation scores (model.data.object_cloud),
and says which objects the dataset lacks.

On the committed tiny dataset (tests/data/tiny_dataset, built by the evaluator's builder)."""

from __future__ import annotations

import json
import os
import shutil
from pathlib import Path
from types import SimpleNamespace

import numpy as np
import pytest

from evaluator import ap
from model.data import GraspDataset, read_object_file
from model.evaluate import validation_ap, validation_clouds

REPO = Path(__file__).resolve().parent.parent
TINY_DATASET = REPO / "tests" / "data" / "tiny_dataset"
SEED = 3


def ap_args(dataset: Path, **overrides) -> SimpleNamespace:
    """What `python -m evaluator ap --dataset DATASET` parses to, with these overrides."""
    args = {
        "dataset": dataset,
        "objects": None,
        "scale": None,
        "max_objects": 0,
        "workers": 1,
        "out": "unused",
        "views": [1, 5],
        "points": [2048, 256],
        "ref_views": 5,
        "ref_points": 2048,
        "clouds": 2,
        "top_k": 10,
        "seed": SEED,
    }
    return SimpleNamespace(**(args | overrides))


def test_ap_trials_see_the_clouds_of_the_models_validation():
    specs = ap.specs(ap_args(TINY_DATASET))
    val = GraspDataset(TINY_DATASET, "val")
    assert {s["object"] for s in specs} == {o.name for o in val.objects} and len(specs) == 3 * 2 * len(val)
    clouds = {}
    for s in specs:
        cloud, view_ids = ap.trial_cloud(read_object_file(s["file"]), s)
        assert len(cloud) == min(s["points"], len(val.objects[s["index"]].views(view_ids)))
        clouds[s["object"], s["cloud"], s["views"], s["points"]] = cloud, view_ids
        if s["cloud"] == 0:  # the cloud model.evaluate scores for this object, setting and seed
            np.testing.assert_array_equal(cloud, validation_clouds(val, s["views"], s["points"], seed=SEED)[s["index"]])
    for name in {s["object"] for s in specs}:
        # The points sweep keeps the views; another cloud of the object draws other views.
        assert np.array_equal(clouds[name, 0, 5, 2048][1], clouds[name, 0, 5, 256][1])
        assert not np.array_equal(clouds[name, 0, 5, 2048][1], clouds[name, 1, 5, 2048][1])


def test_objects_the_dataset_lacks_are_reported_not_dropped_silently(tmp_path):
    root = tmp_path / "dataset"
    shutil.copytree(TINY_DATASET, root)
    manifest = json.loads((root / "manifest.json").read_text())
    manifest["objects"].append({"name": "unwritten", "split": "val", "file": "objects/unwritten.npz"})
    manifest["failures"] = [
        {"name": "rolled", "split": "val", "reason": "rolled: did not come to rest on the table"},
        {"name": "trainee", "split": "train", "reason": "a training object: not ap's"},
        {"name": "old", "reason": "built before failures named their split"},
    ]
    (root / "manifest.json").write_text(json.dumps(manifest))

    specs = ap.specs(ap_args(root, views=[5], points=[2048], clouds=1))
    dropped = [s for s in specs if "dropped" in s]
    assert {s["object"]: s["dropped"] for s in dropped} == {
        "rolled": "dataset build failed: rolled: did not come to rest on the table",
        "old": "dataset build failed: built before failures named their split",
        "unwritten": "left out of the dataset's clouds: no file (the dataset is incomplete)",
    }
    # Dropped specs need no service: their records say why, and the summary lists them.
    records = [{**s, **ap.run_trial({}, s)} for s in dropped]
    records.append({**specs[0], "outcome": "ok", "ap_h": 0.5, "ap_e": 1.0})
    summary = ap.summarize(records)
    assert summary["dropped"] == {s["object"]: s["dropped"] for s in dropped}
    assert summary["overall"] == {"views": 5, "points": 2048, "ap_h": 0.5, "ap_e": 1.0, "clouds": 1}
    assert all(summary["reasons"][s["dropped"]] == 1 for s in dropped) and summary["errors"] == 0


@pytest.mark.slow
def test_ap_through_the_service_equals_the_models_own_validation_ap(live_server):
    """Same object, seed and setting: the evaluator's AP over HTTP is the model card's computation."""
    from model.checkpoint import load_checkpoint

    checkpoint = os.environ.get("GDN_CHECKPOINT", str(REPO / "model" / "checkpoints" / "default"))
    model, gripper, _, _ = load_checkpoint(checkpoint)
    val = GraspDataset(TINY_DATASET, "val")
    ctx = ap.setup({"url": live_server.url, "top_k": 10})
    for views, points in [(5, 2048), (1, 256)]:
        args = ap_args(TINY_DATASET, views=[views], points=[points], ref_views=views, ref_points=points, clouds=1)
        specs = ap.specs(args)
        records = [ap.run_trial(ctx, s) for s in specs]
        own = validation_ap(model, val, views, points, seed=SEED, gripper=gripper)
        assert own["clouds"] == len(records) > 0
        assert np.mean([r["ap_h"] for r in records]) == own["ap_h"]
        assert np.mean([r["ap_e"] for r in records]) == own["ap_e"]


def test_physics_ap_executes_the_top_grasps_at_the_reference_setting_only(live_server):
    """--physics: the reference setting's records get AP_P from grasps executed in PyBullet; a grasp
    moved away from the object fails, and the same trial gives the same verdicts (seeded)."""
    from model.metrics import ap_of_hits

    args = ap_args(TINY_DATASET, views=[1, 5], points=[2048], clouds=1, max_objects=1, physics=True)
    p = ap.params(args)
    assert p["physics"] == {"perturbations": 2, "offset_m": 0.005, "tilt_deg": 5.0}  # a good label's test
    assert "physics" not in ap.params(ap_args(TINY_DATASET))  # folders made without it keep their params
    ctx = ap.setup({"url": live_server.url, "top_k": 10, "dataset": p["dataset"], "physics": p["physics"]})
    records = {s["key"]: (s, ap.run_trial(ctx, s)) for s in ap.specs(args)}
    ref = [(s, r) for s, r in records.values() if s["reference"]]
    other = [r for s, r in records.values() if not s["reference"]]
    assert len(ref) == 1 and other and all("ap_p" not in r for r in other)
    spec, rec = ref[0]
    held = np.array(rec["physics_held"])
    assert len(held) == min(10, rec["n_grasps"]) > 0 and held.any()
    assert rec["ap_p"] == ap_of_hits(held)
    assert ap.run_trial(ctx, spec)["physics_held"] == rec["physics_held"]
    # The same grasps 30 cm above the object close on air.
    det = ctx["client"].detect(ap.trial_cloud(ap._load(ctx, spec["file"]), spec)[0], top_k=10)
    ranked = ap.ranked_top(det.grasps)
    ranked.position = ranked.position + np.array([0.0, 0.0, 0.3])
    assert not ap._physics_held(ctx, spec, ranked).any()
    summary = ap.summarize([{**s, **r} for s, r in records.values()])
    assert summary["overall"]["ap_p"] == rec["ap_p"] and "ap_p" not in summary["views"][0]
