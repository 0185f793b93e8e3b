"""Post-processing benchmark: decode, NMS, widths and the collision filter of one /detect request,
the previous implementation (tests/reference_postprocess.py) against the current one, timed
interleaved in one run; and torch threads 1 vs 2 with and without a CPU-bound neighbour.

    python bench/bench_postprocess.py [--reps 15] [--scenes 4] [--threads 1] [--skip-threads | --threads-only]

Request mix (shipped checkpoint, `--threads` torch threads):
- scene: what the evaluator posts (evaluator.grasping.render_scene_cloud of `single` trials with
  seed 21: object points and the table around them, ~9k points), workspace crop above the table,
  top_k 50, collision check against the whole posted cloud;
- plain: a 2048-point box_scene, top_k 10, no collision check;
- large: one full 640×480 view of a scene (all finite pixels within 1 m of the object, resampled
  to 50,000 and to 200,000 points), top_k 100, collision check.
Previous: decode every cell, NMS to 4 × top_k when filtering collisions (the service's
COLLISION_CANDIDATES) else top_k, widths of those, collision test of all of them against the
cloud, the first top_k free. Current: the same decode, then the Detector's own selection
(Detector._select: the ranked candidates block by block through NMS (model.nms.GreedyNMS), the
collision test on the survivors it still needs, one k-d tree per request (model.gripper.CloudIndex),
until top_k pass). Figures are per
request: median and p95 in ms; `network` is the forward pass of the same request, the budget the
post-processing is held to.
Prints figures; never passes or fails on time.
"""

from __future__ import annotations

import argparse
import multiprocessing as mp
import os
import statistics
import sys
import time
from pathlib import Path

os.environ.setdefault("OMP_WAIT_POLICY", "PASSIVE")  # as the service runs torch
REPO = Path(__file__).resolve().parent.parent
sys.path.insert(0, str(REPO))
sys.path.insert(0, str(REPO / "tests"))

import numpy as np  # noqa: E402
import torch  # noqa: E402
from conftest import box_scene  # noqa: E402
from reference_postprocess import (  # noqa: E402
    reference_gripper_collides,
    reference_nms_indices,
    reference_required_opening,
)

from model.c2f import decode_volume  # noqa: E402
from model.data import resample_indices  # noqa: E402
from model.detector import WIDTH_MARGIN, Detector, rotation_to_z  # noqa: E402
from model.geometry import SAME_GRASP_ANGLE_DEG, SAME_GRASP_DISTANCE, Grasps  # noqa: E402

COLLISION_CANDIDATES = 4  # the previous service's over-fetch before its collision filter
WORKSPACE = (
    np.array([-0.25, -0.25, 0.002]),
    np.array([0.25, 0.25, 0.3]),
)  # evaluator: camera.WORKSPACE above the table


def scene_clouds(n: int, seed: int = 21) -> tuple[list[np.ndarray], list[np.ndarray]]:
    """(evaluator-shaped clouds, full views) of the first n `single` trials of `seed`."""
    from evaluator import object_sets
    from evaluator.grasping import render_scene_cloud
    from evaluator.world import camera, scene
    from model.seeding import derive_seed

    objects = object_sets.resolve()
    cache = object_sets.ModelCache({s.name: s for s in objects})
    posted, full = [], []
    for i in range(n):
        trial = derive_seed(seed, "single", i)
        sc = scene.make_single_object_scene(cache.get(objects[i % len(objects)].name), seed=trial)
        try:
            pose = sc.pose(sc.bodies[0])
            cam = camera.views_around(pose[:3], 1, seed=trial)[0]
            obj, _, table = render_scene_cloud(sc.client, cam, trial)
            posted.append(np.concatenate([obj, table]))
            pts = camera.depth_to_points(camera.render_depth(sc.client, cam), cam)
            full.append(pts[np.linalg.norm(pts - pose[:3], axis=1) < 1.0].astype(np.float32))
        finally:
            sc.close()
    return posted, full


class Request:
    """One request's network output, computed once; the stages after it are what is timed."""

    def __init__(self, det: Detector, cloud: np.ndarray, top_k: int, collision: bool, crop: bool):
        self.det, self.cloud, self.top_k, self.collision = det, cloud.astype(np.float64), top_k, collision
        inside = (
            np.all((cloud >= WORKSPACE[0]) & (cloud <= WORKSPACE[1]), axis=1) if crop else np.ones(len(cloud), bool)
        )
        pts = det._check(cloud[inside], 0)
        self.rot = rotation_to_z((0, 0, 1))
        pts = pts @ self.rot.T
        pts = pts[resample_indices(len(pts), det.model.config.num_points, np.random.default_rng(det.seed))]
        self.centre = pts.mean(0)
        self.prepared = pts - self.centre
        self.batch = torch.from_numpy(self.prepared[None].astype(np.float32))
        self.network()
        self.frame = (self.rot.T, self.rot.T @ self.centre)  # model frame -> input frame

    def network(self):
        with torch.inference_mode():
            self.volume = self.det.model(self.batch)
        return self.volume

    def decode(self):
        m = self.det.model.config.num_grasp_points
        with torch.inference_mode():
            pos, rot, score = decode_volume(
                self.volume, self.batch[:, :m], self.det.gripper, self.det.model.config.cos_roll
            )
        return pos[0].numpy(), rot[0].numpy(), score[0].numpy()

    def previous(self, decoded, stage):
        pos, rot, score = decoded
        cand = stage("candidates", lambda: Grasps(pos, rot, self.det.gripper.max_opening, score))
        keep_n = self.top_k * COLLISION_CANDIDATES if self.collision else self.top_k
        kept = stage(
            "nms", lambda: cand[reference_nms_indices(cand.position, cand.rotation, cand.score, max_keep=keep_n)]
        )
        kept.width = stage(
            "widths", lambda: reference_required_opening(self.prepared, kept, self.det.gripper, WIDTH_MARGIN)
        )
        out = kept.transformed(*self.frame)
        if self.collision:
            hit = stage("collision", lambda: reference_gripper_collides(self.cloud, out, self.det.gripper))
            out = out[np.flatnonzero(~hit)]
        return out[: self.top_k]

    def current(self, decoded, stage):
        pos, rot, score = decoded
        cand = Grasps(pos, rot, self.det.gripper.max_opening, score)
        cloud = self.cloud if self.collision else None
        kept, *_ = stage(
            "select (nms+widths+collision)",
            lambda: self.det._select(
                cand,
                self.prepared,
                self.frame,
                cloud,
                None,
                self.top_k,
                None,
                None,
                SAME_GRASP_DISTANCE,
                SAME_GRASP_ANGLE_DEG,
            ),
        )
        return kept


def run_mix(det: Detector, name: str, requests: list[Request], reps: int) -> None:
    times: dict[tuple[str, str], list[float]] = {}
    returned = {"previous": [], "current": []}

    def timer(impl):
        def stage(label, fn):
            t0 = time.perf_counter()
            out = fn()
            times.setdefault((impl, label), []).append(time.perf_counter() - t0)
            return out

        return stage

    for rep in range(reps + 1):  # the first round warms up and is dropped
        if rep == 1:
            times.clear()
            returned = {"previous": [], "current": []}
        for req in requests:
            t0 = time.perf_counter()
            req.network()
            times.setdefault(("network", "forward"), []).append(time.perf_counter() - t0)
            for impl in ("previous", "current")[:: 1 if rep % 2 else -1]:  # either goes first in turn
                stage = timer(impl)
                t0 = time.perf_counter()
                decoded = stage("decode", req.decode)
                out = getattr(req, impl)(decoded, stage)
                times.setdefault((impl, "total after network"), []).append(time.perf_counter() - t0)
                returned[impl].append(len(out))
    n_points = statistics.median(len(r.cloud) for r in requests)
    print(
        f"\n{name}: {len(requests)} clouds (median {n_points:,.0f} points), top_k {requests[0].top_k}, "
        f"collision check {requests[0].collision}, {reps} rounds"
    )
    print(f"  {'stage':<40} {'p50 ms':>8} {'p95 ms':>8}")
    for (impl, label), t in times.items():
        print(f"  {impl + ': ' + label:<40} {np.percentile(t, 50) * 1e3:8.2f} {np.percentile(t, 95) * 1e3:8.2f}")
    prev, cur, net = (
        np.median(times[(i, s)])
        for i, s in (("previous", "total after network"), ("current", "total after network"), ("network", "forward"))
    )
    print(
        f"  speed-up of the post-processing, previous / current p50: {prev / cur:.1f}x; "
        f"current post-processing / network: {cur / net:.2f}"
    )
    print(
        f"  grasps returned, mean: previous {np.mean(returned['previous']):.1f}, "
        f"current {np.mean(returned['current']):.1f}"
    )


def busy(seconds: float) -> None:
    stop = time.perf_counter() + seconds
    x = 0
    while time.perf_counter() < stop:
        x += 1


def thread_check(reps: int) -> None:
    """Detector.detect on the plain request at torch threads 1 and 2, alone and beside a neighbour."""
    cloud = box_scene(2048, seed=0)
    print("\nDetector.detect, 2048-point cloud, top_k 10: torch threads with and without a CPU-bound neighbour process")
    print(f"  {'threads':>7} {'neighbour':>9} {'p50 ms':>8} {'p95 ms':>8}")
    for neighbour in (False, True):
        proc = None
        if neighbour:  # one busy process: what a second job on a 2-core box does
            proc = mp.get_context("spawn").Process(target=busy, args=(600.0,), daemon=True)
            proc.start()
            time.sleep(0.5)
        try:
            for threads in (1, 2):
                torch.set_num_threads(threads)
                det = Detector.load(None)
                det.detect(cloud, top_k=10)
                t = []
                for _ in range(reps):
                    t0 = time.perf_counter()
                    det.detect(cloud, top_k=10)
                    t.append(time.perf_counter() - t0)
                print(
                    f"  {threads:>7} {'yes' if neighbour else 'no':>9} "
                    f"{np.percentile(t, 50) * 1e3:8.1f} {np.percentile(t, 95) * 1e3:8.1f}"
                )
        finally:
            if proc is not None:
                proc.terminate()
                proc.join()


def main() -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--reps", type=int, default=15, help="rounds over each mix")
    p.add_argument("--scenes", type=int, default=4, help="evaluator scenes rendered (clouds of the scene mix)")
    p.add_argument("--threads", type=int, default=1, help="torch threads for the request mix")
    p.add_argument("--skip-threads", action="store_true", help="leave out the threads check")
    p.add_argument("--threads-only", action="store_true", help="run the threads check alone")
    args = p.parse_args()
    if args.threads_only:
        thread_check(args.reps)
        return 0
    torch.set_num_threads(args.threads)
    det = Detector.load(None)
    print(
        f"checkpoint {det.name} ({det.checkpoint_hash[:12]}), torch {torch.__version__}, {args.threads} torch threads"
    )
    posted, full = scene_clouds(args.scenes)
    run_mix(det, "scene", [Request(det, c, 50, True, True) for c in posted], args.reps)
    run_mix(
        det, "plain", [Request(det, box_scene(2048, seed=s), 10, False, False) for s in range(args.scenes)], args.reps
    )
    for n in (50_000, 200_000):
        large = [f[resample_indices(len(f), n, np.random.default_rng(0))] for f in full[:2]]
        run_mix(det, f"large {n:,}", [Request(det, c, 100, True, True) for c in large], max(3, args.reps // 3))
    if not args.skip_threads:
        thread_check(args.reps)
    return 0


if __name__ == "__main__":
    sys.exit(main())
