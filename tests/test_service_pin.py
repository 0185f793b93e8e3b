"""A pin on what /detect answers: the same grasps for the same clouds and options, bit for bit
after rounding, across refactorings of the service and the Detector.

The hashes were computed with the code of 2026-12-16 (before the service and Detector were
restructured for issues 11 and 14) and recomputed, unchanged code, for the shipped checkpoints
d2f2f3b8 (the fine-tune on household shapes and clutter scenes), 81e47603 (its fine-tune on
mixed_v6 with 1-2 views per cloud), 985116ef (its fine-tune on mixed_v6 with version-2 scene
labels) and c9c7d11f (a second such round, another seed). They move, on purpose, only when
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
    "default": "73b1c1db2e4a83a02528fd0eea662ff15da192e9e53a63a0a0bfe16642a769e1",
    "collision": "a1b2b551c86dbe538e916ba0bbc04ec5bc2e147d68b32c1b57a5968d8c27619e",
    "crop": "fdf364ddeebfc52abd666bd9472e9c2a9cbd26b8296df273e6dd881780feda43",
    "max_opening": "a0fe1897884298bf80e6a2494d112c13ea60286b2e1c12c6b5733ffb19c2a667",
    "everything": "f0c5e84547a6391ec258307871954645fbef0dd4d265ce80194ba9244857c51a",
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
