"""Evaluator throughput on the backends: single-object trials per minute with the local backend
(1 and 2 worker processes) and with --backend ray (1 and 2 actors) on a real Ray cluster of two
nodes (a head and a worker node, 1 CPU each: tests/ray_cluster.py), in the same run.

    python bench/bench_cluster.py [--trials 8] [--max-objects 4] [--rounds 2]   (needs root and the cluster extra)

It starts the cluster, and a grasp service (shipped checkpoint, 1 torch thread) in the cluster's
network namespace so that every backend calls the same one; a first short run prepares the objects
and warms the service. Each setting then runs the same seeded trials into a fresh folder; the figure
is trials / wall time of the whole command (worker or actor start-up and, for Ray, connecting to
the cluster included), with the ratio to one local worker and the trials' own median time beside it;
the settings take turns, `--rounds` times, and each shows its median round.
It also says whether every setting recorded the same trials (outcomes, less timings). On a machine
with fewer cores than workers the settings share the CPUs: compare the ratios of one run. Prints
figures; never fails on time.
"""

from __future__ import annotations

import argparse
import json
import os
import sys
import tempfile
import time
from pathlib import Path

REPO = Path(__file__).resolve().parent.parent
sys.path.insert(0, str(REPO / "tests"))
sys.path.insert(0, str(REPO))

from bench_evaluator import figures  # noqa: E402
from ray_cluster import RayCluster, why_not  # noqa: E402

SETTINGS = [("local", 1), ("local", 2), ("ray", 1), ("ray", 2)]


def comparable(out: Path) -> list[dict]:
    rows = [r for r in map(json.loads, (out / "trials.jsonl").read_text().splitlines()) if r["task"] == "single"]
    return sorted(({k: v for k, v in r.items() if k != "timings"} for r in rows), key=lambda r: r["key"])


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--trials", type=int, default=8)
    ap.add_argument("--max-objects", type=int, default=4)
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument(
        "--rounds", type=int, default=2, help="runs of every setting, interleaved (a loaded machine drifts)"
    )
    args = ap.parse_args()
    reason = why_not()
    if reason:  # `make bench` goes on with the others
        print(f"bench_cluster: not run: {reason}")
        return
    with tempfile.TemporaryDirectory(prefix="bench-cluster-") as tmp:
        tmp = Path(tmp)
        with RayCluster(tmp / "logs", node_cpus=[1, 1]) as cluster:
            service, url = cluster.start_service(tmp / "service.log")
            try:
                common = ["single", "--url", url, "--seed", str(args.seed)]
                common += ["--max-objects", str(args.max_objects), "--no-progress"]
                warm = [sys.executable, "-m", "evaluator", *common, "--trials", "2", "--wait-ready", "300"]
                res = cluster.run([*warm, "--out", tmp / "warm"], timeout=1800)
                if res.returncode != 0:
                    raise SystemExit(f"the warm-up run failed:\n{res.stderr[-3000:]}")
                runs = []
                for (backend, workers), round_ in [(s, r) for r in range(args.rounds) for s in SETTINGS]:
                    out = tmp / f"{backend}-{workers}-{round_}"
                    cmd = [sys.executable, "-m", "evaluator", *common, "--trials", str(args.trials), "--out", out]
                    cmd += ["--workers", str(workers), "--backend", backend]
                    cmd += ["--address", cluster.address] if backend == "ray" else []
                    t0 = time.perf_counter()
                    res = cluster.run(cmd, timeout=3600)
                    wall = time.perf_counter() - t0
                    if res.returncode != 0:
                        raise SystemExit(f"{backend} x{workers} failed:\n{res.stderr[-3000:]}")
                    runs.append({"backend": backend, **figures(out, workers, wall), "records": comparable(out)})
            finally:
                service.terminate()
                service.wait(30)
    rows = []  # per setting: the run of median throughput over the rounds
    for backend, workers in SETTINGS:
        mine = sorted(
            (r for r in runs if (r["backend"], r["workers"]) == (backend, workers)), key=lambda r: r["per_min"]
        )
        rows.append({**mine[len(mine) // 2], "all": [r["per_min"] for r in mine]})
    base = rows[0]["per_min"]
    print(
        f"single-object trials, {args.trials} per run over {args.max_objects} objects, seed {args.seed}, "
        f"{args.rounds} rounds of every setting interleaved (the median round shown, all rounds last); "
        f"{os.cpu_count()} CPUs on this machine; Ray: 2 nodes of 1 CPU each on it"
    )
    print(
        f"{'backend':>7} {'workers':>7} {'trials':>6} {'wall s':>7} {'trials/min':>10} {'x local 1':>9} "
        f"{'median trial s':>14} {'errors':>6}  rounds' trials/min"
    )
    for r in rows:
        print(
            f"{r['backend']:>7} {r['workers']:>7} {r['trials']:>6} {r['wall_s']:>7.1f} {r['per_min']:>10.1f} "
            f"{r['per_min'] / base:>9.2f} {r['median_trial_s']:>14.2f} {r['errors']:>6}  "
            + " ".join(f"{x:.1f}" for x in r["all"])
        )
    same = all(r["records"] == runs[0]["records"] for r in runs)
    print(f"same records in every setting (less timings): {'yes' if same else 'NO'}")


if __name__ == "__main__":
    main()
