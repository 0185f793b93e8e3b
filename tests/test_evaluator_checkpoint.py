"""Smoke test of the shipped checkpoint (model/checkpoints/default) in the simulator: through a
real service (tests/conftest.py's live_server) and real PyBullet, the single-object task's own
trial finds grasps on a known object, and the executed grasps lift it.

The trials are seeded, so the outcome is the same on every run; a checkpoint that stopped
finding executable grasps on a plain object fails it.
"""

from __future__ import annotations

from pathlib import Path

import pybullet_data

from evaluator import single
from evaluator.world import objects
from model.seeding import derive_seed as trial_seed

KNOWN = "008"  # a random_urdfs validation object of about 10 cm
# 10 trials, at least 7 lifted: a checkpoint that stopped lifting fails it, and one unlucky seeded pose
# does not decide it (as one did with 3 trials and a bar of 2)
TRIALS = 10
MIN_SUCCESSES = 7


def test_shipped_checkpoint_grasps_a_known_object_in_the_simulator(live_server, tmp_path):
    spec = objects.spec_from_urdf(Path(pybullet_data.getDataPath()) / "random_urdfs" / KNOWN / f"{KNOWN}.urdf")
    ctx = single.setup({"url": live_server.url, "objects": [spec.to_dict()], "top_k": 50, "out": str(tmp_path)})
    try:
        results = [
            single.run_trial(
                ctx, {"key": f"single/{i:05d}", "index": i, "object": spec.name, "seed": trial_seed(0, "smoke", i)}
            )
            for i in range(TRIALS)
        ]
    finally:
        ctx["client"].close()
    assert all(r["n_grasps"] > 0 and r["n_feasible"] > 0 for r in results), [r["reason"] for r in results]
    successes = [r for r in results if r["outcome"] == "success"]
    assert len(successes) >= MIN_SUCCESSES, [r["reason"] for r in results]
    assert all(r["lift_height"] >= 0.075 for r in successes)  # the sim gripper's bar: half its 15 cm lift
