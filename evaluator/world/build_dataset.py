"""The dataset builder: labelled grasps and rendered views per object, in the docs/contracts.md format.

    python -m evaluator.world.build_dataset --out datasets/mixed_v5 --objects random_urdfs:150+household:150
        --scenes 200 --workers 2   (= make dataset)
    python -m evaluator.world.build_dataset --out DIR --objects my_meshes/ --scale 0.001 --split all

Per object (seeded by --seed and the object's name, so any subset gives the same files):
load and check the mesh -> drop it on the table and let it rest -> label grasps on the full mesh
and judge them in physics (labels.object_labels, labels.LabelParams; cached per object) -> render
20 depth views around it -> objects/NAME.npz (tmp file + rename).

Then, with --scenes N, N clutter scenes of the built objects (evaluator/world/scene_dataset.py).

Resumable: an object (or scene) whose .npz exists is skipped; a broken mesh is recorded (failures.jsonl)
with its reason and the build goes on. manifest.json is written last, with "complete": true,
once every requested object is done or recorded as failed. A folder built with other parameters
is refused (build_params.json), so one folder never mixes two settings.
`--limit N` keeps at most N objects in all, drawn from the train and val lists in the 4:1 ratio.
"""

from __future__ import annotations

import argparse
import json
import os
import sys
import time
import traceback
from dataclasses import asdict, replace
from pathlib import Path

import numpy as np

from model.fileio import savez_atomic, write_json_atomic
from model.seeding import object_seed

GENERATOR_VERSION = "gdn-world-1"
N_VIEWS = 20


def build_params(args) -> dict:
    from model.gripper import DEFAULT_GRIPPER

    from . import camera
    from .labels import LABELLER_VERSION, physics_settings

    return {
        "objects": args.objects,
        "scenes": args.scenes,
        "scale": args.scale,
        "split": args.split,
        "limit": args.limit,
        "n_views": args.views,
        "max_points_per_view": args.max_view_points,
        "depth_noise_sigma_at_1m": args.noise,
        "labels": replace(label_params(args.label_param), seed=0).to_dict()
        | {"labeller_version": LABELLER_VERSION, "seed": "per object: object_seed(seed, name)"},
        "intrinsics": camera.DEFAULT_INTRINSICS.to_dict(),
        "view_sampling": asdict(camera.ViewSampling()),
        "workspace": [v.tolist() for v in camera.WORKSPACE],
        "table_clearance": camera.TABLE_CLEARANCE,
        "gripper": DEFAULT_GRIPPER.to_dict(),
        **physics_settings(),  # "physics" (physics.py's constants) and "execution" (the sim gripper's)
    }


def add_label_param_argument(ap) -> None:
    """--label-param, read by label_params: the builder's and the label validation's one flag."""
    ap.add_argument(
        "--label-param",
        action="append",
        default=[],
        metavar="KEY=VALUE",
        help="override a labels.LabelParams field (repeatable)",
    )


def label_params(overrides: list[str] | None):
    """LabelParams with KEY=VALUE overrides (e.g. n_anchors=300), each value of the field's type."""
    from .labels import LabelParams

    params = LabelParams()
    for item in overrides or []:
        key, _, value = item.partition("=")
        if key not in LabelParams.__dataclass_fields__ or key == "seed" or not value:
            raise SystemExit(
                f"--label-param {item!r}: expected KEY=VALUE with KEY one of "
                f"{sorted(set(LabelParams.__dataclass_fields__) - {'seed'})}"
            )
        kind = type(getattr(params, key))
        if kind is bool:  # bool("false") is True: spell the two values out
            if value.lower() not in ("true", "false", "1", "0"):
                raise SystemExit(f"--label-param {item!r}: {key} is true or false")
            params = replace(params, **{key: value.lower() in ("true", "1")})
        else:
            params = replace(params, **{key: kind(value)})
    return params


def select_objects(args) -> list[tuple]:
    """[(spec, split)] for the requested object set, split and limit."""
    from . import sources

    specs, split = sources.select(args.objects, scale=args.scale)
    wanted = ["train", "val"] if args.split == "all" else [args.split]
    if args.split not in ("train", "val", "all"):
        raise SystemExit(f"--split must be train, val or all, not {args.split!r}")
    chosen = {k: split[k] for k in wanted}
    if args.limit is not None:
        if args.split == "all":
            n_val = min(len(chosen["val"]), max(1, round(args.limit / 5))) if args.limit > 1 else 0
            chosen = {"train": chosen["train"][: args.limit - n_val], "val": chosen["val"][:n_val]}
        else:
            chosen = {k: v[: args.limit] for k, v in chosen.items()}
    try:
        sources.refuse_heldout([specs[n] for n in chosen.get("train", [])])
    except sources.HeldOutError as e:
        raise SystemExit(str(e)) from None
    return [(specs[n], k) for k in wanted for n in chosen[k]]


def object_label_params(params: dict, name: str, seed: int):
    """The LabelParams an object of a folder with these build params is labelled with (its own seed)."""
    from .labels import LabelParams

    fields = {k: v for k, v in params["labels"].items() if k in LabelParams.__dataclass_fields__}
    return LabelParams(**(fields | {"seed": object_seed(seed, name)}))


def build_object(spec, split: str, out: str, params: dict, seed: int) -> dict:
    """Builds one object's file; returns its manifest record or {"name", "reason"} on failure."""
    from . import camera, objects, scene
    from .labels import cached_labels

    s = object_seed(seed, spec.name)
    sc = None
    try:
        model = objects.load_object(spec)
        sc = scene.make_single_object_scene(model, seed=s)
        pose = sc.pose(sc.bodies[0])
        if not sc.in_workspace(sc.bodies[0]):  # the tasks' rule: at rest over the workspace, on the table
            raise objects.BrokenMeshError(
                f"{spec.name}: did not come to rest in the workspace (pose {np.round(pose[:3], 3).tolist()})"
            )
        labels = cached_labels(model, pose, object_label_params(params, spec.name, seed))
        views = camera.views_around(pose[:3], params["n_views"], seed=s)
        noise = params["depth_noise_sigma_at_1m"]
        clouds = camera.render_views(
            sc.client,
            views,
            noise_seed=(s if noise > 0 else None),
            noise_sigma_at_1m=noise,
            max_points_per_view=params["max_points_per_view"],
            seed=s,
        )
    except objects.BrokenMeshError as e:
        return {"name": spec.name, "split": split, "reason": str(e)}
    except Exception as e:  # a crash in one object must not stop the build: record it
        reason = f"{type(e).__name__}: {e} | {traceback.format_exc(limit=3)}"
        return {"name": spec.name, "split": split, "reason": reason}
    finally:
        if sc is not None:
            sc.close()
    offsets = np.concatenate([[0], np.cumsum([len(c) for c in clouds])]).astype(np.int64)
    arrays = {
        **labels.grasps.to_npz(np.float32, score=False),
        "grasp_good": labels.good.astype(bool),
        "view_points": np.concatenate(clouds).astype(np.float32) if clouds else np.zeros((0, 3), np.float32),
        "view_offsets": offsets,
        "camera_pose": views.astype(np.float32),
        "object_pose": pose.astype(np.float64),
    }
    path = Path(out) / "objects" / f"{spec.name}.npz"
    savez_atomic(path, compressed=True, **arrays)  # a file that exists is whole
    return record(spec.name, split, path)


def record(name: str, split: str, path: Path) -> dict:
    with np.load(path) as z:
        good = z["grasp_good"]
        n_views = len(z["view_offsets"]) - 1
    return {
        "name": name,
        "split": split,
        "file": f"objects/{path.name}",
        "n_good": int(good.sum()),
        "n_bad": int((~good).sum()),
        "n_views": int(n_views),
    }


# The builder as a task of evaluator.backends.fan_out: its workers' setup, then one job each, a
# job being ("object", build_object's arguments) or ("scene", build_scene's).
def setup(config: dict) -> None:
    os.environ.setdefault("OMP_NUM_THREADS", "1")


def run_trial(ctx, job) -> dict:
    from .scene_dataset import build_scene

    kind, job_args = job
    return (build_object if kind == "object" else build_scene)(*job_args)


def _built(ended) -> dict:
    """The record of a finished job; a worker that died under its job is that job's failure."""
    from evaluator import backends

    from .scene_dataset import scene_name, scene_split

    if ended.kind == backends.DONE:
        return ended.value
    kind, job_args = ended.job
    if kind == "object":
        name, split = job_args[0].name, job_args[1]
    else:
        name, split = scene_name(job_args[0]), scene_split(job_args[0])
    return {"name": name, "split": split, "reason": f"{ended.kind}: {ended.value}"}


def _fan_out(kind: str, jobs: list[tuple], args, total: int, failures: dict, ffile: Path):
    """Runs the jobs of one kind ("object", "scene") on --workers workers of --backend and yields
    each finished record; a failure ({"reason"}) goes into `failures` and failures.jsonl as it comes."""
    from tqdm import tqdm

    desc = f"{kind}s"
    bar = tqdm(total=total, initial=total - len(jobs), desc=desc, unit=kind, file=sys.stderr)
    work = [(kind, j) for j in jobs]
    if work and (args.workers > 1 or args.backend.name != "local"):
        from evaluator.backends import fan_out

        task = "evaluator.world.build_dataset"  # not __name__: that is __main__ under `python -m`
        pool = fan_out(work, task, {}, backend=args.backend, workers=args.workers, max_jobs_per_worker=50, name=desc)
        results = map(_built, pool)
    else:
        pool, results = None, (run_trial(None, w) for w in work)  # in this process
    try:
        for res in results:
            if "reason" in res:
                failures[res["name"]] = res
                with open(ffile, "a") as fh:
                    fh.write(json.dumps(res) + "\n")
            else:
                yield res
            bar.update(1)
            bar.set_postfix(failed=len(failures))
    finally:
        bar.close()
        if pool is not None:
            pool.close()  # stops the workers


def scene_jobs(args, jobs, done: dict, failures: dict, out: Path, params: dict) -> tuple[list, dict, list]:
    """(build_scene argument tuples still to run, records of the scenes already built, the wanted
    scenes' names) for --scenes; each scene draws from the built objects of its split. A scene
    recorded as failed is not tried again; one built with older scene labels is built again."""
    from .scene_dataset import SCENE_LABELS_VERSION, scene_labels_version, scene_members, scene_name, scene_split

    wanted = [i for i in range(args.scenes) if args.split in ("all", scene_split(i))]
    built = {
        k: {s.name: (s, out / "objects" / f"{s.name}.npz") for s, sp in jobs if sp == k and s.name in done}
        for k in ("train", "val")
    }
    todo, records = [], {}
    for i in wanted:
        name, pool = scene_name(i), built[scene_split(i)]
        path = out / "scenes" / f"{name}.npz"
        if path.exists() and scene_labels_version(path) == SCENE_LABELS_VERSION:
            records[name] = scene_record(name, scene_split(i), path)
        elif name not in failures:
            members = [pool[n] for n in scene_members(i, list(pool), args.seed)]
            todo.append((i, members, str(out), params, args.seed))
    return todo, records, [scene_name(i) for i in wanted]


def scene_record(name: str, split: str, path: Path) -> dict:
    with np.load(path) as z:
        good = z["grasp_good"]
        return {
            "name": name,
            "split": split,
            "file": f"scenes/{path.name}",
            "n_objects": len(z["object_names"]),
            "n_good": int(good.sum()),
            "n_bad": int((~good).sum()),
            "n_views": len(z["view_offsets"]) - 1,
        }


def build(args) -> dict:
    out = Path(args.out)
    (out / "objects").mkdir(parents=True, exist_ok=True)
    params = build_params(args)
    pfile = out / "build_params.json"
    # Which objects (--objects, split, limit) and how many scenes may change between runs, so a
    # folder can grow; what goes into each object's file may not.
    selection = ("objects", "split", "limit", "scenes")
    per_object = {k: v for k, v in json.loads(json.dumps(params)).items() if k not in selection}
    if pfile.exists():
        old = json.loads(pfile.read_text())
        old_per_object = {k: v for k, v in old["params"].items() if k not in selection}
        if old_per_object != per_object or old["seed"] != args.seed:
            raise SystemExit(f"{out} was built with other parameters or seed ({pfile}); use another --out")
    else:
        write_json_atomic(pfile, indent=1, data={"params": per_object, "seed": args.seed})
    jobs = select_objects(args)
    ffile = out / "failures.jsonl"
    failures = {}
    if ffile.exists():
        for line in ffile.read_text().splitlines():
            if line.strip():
                f = json.loads(line)
                failures[f["name"]] = f
    done, todo = {}, []
    for spec, split in jobs:
        path = out / "objects" / f"{spec.name}.npz"
        if path.exists():
            done[spec.name] = record(spec.name, split, path)
        elif spec.name not in failures:
            todo.append((spec, split, str(out), params, args.seed))
    t0 = time.time()
    for res in _fan_out("object", todo, args, len(jobs), failures, ffile):
        done[res["name"]] = res
    order = {spec.name: i for i, (spec, _) in enumerate(jobs)}
    wanted = set(order)
    objects_complete = all(n in done or n in failures for n in wanted)
    # Scenes draw from the built objects, so they wait until every object is done or failed.
    scenes, scenes_wanted = {}, []
    if args.scenes and objects_complete:
        (out / "scenes").mkdir(exist_ok=True)
        stodo, scenes, scenes_wanted = scene_jobs(args, jobs, done, failures, out, params)
        for res in _fan_out("scene", stodo, args, len(scenes_wanted), failures, ffile):
            scenes[res["name"]] = scene_record(res["name"], res["split"], out / res["file"])
    wanted |= set(scenes_wanted)
    manifest = {
        "generator_version": GENERATOR_VERSION,
        "params": params,
        "seed": args.seed,
        "complete": objects_complete and all(n in scenes or n in failures for n in scenes_wanted),
        "objects": sorted((r for n, r in done.items() if n in order), key=lambda r: order[r["name"]]),
        "scenes": sorted(scenes.values(), key=lambda r: r["name"]),
        "failures": [
            {"name": f["name"], "split": f.get("split"), "reason": f["reason"]}
            for n, f in sorted(failures.items())
            if n in wanted
        ],
        "build_seconds_this_run": round(time.time() - t0, 1),
    }
    write_json_atomic(out / "manifest.json", manifest, indent=1)
    return manifest


def parse_args(argv=None):
    from evaluator import backends

    ap = argparse.ArgumentParser(
        description=__doc__.split("\n")[0], formatter_class=argparse.RawDescriptionHelpFormatter
    )
    ap.add_argument("--out", required=True, help="dataset folder (created; resumed when it exists)")
    ap.add_argument("--split", default="all", help="train, val or all (default all)")
    ap.add_argument(
        "--objects",
        default="random_urdfs",
        help="random_urdfs (default), household[:COUNT[:SEED[:FAMILY,...]]], heldout (val only), a folder of "
        "URDF/OBJ/STL files, or several joined by + (evaluator/world/sources.py)",
    )
    ap.add_argument("--scale", type=float, default=None, help="metres per mesh unit for bare OBJ/STL files")
    ap.add_argument(
        "--limit", type=int, default=None, help="at most N objects in all (train:val kept 4:1 with --split all)"
    )
    ap.add_argument(
        "--scenes",
        type=int,
        default=0,
        help="clutter scenes of 2-10 built objects in the tray, every fifth one val "
        "(evaluator/world/scene_dataset.py); built once every object is done",
    )
    ap.add_argument("--workers", type=int, default=1, help="parallel workers: processes, or Ray actors")
    backends.add_backend_arguments(ap)
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--views", type=int, default=N_VIEWS)
    ap.add_argument(
        "--max-view-points", type=int, default=2048, help="each view's cloud is subsampled to at most this (seeded)"
    )
    ap.add_argument("--noise", type=float, default=0.0, help="depth noise sigma at 1 m, metres (0: none)")
    add_label_param_argument(ap)
    args = ap.parse_args(argv)
    if args.workers < 1 or (args.limit is not None and args.limit < 1) or args.views < 1:
        ap.error("--workers, --limit and --views must be positive")
    if args.scenes < 0:
        ap.error("--scenes must be 0 or more")
    args.backend = backends.backend_from_args(ap, args)
    return args


def main(argv=None) -> None:
    os.environ.setdefault("OMP_NUM_THREADS", "1")
    args = parse_args(argv)
    m = build(args)
    print(
        f"{args.out}: {len(m['objects'])} objects, {len(m['scenes'])} scenes, {len(m['failures'])} failures, "
        f"complete={m['complete']}"
    )
    for f in m["failures"]:
        print(f"  failed {f['name']}: {f['reason'].splitlines()[0][:200]}")


if __name__ == "__main__":
    main()
