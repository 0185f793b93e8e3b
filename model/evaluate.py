"""Validation AP of checkpoints: the model card's tables (the shape of the paper's Tables 3-5).

    python -m model.evaluate --checkpoint model/checkpoints/default --data datasets/mixed_v9 [--write] [--key heldout]

AP_H / AP_E (model.metrics) over the validation objects' fixed clouds (cloud 0 of
model.data.object_cloud, the evaluator's `ap` task draws the same) through the Detector, top 10
after NMS: at 1, 5 and 20 views (2048 points) and at 2048, 1024, 512
and 256 points (5 views); and, where the dataset has validation clutter scenes, over those at 1
and 5 views. --write stores the tables in the checkpoint's model card. The ablation
table (variants trained with one budget) is model.ablation's.
"""

from __future__ import annotations

import argparse
import json
import shlex
import sys
import time

import numpy as np
import torch

from .checkpoint import load_checkpoint, write_card
from .data import GraspDataset, object_cloud
from .detector import Detector
from .gripper import DEFAULT_GRIPPER
from .metrics import ap_h_e
from .network import GDN


def validation_clouds(
    dataset: GraspDataset, n_views: int, n_points: int, max_objects: int = 0, seed: int = 0
) -> list[np.ndarray]:
    """The fixed cloud of each validation object (the first max_objects; 0: all)."""
    objects = dataset.objects[: max_objects or None]
    return [object_cloud(o, n_views, n_points, seed, i)[0] for i, o in enumerate(objects)]


def validation_ap(
    model: GDN,
    dataset: GraspDataset,
    n_views: int,
    n_points: int = 2048,
    max_objects: int = 0,
    batch: int = 8,
    seed: int = 0,
    gripper=DEFAULT_GRIPPER,
) -> dict:
    """Mean AP_H / AP_E over the validation objects' fixed clouds, through the Detector's path.

    A cloud too small for the Detector counts as AP 0 (it got no grasps)."""
    det = Detector(model, gripper)
    was_training = model.training
    model.eval()
    clouds = validation_clouds(dataset, n_views, n_points, max_objects, seed)
    usable = [i for i, c in enumerate(clouds) if len(c) >= det.min_points]
    ap = np.zeros((len(clouds), 2))
    for s in range(0, len(usable), batch):
        idx = usable[s : s + batch]
        for i, d in zip(idx, det.detect_batch([clouds[i] for i in idx], top_k=10)):
            ap[i] = ap_h_e(d.grasps, dataset.objects[i].good)
    model.train(was_training)
    return {
        "ap_h": float(ap[:, 0].mean()),
        "ap_e": float(ap[:, 1].mean()),
        "clouds": len(clouds),
        "too_small": len(clouds) - len(usable),
        "views": n_views,
        "points": n_points,
    }


def tables(
    model: GDN, dataset: GraspDataset, max_objects: int = 0, gripper=DEFAULT_GRIPPER, scenes: GraspDataset | None = None
) -> dict:
    """The views and points tables; with `scenes` (the validation clutter scenes) also their AP at
    1 and 5 views (8 stored views per scene, so no 20-view row)."""
    views = [validation_ap(model, dataset, v, 2048, max_objects, gripper=gripper) for v in (1, 5, 20)]
    points = [validation_ap(model, dataset, 5, n, max_objects, gripper=gripper) for n in (2048, 1024, 512, 256)]
    out = {"views": views, "points": points}
    if scenes is not None:
        out["scenes"] = [validation_ap(model, scenes, v, 2048, max_objects, gripper=gripper) for v in (1, 5)]
    return out


def main(argv=None) -> int:
    p = argparse.ArgumentParser(
        prog="python -m model.evaluate", description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter
    )
    p.add_argument("--checkpoint", required=True)
    p.add_argument("--data", required=True)
    p.add_argument("--max-objects", type=int, default=0, help="at most this many validation objects (0: all)")
    p.add_argument("--threads", type=int, default=1)
    p.add_argument("--write", action="store_true", help="store the results in the checkpoint's model card")
    p.add_argument(
        "--key",
        default="evaluation",
        choices=["evaluation", "heldout"],
        help="the card's table it goes into: evaluation (validation objects) or heldout (the public held-out set)",
    )
    args = p.parse_args(argv)
    torch.set_num_threads(args.threads)
    dataset = GraspDataset(args.data, "val")
    has_scenes = any(s.get("split") == "val" for s in dataset.manifest.get("scenes", []))
    scenes = GraspDataset(args.data, "val", records="scenes") if has_scenes else None
    model, gripper, card, _ = load_checkpoint(args.checkpoint)
    t0 = time.time()
    result = tables(model, dataset, args.max_objects, gripper, scenes)
    result["note"] = (
        f"{result['views'][0]['clouds']} {'held-out' if args.key == 'heldout' else 'validation'} objects of "
        f"{args.data} (manifest sha256 "
        f"{dataset.manifest_sha256[:12]}), one fixed cloud each; command: "
        f"`{shlex.join(['python', '-m', 'model.evaluate', *(sys.argv[1:] if argv is None else argv)])}`"
    )
    result["wall_time_s"] = time.time() - t0
    print(json.dumps({"evaluation": result}, indent=2))
    if args.write:
        card[args.key] = result
        write_card(args.checkpoint, card)
    return 0


if __name__ == "__main__":
    sys.exit(main())
