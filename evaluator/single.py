"""The `single` task: the paper's single-object experiment.

Trial i: object i mod n of the set (so every object gets its share of the attempts), dropped on
the table in a random pose, one depth view from a random camera on the world's view band, one
attempt (evaluator.grasping): success when the object is lifted and held. Everything random
comes from the trial seed. "No grasp" and "no feasible grasp" count as failures (the detector's);
a broken mesh, a simulator crash or an object that will not rest in the workspace (re-dropped in
new seeded orientations first: world.scene) is an error. Errors are listed per object and kept
out of the success rate, which is also given with them counted as failures.
"""

from __future__ import annotations

import time
from collections import defaultdict

from model.metrics import Rate
from model.seeding import derive_seed as trial_seed

from . import object_sets
from .grasping import attempt, picture_title, protocol_params, save_picture, snapshot, worker_context
from .results import (
    SCENE,
    closed_on_counts,
    error_record,
    first_line,
    touched_counts,
    unseen_contacts,
    verdict,
    warning_counts,
)
from .view import save_view
from .world import camera, scene
from .world.sim_gripper import SimGripper

TASK = "single"


def params(args) -> dict:
    specs = object_sets.resolve(args.objects, args.scale, args.max_objects)
    return {"objects": [s.portable_dict() for s in specs], "top_k": args.top_k, **protocol_params(args)}


def specs(args) -> list[dict]:
    names = [o["name"] for o in params(args)["objects"]]
    return [
        {
            "key": f"single/{i:05d}",
            "index": i,
            "object": names[i % len(names)],
            "seed": trial_seed(args.seed, TASK, i),
            "_first_of_object": i < len(names),
        }
        for i in range(args.trials)
    ]


def objects_of(spec: dict) -> list[str]:
    return [spec["object"]]


setup = worker_context


def run_trial(ctx: dict, spec: dict) -> dict:
    t0 = time.perf_counter()
    model = ctx["models"].get(spec["object"])
    sc = scene.make_single_object_scene(model, seed=spec["seed"])
    picture = ctx["images"] / f"single-{spec['index']:05d}-{spec['object']}.jpg"
    title = f"{spec['key']} {spec['object']}:"
    try:
        pose = sc.pose(sc.bodies[0])
        placed = {"object_pose": pose, "placement_tries": sc.placement_tries}
        if not sc.in_workspace(sc.bodies[0]):  # the scene's fault, not the detector's: an error, listed per object
            why = f"scene: the object did not come to rest in the workspace in {sc.placement_tries} drops"
            rec = error_record(SCENE, why, **placed)
            # a picture of the table it left
            save_picture(picture, snapshot(sc, None), f"{title} {picture_title(rec)}")
            return {**rec, "picture": picture.name}
        cam = camera.views_around(pose[:3], 1, seed=spec["seed"])[0]
        hand = SimGripper(sc.client)
        scene_s = time.perf_counter() - t0
        out = attempt(ctx, sc, hand, cam, spec["seed"], look_at=pose[:3])
    finally:
        sc.close()
    rec = {**out.to_record(), **placed, "camera_pose": cam}
    rec["timings"]["scene_s"] = scene_s
    # Pictures of every trial that did not succeed, and of each object's first trial (so every
    # object has one, even one that never fails): the report shows each reason and each object's worst.
    if not out.success or spec.get("_first_of_object"):
        save_picture(picture, out.picture, f"{title} {picture_title(rec)}")
        rec["picture"] = picture.name
        if out.cloud is not None:  # ... and what the detector saw and answered, for the 3D view
            executed = out.grasp_executed["rank"] if out.grasp_executed else None
            rec["view"] = save_view(
                ctx["images"].parent, spec["key"], out.cloud, out.grasps, executed, spec["seed"]
            ).name
    return rec


def summarize(records: list[dict]) -> dict:
    """Success over the judged trials (errors apart) and over all of them (errors as failures);
    every error listed per object."""
    judged = [r for r in records if r["outcome"] in ("success", "failure")]
    per_object = defaultdict(lambda: [0, 0])
    errors_by_object = defaultdict(list)
    reasons = defaultdict(int)
    for r in judged:
        per_object[r["object"]][0] += r["outcome"] == "success"
        per_object[r["object"]][1] += 1
    for r in records:
        if r["outcome"] != "success":
            reasons[verdict(r)] += 1
        if r["outcome"] == "error":
            errors_by_object[r["object"]].append(
                {
                    "key": r["key"],
                    "error": r.get("error", "exception"),
                    "reason": first_line(r.get("reason", "?")),
                    "runs": r.get("runs", 1),
                }
            )
    successes = sum(r["outcome"] == "success" for r in judged)
    objects = sorted({r["object"] for r in records})
    return {
        "success": Rate(successes, len(judged)).to_dict(),
        "success_errors_as_failures": Rate(successes, len(records)).to_dict(),
        "per_object": {
            k: {**Rate(*per_object[k]).to_dict(), "errors": len(errors_by_object.get(k, ()))} for k in objects
        },
        "errors": sum(r["outcome"] == "error" for r in records),
        "errors_by_object": {k: v for k, v in sorted(errors_by_object.items())},
        "reasons": dict(reasons),
        "touched": touched_counts(judged),
        "closed_on": closed_on_counts(judged),
        "unseen_contacts": unseen_contacts(judged),
        "warnings": warning_counts(judged),
        "trials": len(records),
    }
