"""Why two results folders of the same single trials differ, as the antipodal test sees it: for every trial
the first folder won and the second lost, render the trial's view again (same seed, same cloud) and print
how square each folder's executed grasp meets the surface under each finger (model.contact_normals:
median |cos| between the closing axis and the surface normals where the finger lands; nan: not judged),
on the whole posted cloud and on the objects' points only (no table).

    python scripts/compare_pad_alignment.py runs/thin/no-antipodal-check runs/thin/antipodal-check

No service is needed: the grasps are the folders' records. The first folder's run.json names the objects.
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent.parent))

from evaluator import object_sets  # noqa: E402
from evaluator.grasping import render_scene_cloud  # noqa: E402
from evaluator.world import scene  # noqa: E402
from model.contact_normals import MIN_PAD_COS, pad_alignment  # noqa: E402
from model.geometry import Grasps  # noqa: E402


def single_trials(folder: Path) -> dict:
    records = (json.loads(line) for line in (folder / "trials.jsonl").open())
    return {r["key"]: r for r in records if r.get("task") == "single"}


def as_grasps(executed: dict) -> Grasps:
    return Grasps(
        np.array([executed["position"]]),
        np.array([executed["rotation"]]),
        np.array([executed["width"]]),
        np.array([executed["score"]]),
    )


def describe(grasp: dict, cloud: np.ndarray, objects: np.ndarray) -> str:
    g = as_grasps(grasp)
    approach = np.array(grasp["rotation"])[:, 0]
    whole, own = pad_alignment(cloud, g)[0], pad_alignment(objects, g)[0]
    shape = f"approach z {approach[2]:+.2f}, width {grasp['width'] * 1000:.0f} mm"
    return f"{shape}, cloud {whole.round(2)}, objects {own.round(2)}"


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("won", type=Path, help="results folder whose successes to look at")
    ap.add_argument("lost", type=Path, help="results folder of the same trials that failed them")
    args = ap.parse_args()
    won, lost = single_trials(args.won), single_trials(args.lost)
    config = json.loads((args.won / "run.json").read_text())["single"]
    models = object_sets.ModelCache(object_sets.specs_from_dicts(config["objects"]))
    keys = [k for k in sorted(won) if k in lost and won[k]["outcome"] == "success" != lost[k]["outcome"]]
    print(f"{len(keys)} trials {args.won} won and {args.lost} lost; the cone's |cos| is {MIN_PAD_COS:.3f}")
    for key in keys:
        a, b = won[key], lost[key]
        sc = scene.make_single_object_scene(models.get(a["object"]), seed=a["seed"])
        try:
            objects, _, table = render_scene_cloud(sc.client, np.array(a["camera_pose"]), a["seed"])
        finally:
            sc.close()
        cloud = np.concatenate([objects, table])
        print(f"{key} {a['object']}")
        print(f"  won:  {describe(a['grasp_executed'], cloud, objects)}")
        executed = b.get("grasp_executed")
        print(f"  lost: {describe(executed, cloud, objects) if executed else 'no grasp executed'} ({b['reason']})")


if __name__ == "__main__":
    main()
