"""The `ap` task: the paper's grasp AP (AP_H, AP_E) of the service on dataset clouds.

One trial = one cloud: an object's k views fused and subsampled to N points by
model.data.object_cloud, the routine and seeds of the model's own validation (model.evaluate),
so cloud 0 of an object at a setting is the cloud behind the model card's AP there. It is posted
to /detect and its top-10 grasps are scored against the object's good ground-truth grasps with
model.metrics.ap_h_e. Settings: the views sweep (each --views count at --ref-points) and the
points sweep (--ref-views at each --points count): the paper's Tables 3 and 4. The view subset
of an (object, cloud) is the same in every setting of the same view count, so the points sweep
compares the same views.

The clouds come from a dataset folder (docs/contracts.md: world frame, table at z = 0, so
`up` is +z), read by model.data.GraspDataset: the validation objects of --dataset when given;
otherwise the world's builder labels and renders the chosen objects (the validation split, or
every object of --objects DIR, at most --max-objects) into OUT/dataset, resumably.
With --physics the reference setting's clouds also get AP_P, AP with no labels: each of the top-10
grasps is executed in PyBullet on the object alone at its dataset pose (the evaluator's own
execution) at its pose and at physics_check()'s perturbed ones, and is true when it holds at all of
them, as a good label must (evaluator.world.labels). AP_H and AP_E count a grasp no label lies near
as false, so they measure the labels' coverage as well as the detector; AP_P does not.
Objects are taken in the manifest's order, as model.evaluate takes them. An object the dataset
lacks (its build failed, e.g. it did not come to rest on the table) or cannot score (no view
points or no good grasp) is a `dropped` record with the reason, listed in the summary. A cloud
with fewer points than the model's minimum gets AP 0, as in the model's own validation.
"""

from __future__ import annotations

import json
import time
from collections import OrderedDict, defaultdict
from functools import lru_cache
from pathlib import Path

import numpy as np

from model.data import GraspDataset, ObjectRecord, object_cloud, read_object_file
from model.metrics import ap_h_e, ap_of_hits, ranked_top
from model.seeding import object_seed

from .client import GraspClient

TASK = "ap"


def physics_check() -> dict:
    """--physics: a grasp is true when it holds at its own pose and at `perturbations` poses moved by
    `offset_m` and turned by `tilt_deg`: what the labeller asks of a good label (LabelParams' defaults)."""
    from .world.labels import LabelParams

    label = LabelParams()
    return {"perturbations": label.perturbations, "offset_m": label.perturb_offset, "tilt_deg": label.perturb_tilt_deg}


def settings(views: list[int], points: list[int], ref_views: int, ref_points: int) -> list[tuple[int, int]]:
    """(views, points) pairs to run: the views sweep at ref_points, the points sweep at ref_views."""
    pairs = [(v, ref_points) for v in views] + [(ref_views, n) for n in points]
    return sorted(set(pairs))


def dataset_dir(args) -> Path:
    """--dataset as given, or the chosen objects' dataset built by the world's builder in OUT/dataset.

    The build uses seed 0 and the builder's defaults, as the training dataset does, so the
    validation objects get the same ground truth (and reuse the world's label cache)."""
    if args.dataset is not None:
        return Path(args.dataset)
    from .world import build_dataset

    out = Path(args.out) / "dataset"
    argv = ["--out", str(out), "--workers", str(args.workers), "--seed", "0", "--backend", args.backend]
    if args.address:
        argv += ["--address", args.address]
    if args.objects is None:
        argv += ["--split", "val"]
    else:
        argv += ["--split", "all", "--objects", str(args.objects)] + (
            ["--scale", str(args.scale)] if args.scale else []
        )
    if args.max_objects:
        argv += ["--limit", str(args.max_objects)]
    if not (out / "manifest.json").exists() or not json.loads((out / "manifest.json").read_text()).get("complete"):
        build_dataset.build(build_dataset.parse_args(argv))
    return out


@lru_cache(maxsize=2)  # params and specs both read it
def _dataset(root: Path, split: str | None) -> GraspDataset:
    return GraspDataset(root, split)


def params(args) -> dict:
    root = dataset_dir(args)
    split = None if args.objects is not None else "val"  # a built --objects folder uses all its objects
    dataset = _dataset(root, split)
    objects = dataset.objects[: args.max_objects or None]
    dropped = {
        **{f["name"]: f"dataset build failed: {f['reason']}" for f in dataset.failures},
        **{s["name"]: f"left out of the dataset's clouds: {s['reason']}" for s in dataset.skipped},
    }
    return {
        "dataset": str(root),
        "split": split,
        "objects": [o.name for o in objects],
        "dropped": dropped,
        "settings": settings(args.views, args.points, args.ref_views, args.ref_points),
        "ref": [args.ref_views, args.ref_points],
        "clouds": args.clouds,
        "top_k": args.top_k,
        # only when asked, so folders made without it keep their parameters (and resume)
        **({"physics": physics_check()} if getattr(args, "physics", False) else {}),
    }


def specs(args) -> list[dict]:
    """One spec per (object, cloud, setting); an object's index is its position in the split, as
    in model.evaluate, and cloud c of it is model.data.object_cloud(..., seed, index, c)."""
    p = params(args)
    dataset = _dataset(Path(p["dataset"]), p["split"])
    out = []
    for index, obj in enumerate(dataset.objects[: len(p["objects"])]):
        for c in range(p["clouds"]):
            for v, n in p["settings"]:
                out.append(
                    {
                        "key": f"ap/v{v:02d}-p{n:04d}/{obj.name}/{c}",
                        "object": obj.name,
                        "file": str(obj.path),
                        "index": index,
                        "cloud": c,
                        "views": v,
                        "points": n,
                        "seed": args.seed,
                        "reference": [v, n] == p["ref"],
                    }
                )
    for name, reason in sorted(p["dropped"].items()):
        out.append({"key": f"ap/dropped/{name}", "object": name, "dropped": reason})
    return out


# --------------------------------------------------------------------------- worker side


def setup(config: dict) -> dict:
    client = GraspClient(config["url"])
    info = client.model_info()
    return {
        "client": client,
        "top_k": config["top_k"],
        "min_points": int(info.get("min_points", 1)),
        "cache": OrderedDict(),
        "physics": config.get("physics"),
        "dataset": config.get("dataset"),
        "models": None,  # object_sets.ModelCache of the dataset's objects, made on first use
    }


def _physics_held(ctx: dict, spec: dict, ranked) -> np.ndarray:
    """(K,) bool per ranked grasp: it held at its own pose and at every perturbed one (physics_check())."""
    from .object_sets import ModelCache
    from .world import sources
    from .world.verify import GraspWorld, verify_grasps

    if ctx["models"] is None:
        manifest = json.loads((Path(ctx["dataset"]) / "manifest.json").read_text())["params"]
        ctx["models"] = ModelCache(sources.select(manifest["objects"], scale=manifest.get("scale"))[0], size=4)
    with np.load(spec["file"]) as z:
        pose = z["object_pose"]
    check = ctx["physics"]
    rng = np.random.default_rng(object_seed(spec["seed"], spec["key"]))
    with GraspWorld(ctx["models"].get(spec["object"]), pose) as world:
        held = verify_grasps(
            world, ranked.position, ranked.rotation, check["perturbations"], check["offset_m"], check["tilt_deg"], rng
        )
    return held == check["perturbations"] + 1


def _load(ctx: dict, path: str) -> ObjectRecord:
    """An object of the dataset (a few kept: settings of one object run together)."""
    cache = ctx["cache"]
    if path not in cache:
        cache[path] = read_object_file(path)
        while len(cache) > 4:
            cache.popitem(last=False)
    return cache[path]


def trial_cloud(obj: ObjectRecord, spec: dict) -> tuple[np.ndarray, np.ndarray]:
    """(points, view ids) of the spec's cloud."""
    return object_cloud(obj, spec["views"], spec["points"], spec["seed"], spec["index"], spec["cloud"])


def run_trial(ctx: dict, spec: dict) -> dict:
    if "dropped" in spec:
        return {"outcome": "dropped", "reason": spec["dropped"]}
    obj = _load(ctx, spec["file"])
    cloud, view_ids = trial_cloud(obj, spec)
    record = {"view_ids": view_ids, "points_sent": len(cloud), "n_ground_truth": len(obj.good), "timings": {}}
    physics = bool(ctx["physics"]) and spec["reference"]
    if len(cloud) < ctx["min_points"]:
        return {
            **record,
            "outcome": "ok",
            "ap_h": 0.0,
            "ap_e": 0.0,
            **({"ap_p": 0.0, "physics_held": []} if physics else {}),
            "n_grasps": 0,
            "reason": "cloud below the model's minimum point count (AP 0)",
        }
    t0 = time.perf_counter()
    det = ctx["client"].detect(cloud, top_k=ctx["top_k"])
    ap_h, ap_e = ap_h_e(det.grasps, obj.good)
    record["timings"] = {
        "detect_s": [det.latency_s],
        "server": det.server_timings,
        "score_s": time.perf_counter() - t0 - det.latency_s,
    }
    if physics:
        t1 = time.perf_counter()
        held = _physics_held(ctx, spec, ranked_top(det.grasps))
        record |= {"ap_p": ap_of_hits(held), "physics_held": held.tolist()}
        record["timings"]["physics_s"] = time.perf_counter() - t1
    return {
        **record,
        "outcome": "ok",
        "ap_h": ap_h,
        "ap_e": ap_e,
        "n_grasps": len(det.grasps),
        "points_used": det.points_used,
    }


# --------------------------------------------------------------------------- figures


def summarize(records: list[dict]) -> dict:
    ok = [r for r in records if r["outcome"] == "ok"]
    by_setting = defaultdict(list)
    for r in ok:
        by_setting[(r["views"], r["points"])].append(r)

    def means(rs):
        out = {k: float(np.mean([r[k] for r in rs])) for k in ("ap_h", "ap_e")}
        judged = [r["ap_p"] for r in rs if "ap_p" in r]  # --physics: the reference setting's clouds
        return out | ({"ap_p": float(np.mean(judged)), "physics_clouds": len(judged)} if judged else {})

    def row(v, n):
        rs = by_setting[(v, n)]
        return {"views": v, "points": n, **means(rs), "clouds": len(rs)}

    refs = {(r["views"], r["points"]) for r in records if r.get("reference")}
    ref = refs.pop() if refs else (0, 0)
    per_object = defaultdict(list)
    for r in by_setting.get(ref, []):
        per_object[r["object"]].append(r)
    reasons = defaultdict(int)
    for r in records:
        if r["outcome"] == "error" or r.get("reason"):
            reasons[r.get("reason", "?")] += 1
    return {
        "reference": {"views": ref[0], "points": ref[1]},
        "overall": row(*ref) if ref in by_setting else {"ap_h": 0.0, "ap_e": 0.0, "clouds": 0},
        # the sweeps: every setting that shares the reference's points (Table 3) or views (Table 4)
        "views": [row(v, n) for v, n in sorted(by_setting) if n == ref[1]],
        "points": [row(v, n) for v, n in sorted(by_setting) if v == ref[0]],
        "per_object": {k: {**means(v), "clouds": len(v)} for k, v in sorted(per_object.items())},
        "errors": sum(r["outcome"] == "error" for r in records),
        # objects the dataset lacks, so not in the figures above (model.evaluate lacks them too)
        "dropped": {r["object"]: r["reason"] for r in records if r["outcome"] == "dropped"},
        "reasons": dict(reasons),
    }
