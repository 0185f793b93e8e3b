"""The `clutter` task: the paper's clutter removal, one trial per scene.

Scene i: `scene_objects` different objects (a seeded draw from the set) dropped in a pile and
settled (world.scene.make_clutter_scene). Then repeatedly: one depth view from a fresh random
camera, one attempt (evaluator.grasping) on the body the grasp encloses; a lifted object is
removed. An object that leaves the workspace (it rolled off during the drop, or an attempt pushed
it away) is taken out of the scene, counted as not cleared and listed in the record. The rule
(`scene_verdict`, a pure function of the `Tally`): the scene fails when one object has failed 3
times (the paper's rule), or after 3 attempts in a row that find no grasp to try; when the table
is empty it is complete only if every object was removed by a grasp, failed otherwise.

Figures, as the paper and VGN/GIGA report them: completion rate (scenes cleared), grasp success
rate (successful attempts / attempts), percent cleared (objects removed by grasping / objects);
errors are listed per scene with its objects, and the completion rate is also given with them
counted as failures.
"""

from __future__ import annotations

import time
from collections import defaultdict
from dataclasses import dataclass, field, replace

import numpy as np

from model.metrics import Rate
from model.seeding import derive_seed as trial_seed

from . import object_sets
from .grasping import ATTEMPT_DETAILS, attempt, picture_title, protocol_params, save_picture, worker_context
from .results import closed_on_counts, first_line, touched_counts, unseen_contacts, verdict, warning_counts
from .world import physics, scene
from .world.sim_gripper import SimGripper

TASK = "clutter"
MAX_FAILURES_PER_OBJECT = 3
MAX_MISSES = 3  # attempts in a row that try no object (no grasp, no feasible grasp) fail the scene
SETTLE_STEPS = 480  # 2 s of simulated time at most between attempts
PICTURES = 2  # scenes whose first attempt is drawn for the report (failed attempts always are)


@dataclass(frozen=True)
class Tally:
    """Where a clutter scene stands: all the scene rule looks at."""

    n_objects: int
    removed: tuple[str, ...] = ()  # lifted by a grasp, in order
    left_workspace: tuple[str, ...] = ()  # rolled or pushed out of the workspace: not cleared
    failures: dict[str, int] = field(default_factory=dict)  # failed attempts per object
    misses: int = 0  # attempts in a row that tried no object


def after_attempt(t: Tally, target: str | None, success: bool) -> Tally:
    """The tally after one attempt on `target` (None: no grasp was tried on any object)."""
    if target is None:
        return replace(t, misses=t.misses + 1)
    if success:
        return replace(t, removed=t.removed + (target,), misses=0)
    return replace(t, failures={**t.failures, target: t.failures.get(target, 0) + 1}, misses=0)


def after_leaving(t: Tally, names: list[str]) -> Tally:
    """The tally after objects left the workspace."""
    return replace(t, left_workspace=t.left_workspace + tuple(names))


def scene_verdict(t: Tally) -> tuple[str, str] | None:
    """None while the scene goes on; else (outcome, reason), outcome "success" (complete) or "failure"."""
    failed = sorted(name for name, n in t.failures.items() if n >= MAX_FAILURES_PER_OBJECT)
    if failed:
        return "failure", f"object {failed[0]} failed {MAX_FAILURES_PER_OBJECT} times"
    if t.misses >= MAX_MISSES:
        return "failure", f"{t.misses} attempts in a row without a grasp to try"
    if len(t.removed) + len(t.left_workspace) >= t.n_objects:
        if not t.left_workspace:
            return "success", "cleared"
        return "failure", (
            f"{len(t.left_workspace)} object(s) left the workspace ({', '.join(t.left_workspace)}); "
            f"{len(t.removed)} of {t.n_objects} removed by grasps"
        )
    return None


def params(args) -> dict:
    specs = object_sets.resolve(args.objects, args.scale, args.max_objects)
    if len(specs) < args.scene_objects:
        raise ValueError(
            f"--scene-objects {args.scene_objects}: a clutter scene takes that many different objects; "
            f"the set has {len(specs)}"
        )
    return {
        "objects": [s.portable_dict() for s in specs],
        "top_k": args.top_k,
        "scene_objects": args.scene_objects,
        **protocol_params(args),
    }


def specs(args) -> list[dict]:
    names = [o["name"] for o in params(args)["objects"]]
    out = []
    for i in range(args.scenes):
        seed = trial_seed(args.seed, TASK, i)
        chosen = sorted(np.random.default_rng(seed).choice(names, size=args.scene_objects, replace=False).tolist())
        out.append({"key": f"clutter/{i:04d}", "index": i, "objects": chosen, "seed": seed})
    return out


def objects_of(spec: dict) -> list[str]:
    return spec["objects"]


setup = worker_context


def run_trial(ctx: dict, spec: dict) -> dict:
    t0 = time.perf_counter()
    models = [ctx["models"].get(n) for n in spec["objects"]]
    sc = scene.make_clutter_scene(models, seed=spec["seed"])
    timings = {"scene_s": time.perf_counter() - t0, "detect_s": [], "render_s": 0.0, "execute_s": 0.0}
    name_of = {b: m.name for b, m in zip(sc.bodies, sc.models)}
    tally = Tally(len(models))
    attempts, left = [], []
    ended = None
    try:
        hand = SimGripper(sc.client)
        for round_ in range(4 * len(models) + 3):  # bound: every object can fail twice, plus a margin
            if round_:  # a failed grasp may have pushed the pile: let it rest before the camera looks again
                physics.settle(sc.client, sc.bodies, max_steps=SETTLE_STEPS)
            gone = [b for b in sc.bodies if not sc.in_workspace(b)]
            for body in gone:
                left.append({"object": name_of[body], "round": round_})  # round 0: while the pile was dropped
                sc.remove(body)
            tally = after_leaving(tally, [name_of[b] for b in gone])
            ended = scene_verdict(tally)
            if ended:
                break
            seed = trial_seed(spec["seed"], "round", round_)
            cam = scene.tray_views(1, seed=seed)[0]
            a = attempt(ctx, sc, hand, cam, seed)
            for k in ("render_s", "execute_s"):
                timings[k] += a.timings.get(k, 0.0)
            timings["detect_s"] += a.timings["detect_s"]
            target = a.target_body if a.target_body in sc.bodies else None  # None: nothing was tried on an object
            row = {
                "round": round_,
                "object": name_of.get(target),
                "outcome": a.outcome,
                "reason": a.reason,
                "grasp_executed": a.grasp_executed,
                "n_grasps": a.n_grasps or 0,
            }
            row.update({k: v for k in ATTEMPT_DETAILS if (v := getattr(a, k)) is not None})
            if not a.success or (spec["index"] < PICTURES and round_ == 0):
                picture = ctx["images"] / f"clutter-{spec['index']:04d}-round{round_:02d}.jpg"
                save_picture(
                    picture, a.picture, f"{spec['key']} round {round_} {row['object'] or ''}: {picture_title(row)}"
                )
                row["picture"] = picture.name
            attempts.append(row)
            if a.success:
                sc.remove(target)
            tally = after_attempt(tally, name_of.get(target), a.success)
        outcome, reason = ended or ("failure", "round limit reached")
        remaining = [name_of[b] for b in sc.bodies]
    finally:
        sc.close()
    return {
        "outcome": outcome,
        "reason": reason,
        "attempts": attempts,
        "n_objects": len(models),
        "removed": len(tally.removed),
        "removed_objects": list(tally.removed),
        "left_workspace": left,
        "redrops": sc.redrops,
        "remaining": remaining,
        "timings": timings,
    }


def per_object(judged: list[dict]) -> dict:
    """Each object's attempts: grasp success over them, their failure reasons, and the scenes it
    ended (the scene rule replayed on the recorded attempts). Attempts that tried no object are
    not in it (`attempt_reasons` counts them)."""
    attempts = defaultdict(list)
    ended = defaultdict(int)
    for r in judged:
        tally = Tally(r["n_objects"])
        for a in r["attempts"]:
            tally = after_attempt(tally, a.get("object"), a["outcome"] == "success")
            if a.get("object") is not None:
                attempts[a["object"]].append(a)
        for name, n in tally.failures.items():
            ended[name] += n >= MAX_FAILURES_PER_OBJECT
    out = {}
    for name, tried in sorted(attempts.items()):
        reasons = defaultdict(int)
        for a in tried:
            if a["outcome"] != "success":
                reasons[a["reason"]] += 1
        out[name] = {
            **Rate(sum(a["outcome"] == "success" for a in tried), len(tried)).to_dict(),
            "ended_scenes": ended[name],
            "reasons": dict(sorted(reasons.items(), key=lambda kv: -kv[1])),
        }
    return out


def summarize(records: list[dict]) -> dict:
    judged = [r for r in records if r["outcome"] in ("success", "failure")]
    attempts = [a for r in judged for a in r["attempts"]]
    reasons = defaultdict(int)
    for r in records:
        if r["outcome"] != "success":
            reasons[verdict(r)] += 1
    attempt_reasons = defaultdict(int)
    for a in attempts:
        attempt_reasons[a["reason"]] += 1
    left_by_object = defaultdict(int)
    for r in judged:
        for gone in r.get("left_workspace", []):  # (records made before objects leaving were listed have none)
            left_by_object[gone["object"]] += 1
    n_objects = sum(r["n_objects"] for r in judged)
    completed = sum(r["outcome"] == "success" for r in judged)
    return {
        "completion": Rate(completed, len(judged)).to_dict(),
        "completion_errors_as_failures": Rate(completed, len(records)).to_dict(),
        "grasp_success": Rate(sum(a["outcome"] == "success" for a in attempts), len(attempts)).to_dict(),
        "percent_cleared": (sum(r["removed"] for r in judged) / n_objects) if n_objects else 0.0,
        "left_workspace": sum(left_by_object.values()),
        "redrops": sum(r.get("redrops", 0) for r in judged),  # (records made before re-drops have none)
        "left_workspace_by_object": dict(sorted(left_by_object.items())),
        "errors": sum(r["outcome"] == "error" for r in records),
        "error_scenes": [
            {
                "key": r["key"],
                "objects": r["objects"],
                "error": r.get("error", "exception"),
                "reason": first_line(r.get("reason", "?")),
                "runs": r.get("runs", 1),
            }
            for r in records
            if r["outcome"] == "error"
        ],
        "reasons": dict(reasons),
        "attempt_reasons": dict(attempt_reasons),
        "touched": touched_counts(attempts),
        "closed_on": closed_on_counts(attempts),
        "unseen_contacts": unseen_contacts(attempts),
        "warnings": warning_counts(attempts),
        "per_object": per_object(judged),
        "scenes": [
            {
                "key": r["key"],
                "n_objects": r["n_objects"],
                "removed": r["removed"],
                "left_workspace": len(r.get("left_workspace", [])),
                "remaining": len(r["remaining"]),
                "attempts": len(r["attempts"]),
                "outcome": r["outcome"],
                "reason": r["reason"],
            }
            for r in judged
        ],
    }
