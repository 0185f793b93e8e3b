"""Validate ground-truth labels by physics: execute random good and bad labels in the sim gripper.

    python -m evaluator.world.validate_labels --split val --limit 10 --per-class 20 --workers 2
    python -m evaluator.world.validate_labels --split val --limit 10 --label-param physics=false   # analytic only
    python -m evaluator.world.validate_labels --dataset tests/data/tiny_dataset --per-class 20
    python -m evaluator.world.validate_labels --dataset datasets/val40_wide4 --new-against datasets/val40_dense

Each object rests alone on the table in the pose its labels were made for (verify.GraspWorld);
each sampled label is executed once by the evaluator's own execution (SimGripper, the default
ExecutionParams, not the labeller's lighter one) at a pose the labeller never tried: moved by an
offset drawn uniformly in a ball of radius --offset-mm and turned by an angle uniform in
[0, --tilt-deg] about a random axis, from a seed stream apart from the labeller's (0 and 0: the
label's own pose). Prints each class's success rate with its 95% Wilson interval and checks the
bars of issue 16: good >= 95%, bad <= 30% (exit status 1 when a bar is missed). Labels come from a
dataset folder (--dataset, of any --objects source) or are made by the current labeller (cached;
--label-param as for build_dataset) for random_urdfs objects of the committed split; objects run in
parallel over --workers. --new-against DIR keeps only the labels DIR lacks, so a labeller change's
additions are judged apart from what it kept (a class with none has 0 trials and meets its bar).
"""

from __future__ import annotations

import argparse
import collections
import json
import multiprocessing as mp
import os
import sys
from dataclasses import replace
from pathlib import Path

import numpy as np

from model.fileio import write_json_atomic
from model.geometry import Grasps

GOOD_BAR, BAD_BAR = 0.95, 0.30


def _jobs(args) -> list[tuple]:
    """(args, name, spec, dataset file or None) per object, in order."""
    from . import objects, sources

    if args.dataset:
        manifest = json.loads((Path(args.dataset) / "manifest.json").read_text())
        specs, _ = sources.select(manifest["params"]["objects"], scale=manifest["params"].get("scale"))
        return [
            (args, e["name"], specs[e["name"]], str(Path(args.dataset) / e["file"]))
            for e in manifest["objects"][: args.limit]
        ]
    specs = {s.name: s for s in objects.random_urdfs_objects()}
    return [(args, name, specs[name], None) for name in objects.split_names(args.split)[: args.limit]]


def _labels(args, name: str, spec, file: str | None):
    """(model, pose, positions, rotations, good) of one object."""
    from model.seeding import object_seed

    from . import objects, scene
    from .build_dataset import label_params
    from .labels import cached_labels

    model = objects.load_object(spec)
    if file is not None:
        with np.load(file) as z:
            grasps = Grasps.from_npz(z, source=file)
            pos, rot, good = grasps.position, grasps.rotation, z["grasp_good"]
            pose = z["object_pose"]
        if args.new_against:
            new = ~_labelled_in(Path(args.new_against) / "objects" / Path(file).name, pos, rot)
            pos, rot, good = pos[new], rot[new], good[new]
        return model, pose, pos, rot, good
    s = object_seed(args.seed, name)
    sc = scene.make_single_object_scene(model, seed=s)
    pose = sc.pose(sc.bodies[0])
    sc.close()
    lab = cached_labels(model, pose, replace(label_params(args.label_param), seed=s))
    return model, pose, lab.grasps.position, lab.grasps.rotation, lab.good


def _labelled_in(file: Path, pos: np.ndarray, rot: np.ndarray) -> np.ndarray:
    """(N,) bool: the grasp (pos, rot) is among file's labels (none when file is missing)."""
    if not file.exists():
        return np.zeros(len(pos), dtype=bool)
    with np.load(file) as z:
        other = Grasps.from_npz(z, source=str(file))
    key = np.round(np.concatenate([other.position, other.rotation.reshape(-1, 9)], 1), 6)
    known = {tuple(r) for r in key}
    mine = np.round(np.concatenate([pos, rot.reshape(-1, 9)], 1), 6)
    return np.array([tuple(r) in known for r in mine], dtype=bool)


def validate_object(job) -> dict:
    """One object's executions: {"name", "good": [wins, n], "bad": [wins, n], "reasons": {...}}."""
    from model.seeding import object_seed

    from .verify import GraspWorld, perturbed

    args, name, spec, file = job
    model, pose, pos, rot, good = _labels(args, name, spec, file)
    # Its own stream: the labeller's perturbations come from default_rng([labeller seed, 1]).
    rng = np.random.default_rng([object_seed(args.seed, name), 2])
    row = {"name": name, "reasons": {"good": collections.Counter(), "bad": collections.Counter()}}
    with GraspWorld(model, pose) as world:
        for cls, want in (("good", True), ("bad", False)):
            idx = np.flatnonzero(good == want)
            idx = np.sort(rng.choice(idx, min(args.per_class, len(idx)), replace=False))
            pp, rp = perturbed(pos[idx], rot[idx], 1, args.offset_mm / 1000, args.tilt_deg, rng, within=True)
            wins = 0
            for j in range(len(idx)):
                out = world.execute(pp[j, 0], rp[j, 0])
                wins += out.success
                row["reasons"][cls][out.reason] += 1
            row[cls] = [wins, len(idx)]
    return row


def _init_worker():
    os.environ.setdefault("OMP_NUM_THREADS", "1")


def validate(args) -> dict:
    from tqdm import tqdm

    from model.metrics import Rate

    from .labels import LABELLER_VERSION, physics_settings

    jobs = _jobs(args)
    if args.workers > 1:
        pool = mp.get_context("spawn").Pool(args.workers, initializer=_init_worker)
        results = pool.imap(validate_object, jobs)  # in order: the result does not depend on --workers
    else:
        pool, results = None, map(validate_object, jobs)
    try:
        per_object = list(tqdm(results, total=len(jobs), desc="objects", file=sys.stderr))
    finally:
        if pool is not None:
            pool.terminate()
    counts = {c: [sum(r[c][0] for r in per_object), sum(r[c][1] for r in per_object)] for c in ("good", "bad")}
    reasons = {c: sum((r["reasons"][c] for r in per_object), collections.Counter()) for c in ("good", "bad")}
    rates = {c: Rate(*counts[c]) for c in counts}
    return {
        "command": "python -m evaluator.world.validate_labels " + " ".join(args.argv),
        "labeller_version": LABELLER_VERSION,
        **physics_settings(),  # the world the labels were executed in (grip force, friction, time step)
        "good": rates["good"].to_dict() | {"reasons": dict(reasons["good"])},
        "bad": rates["bad"].to_dict() | {"reasons": dict(reasons["bad"])},
        "bars": {"good_at_least": GOOD_BAR, "bad_at_most": BAD_BAR},
        "passed": rates["good"].value >= GOOD_BAR and rates["bad"].value <= BAD_BAR,
        "per_object": [{k: r[k] for k in ("name", "good", "bad")} for r in per_object],
        "source": args.dataset or f"labeller version {LABELLER_VERSION}, split {args.split}",
        "label_params": args.label_param or "defaults",
        "perturbation": {"offset_mm_at_most": args.offset_mm, "tilt_deg_at_most": args.tilt_deg},
        "seed": args.seed,
        "_rates": rates,
    }


def main(argv=None) -> int:
    from .build_dataset import add_label_param_argument

    os.environ.setdefault("OMP_NUM_THREADS", "1")
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--dataset", default=None, help="a dataset folder (default: label objects of --split now)")
    ap.add_argument("--split", default="val", help="train, val or all (without --dataset)")
    ap.add_argument("--limit", type=int, default=10, help="objects")
    ap.add_argument("--per-class", type=int, default=20, help="good and bad labels executed per object")
    ap.add_argument(
        "--offset-mm", type=float, default=5.0, help="executed poses move by up to this (uniform in a ball)"
    )
    ap.add_argument("--tilt-deg", type=float, default=5.0, help="and turned by up to this about a random axis")
    add_label_param_argument(ap)
    ap.add_argument(
        "--new-against",
        default=None,
        metavar="DIR",
        help="execute only the labels DIR's file of the same object lacks (a labeller change's additions)",
    )
    ap.add_argument("--workers", type=int, default=1, help="processes (objects in parallel)")
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--out", default=None, help="write the result as JSON here")
    args = ap.parse_args(argv)
    args.argv = list(sys.argv[1:] if argv is None else argv)
    if args.limit < 1 or args.per_class < 1 or args.workers < 1:
        ap.error("--limit, --per-class and --workers must be positive")
    if args.offset_mm < 0 or args.tilt_deg < 0:
        ap.error("--offset-mm and --tilt-deg must not be negative")
    if args.new_against and not args.dataset:
        ap.error("--new-against compares a --dataset's labels with another folder's")
    if args.dataset and args.label_param:
        ap.error("--label-param applies to labels made now, not to a --dataset's")
    res = validate(args)
    rates = res.pop("_rates")
    print(f"good labels: {rates['good']}   (bar >= {GOOD_BAR:.0%})   {dict(res['good']['reasons'])}")
    print(f"bad labels:  {rates['bad']}   (bar <= {BAD_BAR:.0%})   {dict(res['bad']['reasons'])}")
    print("PASSED" if res["passed"] else "FAILED: fix the labeller or the gripper, not the bars")
    if args.out:
        write_json_atomic(args.out, res, indent=1)
    return 0 if res["passed"] else 1


if __name__ == "__main__":
    sys.exit(main())
