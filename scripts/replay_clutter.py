"""Replay clutter scenes of a results folder and say, for every executed grasp, what the records do not:
how far the grasp lay from the target's centre of mass when it was tried, the target's mass, and, after
a drop or an empty grasp, which bodies touch the target and whether one rests on top of it.

    python scripts/replay_clutter.py --url http://127.0.0.1:8000 --out runs/headline/val [--scenes N]

The service must run the checkpoint the folder was made with (checked); the replay is the same run
(same seeds), so every attempt's outcome must equal the recorded one (checked, per scene). Prints one
line per attempt and, at the end, the median grasp-to-centre distance by outcome.
"""

from __future__ import annotations

import argparse
import json
import sys
from collections import defaultdict
from pathlib import Path

import numpy as np
import pybullet as p

sys.path.insert(0, str(Path(__file__).resolve().parent.parent))

from evaluator import clutter  # noqa: E402
from evaluator.grasping import worker_context  # noqa: E402
from evaluator.world.sim_gripper import SimGripper  # noqa: E402

ON_TOP = -0.5  # a contact whose normal (from the other body onto the target) points this far down: it rests on it


def measured(execute, notes: list):
    """SimGripper.execute, also noting each grasp's distance from the target's centre of mass and mass,
    and what touches the target after a drop or an empty grasp."""

    def wrapped(hand, position, rotation, target):
        com = np.array(p.getBasePositionAndOrientation(target, physicsClientId=hand.client)[0])
        note = {
            "com_distance": float(np.linalg.norm(np.asarray(position, dtype=float) - com)),
            "mass": p.getDynamicsInfo(target, -1, physicsClientId=hand.client)[0],
        }
        out = execute(hand, position, rotation, target)
        if out.reason in ("dropped", "empty_grasp"):
            contacts = [c for c in p.getContactPoints(bodyA=target, physicsClientId=hand.client) if c[2] != hand.body]
            note["touching"] = sorted({c[2] for c in contacts})
            note["on_top"] = sorted({c[2] for c in contacts if c[7][2] < ON_TOP})
        notes.append({"reason": out.reason, **note})
        return out

    return wrapped


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--url", required=True)
    ap.add_argument("--out", type=Path, required=True, help="a results folder with a clutter run")
    ap.add_argument("--scenes", type=int, default=None, help="replay only the first N scenes")
    args = ap.parse_args()
    run = json.loads((args.out / "run.json").read_text())["clutter"]
    records = {}
    for line in (args.out / "trials.jsonl").read_text().splitlines():
        r = json.loads(line)
        if r.get("task") == "clutter" and "attempts" in r:
            records[r["key"]] = r
    ctx = worker_context({**run, "url": args.url, "out": "/tmp/replay_clutter"})
    info = ctx["client"].model_info()
    if info.get("checkpoint_hash") != run["checkpoint_hash"]:
        raise SystemExit(f"the service runs {info.get('checkpoint_hash')}, the folder {run['checkpoint_hash']}")
    notes: list = []
    SimGripper.execute = measured(SimGripper.execute, notes)
    distances = defaultdict(list)
    for key in sorted(records)[: args.scenes]:
        r = records[key]
        start = len(notes)
        out = clutter.run_trial(ctx, {k: r[k] for k in ("key", "index", "objects", "seed")})
        replayed, recorded = [a["reason"] for a in out["attempts"]], [a["reason"] for a in r["attempts"]]
        if replayed != recorded:
            raise SystemExit(f"{key}: the replay differs from the record ({replayed} against {recorded})")
        for note in notes[start:]:
            distances[note["reason"]].append(note["com_distance"])
            print(key, json.dumps(note), flush=True)
    for reason, d in sorted(distances.items()):
        print(f"{reason}: {len(d)} grasps, grasp-to-centre distance median {1000 * np.median(d):.0f} mm")
    return 0


if __name__ == "__main__":
    sys.exit(main())
