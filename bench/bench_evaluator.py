"""Evaluator throughput: single-object trials per minute with 1 and 2 workers, and what a
3,000-attempt run (the paper's count) would take on this machine.

    python bench/bench_evaluator.py [--trials 12] [--url URL]

Without --url it starts `python -m service` with the shipped checkpoint on a free port (1 torch
thread) and stops it at the end. Each worker count runs the same seeded trials into a fresh
folder; the figure is trials / wall time of the whole run, worker start-up included, and the
trials' own time (render + detect + execute) is printed next to it. It also times the report
picture every attempt takes (a 640x480 render with the hand at the grasp) and the JPEG it writes
for a kept one, against the median trial. Prints figures; never fails on time.
"""

from __future__ import annotations

import argparse
import json
import os
import socket
import subprocess
import sys
import tempfile
import time
from pathlib import Path

REPO = Path(__file__).resolve().parent.parent
sys.path.insert(0, str(REPO))

from evaluator.client import GraspClient, ServiceError  # noqa: E402


def free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def start_service(log: Path) -> tuple[subprocess.Popen, str]:
    port = free_port()
    env = {
        **os.environ,
        "GDN_HOST": "127.0.0.1",
        "GDN_PORT": str(port),
        "GDN_TORCH_THREADS": "1",
        "GDN_LOG_LEVEL": "warning",
    }
    proc = subprocess.Popen(
        [sys.executable, "-m", "service"], cwd=REPO, env=env, stdout=open(log, "wb"), stderr=subprocess.STDOUT
    )
    url = f"http://127.0.0.1:{port}"
    with GraspClient(url) as client:
        try:
            client.wait_ready(timeout=180)
        except ServiceError:
            proc.kill()
            raise SystemExit(f"the service did not become ready; its log:\n{log.read_text()[-2000:]}") from None
    return proc, url


def run(url: str, out: Path, trials: int, workers: int, seed: int) -> dict:
    cmd = [
        sys.executable,
        "-m",
        "evaluator",
        "single",
        "--url",
        url,
        "--out",
        str(out),
        "--trials",
        str(trials),
        "--workers",
        str(workers),
        "--seed",
        str(seed),
        "--no-progress",
    ]
    t0 = time.perf_counter()
    subprocess.run(cmd, cwd=REPO, check=True, stdout=subprocess.DEVNULL)
    return figures(out, workers, time.perf_counter() - t0)


def figures(out: Path, workers: int, wall: float) -> dict:
    """A run's throughput from its folder and wall time (bench_cluster.py's too)."""
    records = [r for r in map(json.loads, (out / "trials.jsonl").read_text().splitlines()) if r["task"] == "single"]
    trial_s = sorted(r["timings"]["trial_s"] for r in records)
    return {
        "workers": workers,
        "trials": len(records),
        "wall_s": wall,
        "per_min": 60 * len(records) / wall,
        "median_trial_s": trial_s[len(trial_s) // 2],
        "errors": sum(r["outcome"] == "error" for r in records),
    }


def picture_cost(n: int = 10) -> tuple[float, float]:
    """(render, save) seconds of one report picture, on a validation object."""
    from evaluator import object_sets
    from evaluator.grasping import save_picture, snapshot
    from evaluator.world import objects, scene

    model = objects.load_object(object_sets.resolve(max_objects=1)[0])
    sc = scene.make_single_object_scene(model, seed=0)
    try:
        pose = sc.pose(sc.bodies[0])
        grasp = {"position": pose[:3] + [0, 0, 0.05], "quaternion": [1, 0, 0, 0]}  # the hand above it, pointing down
        t0 = time.perf_counter()
        rgb = [snapshot(sc, grasp) for _ in range(n)][-1]
        t1 = time.perf_counter()
        with tempfile.TemporaryDirectory() as tmp:
            for i in range(n):
                save_picture(Path(tmp) / f"{i}.jpg", rgb, f"bench picture {i}: failure: slipped")
        t2 = time.perf_counter()
    finally:
        sc.close()
    return (t1 - t0) / n, (t2 - t1) / n


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--trials", type=int, default=12)
    ap.add_argument("--url", default=None, help="a running service (default: start one)")
    ap.add_argument("--seed", type=int, default=0)
    args = ap.parse_args()
    with tempfile.TemporaryDirectory(prefix="bench-eval-") as tmp:
        tmp = Path(tmp)
        proc, url = (None, args.url) if args.url else start_service(tmp / "service.log")
        try:
            rows = [run(url, tmp / f"w{w}", args.trials, w, args.seed) for w in (1, 2)]
        finally:
            if proc is not None:
                proc.terminate()
                proc.wait(30)
    print(
        f"single-object trials against {url if args.url else 'a local service (shipped checkpoint, 1 torch thread)'}, "
        f"{os.cpu_count()} CPUs"
    )
    print(
        f"{'workers':>7} {'trials':>6} {'wall s':>7} {'trials/min':>10} {'median trial s':>14} {'errors':>6} "
        f"{'3000 trials':>12}"
    )
    for r in rows:
        hours = 3000 / r["per_min"] / 60
        print(
            f"{r['workers']:>7} {r['trials']:>6} {r['wall_s']:>7.1f} {r['per_min']:>10.1f} "
            f"{r['median_trial_s']:>14.2f} {r['errors']:>6} {hours:>10.2f} h"
        )
    render_s, save_s = picture_cost()
    trial_s = rows[0]["median_trial_s"]
    print(
        f"report picture: render {1000 * render_s:.0f} ms every attempt "
        f"({render_s / trial_s:.1%} of the median trial), "
        f"JPEG {1000 * save_s:.0f} ms for a kept one ({save_s / trial_s:.1%})"
    )


if __name__ == "__main__":
    main()
