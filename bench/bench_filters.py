"""The grasp filters' cost: what keep-out boxes, the occlusion and antipodal tests, the guessed unseen sides and
the backed-off fallback add to one /detect.

    python bench/bench_filters.py [--reps 20]

Detector.detect with the shipped checkpoint (1 torch thread), timed interleaved in one run:
- bin: a 6x4x10 cm box on a 30 cm table (tests' box_scene, 2048 points) with a bin wall 1 cm from
  it (600 points); top_k 50, collision check with a 2 mm margin and a crop above the table, as the
  evaluator's clutter attempts ask, without and with a keep-out box around the wall;
- seen faces: the box scene as a camera up and to the side sees it (4096 points, its far faces left out),
  without and with that camera's position (the occlusion test), with the antipodal test, with both
  (what the evaluator asks since its protocol 6), and with both and the guessed unseen sides (complete_hidden)
  or the seen faces' outlines (outline_check);
- card: a 6x4 cm card 8 mm thick seen from straight above (tests' card_scene), as protocol 6 asks, without and
  with outline_check (every pad there slides on the top face, so the outlines judge them all);
- flat: a 5 mm plate on the table, whose candidates all dip into the table, so the detector backs
  them off (Detector._backed_off), against the same request on the 10 cm box, which finds free
  grasps at once.
Prints median and p95 in ms, and each pair's ratio of medians; never passes or fails on time.
"""

from __future__ import annotations

import argparse
import statistics
import sys
import time
from pathlib import Path

REPO = Path(__file__).resolve().parent.parent
sys.path.insert(0, str(REPO))
sys.path.insert(0, str(REPO / "tests"))

import numpy as np  # noqa: E402
from conftest import SEEN_FROM, box_scene, card_scene, seen_faces  # noqa: E402

from model.detector import Detector  # noqa: E402

BOX = ([-0.25, -0.25, 0.002], [0.25, 0.25, 0.3])
ABOVE = (0.0, 0.0, 0.5)  # card_scene's camera


def plate_scene(seed: int = 0) -> np.ndarray:
    rng = np.random.default_rng(seed)
    top = np.column_stack([rng.uniform(-0.025, 0.025, 1500), rng.uniform(-0.0225, 0.0225, 1500), np.full(1500, 0.005)])
    side = np.column_stack([np.full(200, 0.025), rng.uniform(-0.0225, 0.0225, 200), rng.uniform(0, 0.005, 200)])
    table = np.column_stack([rng.uniform(-0.15, 0.15, (1500, 2)), np.zeros(1500)])
    table = table[(np.abs(table[:, 0]) > 0.025) | (np.abs(table[:, 1]) > 0.0225)]
    return np.concatenate([top, side, table]).astype(np.float32)


def wall_scene(seed: int = 0) -> np.ndarray:
    rng = np.random.default_rng(seed)
    wall = np.column_stack([rng.uniform(0.04, 0.045, 600), rng.uniform(-0.1, 0.1, 600), rng.uniform(0.0, 0.06, 600)])
    return np.concatenate([box_scene(2048, seed=seed), wall.astype(np.float32)])


def main() -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--reps", type=int, default=20)
    args = p.parse_args()
    det = Detector.load(None, threads=1)
    checked = {"top_k": 50, "collision_check": True, "collision_margin": 0.002}
    wall_box = [([0.039, -0.11, -0.01], [0.046, 0.11, 0.07])]
    cases = {
        "bin": (wall_scene(), checked | {"workspace": BOX}),
        "bin, + keep-out box": (
            wall_scene(),
            checked | {"workspace": BOX, "keep_out": wall_box},
        ),
        "seen faces": (seen_faces(box_scene(4096)), checked | {"workspace": BOX}),
        "seen faces, + camera_position": (
            seen_faces(box_scene(4096)),
            checked | {"workspace": BOX, "camera_position": SEEN_FROM},
        ),
        "seen faces, + antipodal_check": (
            seen_faces(box_scene(4096)),
            checked | {"workspace": BOX, "antipodal_check": True},
        ),
        "seen faces, + both": (
            seen_faces(box_scene(4096)),
            checked | {"workspace": BOX, "camera_position": SEEN_FROM, "antipodal_check": True},
        ),
        "seen faces, + both + complete_hidden": (
            seen_faces(box_scene(4096)),
            checked
            | {"workspace": BOX, "camera_position": SEEN_FROM, "antipodal_check": True, "complete_hidden": True},
        ),
        "seen faces, + both + outline_check": (
            seen_faces(box_scene(4096)),
            checked | {"workspace": BOX, "camera_position": SEEN_FROM, "antipodal_check": True, "outline_check": True},
        ),
        "card, protocol 6": (
            card_scene()[0],
            checked | {"workspace": BOX, "camera_position": ABOVE, "antipodal_check": True},
        ),
        "card, + outline_check": (
            card_scene()[0],
            checked | {"workspace": BOX, "camera_position": ABOVE, "antipodal_check": True, "outline_check": True},
        ),
        "box on the table (free at once)": (box_scene(2048, seed=1), checked | {"workspace": BOX}),
        "flat plate (backed off)": (plate_scene(), checked | {"workspace": BOX}),
    }
    for cloud, options in cases.values():
        det.detect(cloud, **options)  # warm-up
    times = {name: [] for name in cases}
    for _ in range(args.reps):  # interleaved, so a busy spell hits every case alike
        for name, (cloud, options) in cases.items():
            t = time.perf_counter()
            d = det.detect(cloud, **options)
            times[name].append(1000 * (time.perf_counter() - t))
            times[name + " #"] = (len(d.grasps), d.backed_off)
    print(f"Detector.detect, shipped checkpoint, 1 thread, {args.reps} rounds (ms)")
    print(f"{'case':36s} {'median':>8s} {'p95':>8s}  grasps  backed off (m)")
    for name in cases:
        t = sorted(times[name])
        n, back = times[name + " #"]
        print(f"{name:36s} {statistics.median(t):8.1f} {t[int(0.95 * (len(t) - 1))]:8.1f}  {n:6d}  {back:g}")
    med = {name: statistics.median(times[name]) for name in cases}
    ratios = [
        ("keep-out box / without", "bin, + keep-out box", "bin"),
        ("occlusion test (camera_position) / without", "seen faces, + camera_position", "seen faces"),
        ("antipodal test (antipodal_check) / without", "seen faces, + antipodal_check", "seen faces"),
        ("both tests (the evaluator's protocol 6) / without", "seen faces, + both", "seen faces"),
        ("+ complete_hidden / protocol 6", "seen faces, + both + complete_hidden", "seen faces, + both"),
        ("+ outline_check / protocol 6", "seen faces, + both + outline_check", "seen faces, + both"),
        ("card: + outline_check / protocol 6", "card, + outline_check", "card, protocol 6"),
        ("backed off (flat plate) / free at once (box)", "flat plate (backed off)", "box on the table (free at once)"),
    ]
    for label, a, b in ratios:
        print(f"{label}: {med[a] / med[b]:.2f}x")
    return 0


if __name__ == "__main__":
    sys.exit(main())
