"""Which saved attempts the guessed-unseen-side test (/detect complete_hidden) would refuse, by outcome.

    python scripts/replay_clutter.py --url URL --out runs/mug_clutter/p6 --save runs/mug_clutter/p6_saved
    python scripts/complete_hidden_offline.py --saved runs/mug_clutter/p6_saved [--margin 0.006]

For each attempt saved by the replay (its cloud, executed grasp, outcome and /detect options), the test of
model.completion on the executed grasp, over the attempt's objects (its workspace crop less its keep-out
boxes, as the detector takes them) and its camera; prints, per outcome, how many attempts it would refuse.
`--margin` grows the hand by that much (the detector uses none).
"""

from __future__ import annotations

import argparse
import json
import sys
from collections import Counter
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent.parent))

from model.completion import HiddenSides  # noqa: E402
from model.detector import in_box, in_boxes  # noqa: E402
from model.geometry import Grasps  # noqa: E402
from model.occlusion import OcclusionMap  # noqa: E402


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--saved", type=Path, required=True, help="a folder of replay_clutter.py --save")
    ap.add_argument("--margin", type=float, default=0.0)
    args = ap.parse_args()
    attempts, refused = Counter(), Counter()
    for path in sorted(args.saved.glob("*.npz")):
        saved = np.load(path)
        note, request = json.loads(str(saved["notes"])), json.loads(str(saved["request"]))
        cloud = saved["cloud"].astype(np.float64)
        boxes = [(b[:3], b[3:]) for b in np.asarray(request.get("keep_out", []), dtype=float).reshape(-1, 6)]
        objects = cloud[in_box(cloud, (request["workspace_min"], request["workspace_max"])) & ~in_boxes(cloud, boxes)]
        camera = request["camera_position"]
        grasp = Grasps(saved["position"][None], saved["rotation"][None], np.zeros(1), np.zeros(1))
        sides = HiddenSides(objects, camera, OcclusionMap(cloud, camera))
        attempts[note["reason"]] += 1
        refused[note["reason"]] += int(sides.collides(grasp, margin=args.margin)[0])
    for reason, n in attempts.most_common():
        print(f"{reason}: {n} attempts, {refused[reason]} refused")
    return 0


if __name__ == "__main__":
    sys.exit(main())
