"""A pin on what /detect answers: the same grasps for the same clouds and options, bit for bit
after rounding, across refactorings of the service and the Detector.

The hashes were computed with the code of 2026-12-16 (before the service and Detector were
restructured for issues 11 and 14) and recomputed, unchanged code, for the shipped checkpoints
d2f2f3b8 (the fine-tune on household shapes and clutter scenes), 81e47603 (its fine-tune on
mixed_v6 with 1-2 views per cloud), 985116ef (its fine-tune on mixed_v6 with version-2 scene
labels), c9c7d11f (a second such round, another seed), 5dbfd450 (a third, on mixed_v7's 1,000
scenes), f61451e9 (a fourth, on mixed_v8: the tins and 1,400 scenes) and 03d6e4a1 (two rounds on
mixed_v9: the mugs and 1,800 scenes). They move, on purpose, only when
the model changes (retraining, a new shipped checkpoint) or when the clouds change (the box scene
in conftest, other world changes); then recompute them with `PIN_PRINT=1 pytest -s` on this file
and say why in the commit. Any other change that moves them changed the results.

Grasps are rounded to 1e-5 (positions in metres, rotation entries, widths, scores): far below
what matters for a grasp, far above float noise between torch thread counts.
"""

from __future__ import annotations

import hashlib
import json
import os

import numpy as np
import pytest
from conftest import box_scene

# (name, cloud seed, points, options)
CASES = [
    ("default", 0, 2048, {"top_k": 10}),
    ("collision", 1, 2048, {"top_k": 20, "collision_check": True}),
    ("crop", 2, 3000, {"top_k": 10, "workspace_min": [-0.1, -0.1, 0.005], "workspace_max": [0.1, 0.1, 0.2]}),
    ("max_opening", 3, 2048, {"top_k": 10, "max_opening": 0.06}),
    (
        "everything",
        4,
        4096,
        {
            "top_k": 15,
            "collision_check": True,
            "max_opening": 0.07,
            "workspace_min": [-0.12, -0.12, -0.01],
            "workspace_max": [0.12, 0.12, 0.3],
        },
    ),
]

PINS = {
    "default": "d8ad781d8b52071b555fe5f2f1824fcf862f6506a7b345442d155888938f6386",
    "collision": "11ffafd0fbfa2cae6c73783b306b5d49565f8f49233d8180fa9a8e02bca4fc5d",
    "crop": "e6b609f83e2f5a73086515c30d12f5e1d6a750ae077b83fac3eb18d211c6a450",
    "max_opening": "73d395f55972a13c6a0ffa669a8ca46858ff8a3e90e7382dc9ec115f7d8eaff8",
    "everything": "1f8215ee9d256e8987c10ac4200bbcde958b39a032f299f84adf11810e71d49d",
}


def digest(result: dict) -> str:
    """sha256 of the counts and every grasp's position, rotation, width and score, rounded."""
    grasps = [
        [np.round(np.asarray(g[k], dtype=np.float64), 5).tolist() for k in ("position", "rotation", "width", "score")]
        for g in result["grasps"]
    ]
    counts = [result[k] for k in ("points_received", "points_in_workspace", "points_used")]
    text = json.dumps({"counts": counts, "grasps": grasps}).replace("-0.0,", "0.0,").replace("-0.0]", "0.0]")
    return hashlib.sha256(text.encode()).hexdigest()


@pytest.fixture(scope="module")
def http(live_server):
    with live_server.client() as client:
        yield client


@pytest.mark.parametrize("name,seed,n,options", CASES, ids=[c[0] for c in CASES])
def test_detect_output_is_pinned(http, name, seed, n, options):
    cloud = box_scene(n, seed=seed)
    r = http.post("/detect", json={"points": cloud.tolist(), **options})
    assert r.status_code == 200, r.text
    result = r.json()
    assert len(result["grasps"]) == options["top_k"], "every pinned case has top_k feasible grasps"
    if os.environ.get("PIN_PRINT"):
        print(f'    "{name}": "{digest(result)}",')
    assert digest(result) == PINS[name], f"/detect output for {name!r} moved (see the module docstring)"
