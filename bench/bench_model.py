"""Benchmark of the GDN model on this CPU: prints figures, never passes or fails.

    python bench/bench_model.py [--threads 2] [--repeats 5] [--checkpoint DIR]

- matmul peak: fp32 and bf16 2048 x 2048 products, GFLOP/s, measured in the same run;
- network forward latency at batch 1 and 8 for 2048 / 1024 / 512 / 256 input points, fp32 and
  bf16 autocast, and the achieved GFLOP/s (2 x model.network.count_macs: the linear layers; the
  k-d tree neighbour search does no multiply-adds) next to the peak. Below 2048 points the
  network is the same configuration with every level scaled by N / 2048 (a model built for
  N-point inputs); the Detector instead resamples any cloud to its model's input size, and its
  end-to-end figures follow;
- where a batch-1 forward of 2048 points spends its time: torch's ops by self time (torch.profiler,
  whose overhead inflates every op alike, so read the shares) and the rest of the profiled wall
  time, which is the k-d tree searches (numpy) and Python;
- neighbour search: scipy's k-d tree (what CPU runs) against the dense distance top-k (what a GPU
  runs), per level, and their ratio in the same run;
- Detector: preprocess / network / decode + NMS per call at each cloud size, and decode + NMS as
  a share of the forward;
- training throughput (samples/s, batch 8, fp32 and bf16) for the `default` and `paper` configs.
"""

from __future__ import annotations

import argparse
import statistics
import sys
import tempfile
import time
from dataclasses import replace
from pathlib import Path

import numpy as np
import torch

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from model.data import GraspDataset, training_batch  # noqa: E402
from model.detector import Detector  # noqa: E402
from model.gripper import DEFAULT_GRIPPER  # noqa: E402
from model.losses import gdn_loss  # noqa: E402
from model.network import GDN, count_macs, knn_dense, knn_kdtree, named_config  # noqa: E402
from model.synthetic import write_box_dataset  # noqa: E402


def timed(fn, repeats: int) -> float:
    fn()  # warm-up
    times = []
    for _ in range(repeats):
        t = time.perf_counter()
        fn()
        times.append(time.perf_counter() - t)
    return statistics.median(times)


def matmul_peak(dtype, repeats: int) -> float:
    a, b = torch.randn(2048, 2048, dtype=dtype), torch.randn(2048, 2048, dtype=dtype)
    return 2 * 2048**3 / timed(lambda: a @ b, repeats) / 1e9


def forward_shares(model: GDN, x: torch.Tensor, repeats: int, top: int = 8) -> None:
    """Print where a forward pass's time goes: the neighbour searches (model.network.knn, timed by a
    wrapper for the duration) against the whole pass, both without the profiler; then torch's ops
    by self time, as shares of the time in them (torch.profiler inflates each op's dispatch alike)."""
    from torch.profiler import ProfilerActivity, profile

    from model import network

    plain_knn, searches = network.knn, []

    def timed_knn(*args, **kwargs):
        t = time.perf_counter()
        out = plain_knn(*args, **kwargs)
        searches.append(time.perf_counter() - t)
        return out

    with torch.inference_mode():
        wall = timed(lambda: model(x), repeats)
        network.knn, per_pass = timed_knn, []
        try:
            for _ in range(repeats):
                searches.clear()
                model(x)
                per_pass.append(sum(searches))
        finally:
            network.knn = plain_knn
        knn_s = statistics.median(per_pass)
        with profile(activities=[ProfilerActivity.CPU]) as prof:
            for _ in range(repeats):
                model(x)
    ops = sorted(prof.key_averages(), key=lambda e: -e.self_cpu_time_total)
    in_ops = sum(e.self_cpu_time_total for e in ops)
    print(f"\nforward at batch 1, {x.shape[1]} points: {wall * 1e3:.1f} ms a pass (median of {repeats})")
    print(f"  neighbour searches (k-d tree, {len(searches)} a pass): {knn_s * 1e3:.1f} ms, {100 * knn_s / wall:.0f}%")
    print("  torch's ops, shares of their self time (torch.profiler):")
    for e in ops[:top]:
        print(f"    {e.key:<28} {100 * e.self_cpu_time_total / in_ops:5.1f}%  ({e.count // repeats} calls a pass)")


def scaled(config, n: int):
    f = n / config.num_points
    return replace(config, num_points=n, subsample=tuple(max(16, int(s * f)) for s in config.subsample))


def main() -> int:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--threads", type=int, default=2)
    p.add_argument("--repeats", type=int, default=5)
    p.add_argument("--config", default="default")
    p.add_argument("--checkpoint", default=None, help="Detector checkpoint (default: a fresh `--config` model)")
    p.add_argument("--train-steps", type=int, default=4)
    args = p.parse_args()
    torch.set_num_threads(args.threads)
    torch.manual_seed(0)
    print(f"torch {torch.__version__}, {args.threads} threads")

    peak = {"fp32": matmul_peak(torch.float32, args.repeats), "bf16": matmul_peak(torch.bfloat16, args.repeats)}
    print(f"matmul peak (2048^3): fp32 {peak['fp32']:.1f} GFLOP/s, bf16 {peak['bf16']:.1f} GFLOP/s")

    base = named_config(args.config)
    print(f"\nforward latency, config {base.name!r} (median of {args.repeats})")
    print(f"{'points':>6} {'batch':>5} {'dtype':>5} {'ms':>9} {'GFLOP/s':>8} {'% peak':>7}")
    for n in (2048, 1024, 512, 256):
        cfg = base if n == base.num_points else scaled(base, n)
        model = GDN(cfg).eval()
        flops = 2 * count_macs(cfg)
        for batch in (1, 8):
            x = torch.randn(batch, n, 3) * 0.05
            for dtype in ("fp32", "bf16"):

                def fwd():
                    with torch.inference_mode(), torch.autocast("cpu", dtype=torch.bfloat16, enabled=dtype == "bf16"):
                        model(x)

                t = timed(fwd, args.repeats)
                rate = batch * flops / t / 1e9
                print(f"{n:>6} {batch:>5} {dtype:>5} {t * 1e3:>9.1f} {rate:>8.1f} {100 * rate / peak[dtype]:>6.1f}%")

    forward_shares(GDN(base).eval(), torch.randn(1, base.num_points, 3) * 0.05, max(args.repeats, 10))

    print(f"\nneighbour search, the largest graph of each level (median of {args.repeats})")
    print(f"{'query':>6} {'source':>6} {'k':>3} {'batch':>5} {'k-d tree ms':>11} {'dense ms':>9} {'dense/tree':>10}")
    runs = (base.num_points, *base.subsample[:-1])  # where each block runs; its first layer looks one level up
    for b, k in enumerate(base.ks):
        q, s = runs[b], runs[max(b - 1, 0)]
        for batch in (1, 8):
            src = torch.randn(batch, s, 3) * 0.05
            t_tree = timed(lambda: knn_kdtree(src[:, :q], src, k), args.repeats)
            t_dense = timed(lambda: knn_dense(src[:, :q], src, k), args.repeats)
            print(
                f"{q:>6} {s:>6} {k:>3} {batch:>5} {t_tree * 1e3:>11.2f} {t_dense * 1e3:>9.2f} {t_dense / t_tree:>9.1f}x"
            )

    det = Detector.load(args.checkpoint) if args.checkpoint else Detector(GDN(base), DEFAULT_GRIPPER)
    rng = np.random.default_rng(0)
    print(f"\nDetector end to end, top 10 (model input {det.model.config.num_points} points; median of {args.repeats})")
    print(f"{'points':>6} {'batch':>5} {'prep ms':>8} {'net ms':>8} {'dec+nms ms':>10} {'dec+nms/net':>11}")
    for n in (2048, 1024, 512, 256):
        for batch in (1, 8):
            clouds = [(rng.normal(size=(n, 3)) * 0.04).astype(np.float32) for _ in range(batch)]
            runs = [det.detect_batch(clouds, top_k=10)[0].timings for _ in range(args.repeats + 1)][1:]
            med = {k: statistics.median(r[k] for r in runs) for k in runs[0]}
            print(
                f"{n:>6} {batch:>5} {med['preprocess_s'] * 1e3:>8.1f} {med['network_s'] * 1e3:>8.1f} "
                f"{med['decode_nms_s'] * 1e3:>10.1f} {100 * med['decode_nms_s'] / med['network_s']:>10.1f}%"
            )

    print(f"\ntraining throughput, batch 8 ({args.train_steps} steps after one warm-up; synthetic boxes)")
    with tempfile.TemporaryDirectory() as tmp:
        ds = GraspDataset(write_box_dataset(tmp, n_objects=10, seed=0), "train")
        for name in ("default", "paper"):
            cfg = named_config(name)
            pts, tgt, pos = (torch.from_numpy(a) for a in training_batch(ds, range(8), 0, 0, cfg, 5))
            for dtype in ("fp32", "bf16"):
                model = GDN(cfg)
                opt = torch.optim.AdamW(model.parameters(), lr=1e-4)

                def step():
                    with torch.autocast("cpu", dtype=torch.bfloat16, enabled=dtype == "bf16"):
                        vol = model(pts)
                    loss = gdn_loss(vol, tgt, pos, cfg.out_grid, cfg.cos_roll)["total"]
                    opt.zero_grad()
                    loss.backward()
                    opt.step()

                step()
                t = time.perf_counter()
                for _ in range(args.train_steps):
                    step()
                dt = (time.perf_counter() - t) / args.train_steps
                t_data = timed(lambda: training_batch(ds, range(8), 0, 1, cfg, 5), 2)
                print(
                    f"{name:>8} {dtype}: {8 / dt:6.1f} samples/s "
                    f"(network step {dt * 1e3:.0f} ms; data {t_data * 1e3:.0f} ms per batch)"
                )
    return 0


if __name__ == "__main__":
    sys.exit(main())
