"""A pin on what /detect answers: the same grasps for the same clouds and options, bit for bit
after rounding, across refactorings of the service and the Detector.

The hashes were computed with the code of 2026-12-16 (before the service and Detector were
restructured for issues 11 and 14) and recomputed, unchanged code, for the shipped checkpoints
d2f2f3b8 (the fine-tune on household shapes and clutter scenes), 81e47603 (its fine-tune on
mixed_v6 with 1-2 views per cloud), 985116ef (its fine-tune on mixed_v6 with version-2 scene
labels), c9c7d11f (a second such round, another seed) and 5dbfd450 (a third, on mixed_v7's 1,000
scenes). They move, on purpose, only when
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
    "default": "fae5d586fd0cf22396b0e580f915378d07b321937088f23243256b51740df79c",
    "collision": "fc271ea40eed40e0a07252bcbc2766789c739f64c03847b0d4075705fa010885",
    "crop": "550c7b50dc25123a83b07dfa42bf9e55e242f78dcd410b71ac3a4d33f4230819",
    "max_opening": "7af714a8e95f4d8253e7b425a1d6b33a6ccd4614e7e3adfe45a51e1d3f114e32",
    "everything": "1664f809a593f45554f3f3ea9900168a4877a14dc75b52a341ab95c27c20d380",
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
