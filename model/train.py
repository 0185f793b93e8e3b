"""Train GDN on a dataset folder: `python -m model.train --data DIR --out DIR` (or `gdn-train`).

OUT/last/   checkpoint + optimizer state, written after every epoch; a rerun resumes from it
OUT/best/   the checkpoint with the best validation AP_H so far
OUT/metrics.jsonl   one JSON line per epoch (losses, validation AP_H / AP_E, throughput)

Distributed: under `torchrun --nproc_per_node N` (gloo on CPU) each process trains on every N-th
batch of the epoch's order with DistributedDataParallel; process 0 validates and writes.
"""

from __future__ import annotations

import argparse
import json
import math
import os
import shlex
import sys
import time
from contextlib import nullcontext
from pathlib import Path

import torch
import torch.distributed as dist
from tqdm import tqdm

from .checkpoint import load_checkpoint, load_train_state, save_checkpoint, save_train_state
from .data import GraspDataset, training_batch
from .evaluate import validation_ap
from .gripper import DEFAULT_GRIPPER
from .losses import LossWeights, gdn_loss
from .network import CONFIGS, GDN, named_config

JUSTIFICATION = {
    "default": (
        "Config `default` (CPU-sized): Appendix D's levels (2048 -> 1024 -> 256 -> 64 points), k (20, 10, 10) "
        "and grid (24 x 25) unchanged; the second block at half (64-64-128) and the third at a quarter "
        "(128-128-256) of the paper's widths, and a 256-256 head: 0.19 instead of 0.87 GMAC per cloud "
        "(model.network.count_macs) and 1.6 M instead of 4.4 M parameters, because this model gets a few hours "
        "of CPU (the card's `init` chain says how many) and more epochs buy more than width there; the `paper` "
        "config is trainable with `--config paper`."
    ),
}


class _Formatter(argparse.RawDescriptionHelpFormatter, argparse.ArgumentDefaultsHelpFormatter):
    """The module docstring as written, and every flag's default in --help."""


def parse_args(argv=None):
    p = argparse.ArgumentParser(prog="gdn-train", description=__doc__, formatter_class=_Formatter)
    p.add_argument("--data", required=True, help="dataset folder (docs/contracts.md)")
    p.add_argument("--out", required=True, help="output folder; an existing OUT/last is resumed")
    p.add_argument("--config", default="default", choices=sorted(CONFIGS), help="network configuration")
    p.add_argument("--extractor", choices=["edgeconv", "pointnet"], help="backbone ablation")
    p.add_argument("--no-c2f", action="store_true", help="ablation: one regressed pose per grasp point (S4G-like)")
    p.add_argument("--no-cos-roll", action="store_true", help="ablation: regress the roll directly")
    p.add_argument("--epochs", type=int, default=100, help="epochs in all (a resumed run goes on to this many)")
    p.add_argument("--samples-per-epoch", type=int, default=0, help="0: the number of training objects")
    p.add_argument("--batch-size", type=int, default=8, help="per process")
    p.add_argument("--lr", type=float, default=1e-3, help="base learning rate (AdamW)")
    p.add_argument("--weight-decay", type=float, default=1e-4, help="AdamW weight decay")
    p.add_argument("--views", type=int, default=5, help="views fused per training cloud")
    p.add_argument(
        "--min-views",
        type=int,
        default=None,
        help="fuse a uniform draw of MIN..--views views per training cloud instead (None: always --views)",
    )
    p.add_argument(
        "--no-scenes", action="store_true", help="train on the dataset's objects only, not its clutter scenes"
    )
    p.add_argument("--val-data", default=None, help="validation objects from this dataset folder (None: --data)")
    p.add_argument("--val-views", type=int, default=5, help="views fused per validation cloud")
    p.add_argument("--val-max", type=int, default=0, help="validate on at most this many objects (0: all)")
    p.add_argument(
        "--max-minutes",
        type=float,
        default=0.0,
        help="wall-clock budget over all sessions; the LR schedule follows it (0: none)",
    )
    p.add_argument(
        "--session-minutes", type=float, default=0.0, help="stop this run after so long (resumable; 0: no limit)"
    )
    p.add_argument("--w-rotation", type=float, default=1.0, help="weight of the rotation loss")
    p.add_argument("--w-translation", type=float, default=1.0, help="weight of the translation loss")
    p.add_argument("--seed", type=int, default=0, help="seed of every random choice")
    p.add_argument(
        "--threads",
        type=int,
        default=1,
        help=(
            "torch CPU threads per process (1 by default: on the shared 2-core machine 2 threads ran 4x slower, "
            "OpenMP waits on descheduled threads)"
        ),
    )
    p.add_argument("--bf16", action="store_true", help="bf16 autocast on CPU for the forward pass")
    p.add_argument("--fresh", action="store_true", help="ignore OUT/last and start over")
    p.add_argument(
        "--init",
        default=None,
        metavar="CHECKPOINT",
        help="start from these weights (same network config; new optimizer and LR schedule); ignored when resuming",
    )
    p.add_argument("--name", default="", help="model name in the card (empty: the config name)")
    p.add_argument("--preliminary", action="store_true", help="mark the card as preliminary")
    p.add_argument("--no-progress", action="store_true", help="no progress bar")
    args = p.parse_args(argv)
    # Bad paths and values exit 2 with one line naming the flag, before torch does any work.
    for flag, folder in (("--data", args.data), ("--val-data", args.val_data), ("--init", args.init)):
        if folder is not None and not Path(folder).is_dir():
            p.error(f"argument {flag}: no such folder: {folder}")
    for flag, folder in (("--data", args.data), ("--val-data", args.val_data)):
        if folder is not None and not (Path(folder) / "manifest.json").is_file():
            p.error(f"argument {flag}: not a dataset folder (no manifest.json): {folder}")
    if Path(args.out).exists() and not Path(args.out).is_dir():
        p.error(f"argument --out: not a folder: {args.out}")
    if args.min_views is not None and not 1 <= args.min_views <= args.views:
        p.error(f"argument --min-views: must be between 1 and --views ({args.views}), not {args.min_views}")
    positive = {
        "--epochs": args.epochs,
        "--batch-size": args.batch_size,
        "--views": args.views,
        "--val-views": args.val_views,
        "--threads": args.threads,
    }
    non_negative = {
        "--lr": args.lr,
        "--samples-per-epoch": args.samples_per_epoch,
        "--val-max": args.val_max,
        "--max-minutes": args.max_minutes,
        "--session-minutes": args.session_minutes,
        "--weight-decay": args.weight_decay,
        "--w-rotation": args.w_rotation,
        "--w-translation": args.w_translation,
    }
    for flag, value in positive.items():
        if not value > 0:
            p.error(f"argument {flag}: must be positive, not {value}")
    for flag, value in non_negative.items():
        if not value >= 0:
            p.error(f"argument {flag}: must not be negative, not {value}")
    return args


def lr_at(progress: float, base: float) -> float:
    """Linear warm-up over the first 3 %, then cosine to 5 % of the base rate."""
    if progress < 0.03:
        return base * (0.1 + 0.9 * progress / 0.03)
    return base * (0.05 + 0.95 * 0.5 * (1 + math.cos(math.pi * min(1.0, (progress - 0.03) / 0.97))))


def main(argv=None) -> int:
    args = parse_args(argv)
    world = int(os.environ.get("WORLD_SIZE", "1"))
    distributed = world > 1
    if distributed:
        dist.init_process_group("gloo")
    rank = dist.get_rank() if distributed else 0
    torch.set_num_threads(args.threads)
    torch.manual_seed(args.seed)

    overrides = {}
    if args.extractor:
        overrides["extractor"] = args.extractor
    if args.no_c2f:
        overrides["c2f"] = False
    if args.no_cos_roll:
        overrides["cos_roll"] = False
    config = named_config(args.config, **overrides)
    train_set = GraspDataset(args.data, "train", records="objects" if args.no_scenes else "all")
    val_set = GraspDataset(args.val_data or args.data, "val") if rank == 0 else None
    weights = LossWeights(rotation=args.w_rotation, translation=args.w_translation)
    gripper = DEFAULT_GRIPPER

    out = Path(args.out)
    last, best_dir = out / "last", out / "best"
    model = GDN(config)
    optimizer = torch.optim.AdamW(model.parameters(), lr=args.lr, weight_decay=args.weight_decay)
    counters = {"epoch": 0, "step": 0, "samples": 0, "wall_time_s": 0.0, "best_ap_h": -1.0}
    if not args.fresh and (last / "train_state.json").is_file():
        loaded, _, _, _ = load_checkpoint(last)
        if loaded.config != config:
            raise ValueError(f"{last} was trained with a different network config; use --fresh or another --out")
        model.load_state_dict(loaded.state_dict())
        counters = load_train_state(last, optimizer)
        if rank == 0:
            print(f"resuming from {last} at epoch {counters['epoch']}, step {counters['step']}", file=sys.stderr)
    elif args.init:
        loaded, _, init_card, init_sha = load_checkpoint(args.init)
        if loaded.config != config:
            raise ValueError(
                f"--init {args.init}: its network config differs from --config {args.config} with these switches"
            )
        model.load_state_dict(loaded.state_dict())
        counters["init"] = {
            "checkpoint": str(args.init),
            "weights_sha256": init_sha,
            "name": init_card.get("name"),
            "steps": init_card.get("steps"),
            "wall_time_s": init_card.get("wall_time_s"),
            "command": init_card.get("command"),
            "init": init_card.get("init"),
        }  # the whole lineage of fine-tunes
    model.train()
    net = torch.nn.parallel.DistributedDataParallel(model) if distributed else model

    per_epoch = args.samples_per_epoch or len(train_set)
    steps_per_epoch = max(1, per_epoch // (args.batch_size * world))
    total_steps = steps_per_epoch * args.epochs
    command = shlex.join(["python", "-m", "model.train", *(sys.argv[1:] if argv is None else argv)])
    if world > 1:
        per_node = int(os.environ.get("LOCAL_WORLD_SIZE", world))  # torchrun's processes on this node
        nodes = f"--nnodes {world // per_node} " if per_node < world else ""
        command = f"torchrun {nodes}--nproc_per_node {per_node} -m model.train " + shlex.join(
            sys.argv[1:] if argv is None else argv
        )
    autocast = (lambda: torch.autocast("cpu", dtype=torch.bfloat16)) if args.bf16 else nullcontext
    # Each invocation is a session; the card lists them all (a run may be resumed on a grown dataset).
    counters.setdefault("sessions", []).append(
        {"command": command, "dataset": train_set.summary(), "start_step": counters["step"]}
    )
    budget_s = args.max_minutes * 60.0
    session_start, wall_before = time.time(), counters["wall_time_s"]
    if rank == 0:
        out.mkdir(parents=True, exist_ok=True)

    def card(val: dict, best: dict) -> dict:
        return {
            "name": args.name or f"gdn-{config.name}",
            "preliminary": bool(args.preliminary or not train_set.summary()["complete"]),
            "preliminary_note": (
                "trained briefly (or on an incomplete dataset) so that the service can integrate; "
                "not the shipped model."
            ),
            "command": command,
            "dataset": {
                **train_set.summary(),
                "train_objects": len(train_set) - train_set.n_scenes,
                "train_scenes": train_set.n_scenes,
                "val_objects": len(val_set),
            },
            "network": config.to_dict(),
            "config_justification": JUSTIFICATION.get(config.name, ""),
            "loss_weights": weights.to_dict(),
            "train_args": vars(args),
            "gripper": gripper.to_dict(),
            "input": "gravity-aligned (z up), centred on the mean of the resampled cloud; the Detector does both",
            "steps": counters["step"],
            "epochs": counters["epoch"],
            "samples_seen": counters["samples"],
            "wall_time_s": counters["wall_time_s"],
            "threads": args.threads,
            "world_size": world,
            "bf16": args.bf16,
            "val": val,
            "best_val": best,
            "sessions": counters["sessions"],
            "init": counters.get("init"),
        }

    stop = False
    while counters["epoch"] < args.epochs and not stop:
        epoch = counters["epoch"]
        sums = {"total": 0.0, "focal": 0.0, "rotation": 0.0, "translation": 0.0, "positives": 0.0}
        t_epoch = time.time()
        bar = tqdm(
            range(steps_per_epoch),
            desc=f"epoch {epoch}",
            disable=rank != 0 or args.no_progress,
            file=sys.stderr,
            leave=False,
        )
        n_steps = 0
        for s in bar:
            elapsed = wall_before + time.time() - session_start
            progress = max(counters["step"] / total_steps, elapsed / budget_s if budget_s else 0.0)
            for g in optimizer.param_groups:
                g["lr"] = lr_at(progress, args.lr)
            first = (s * world + rank) * args.batch_size
            samples = range(first, first + args.batch_size)
            arrays = training_batch(
                train_set, samples, args.seed, epoch, config, args.views, gripper, min_views=args.min_views
            )
            pts, tgt, pos = (torch.from_numpy(a) for a in arrays)
            with autocast():
                volume = net(pts)
            losses = gdn_loss(volume, tgt, pos, config.out_grid, config.cos_roll, weights)
            optimizer.zero_grad(set_to_none=True)
            losses["total"].backward()
            torch.nn.utils.clip_grad_norm_(model.parameters(), 10.0)
            optimizer.step()
            counters["step"] += 1
            counters["samples"] += args.batch_size * world
            n_steps += 1
            for k in ("total", "focal", "rotation", "translation"):
                sums[k] += losses[k].item()
            sums["positives"] += float(pos.sum()) / args.batch_size
            bar.set_postfix(loss=f"{sums['total'] / n_steps:.3f}")
            now = time.time() - session_start
            over = torch.tensor(
                [
                    float(
                        (budget_s > 0 and wall_before + now > budget_s)
                        or (args.session_minutes > 0 and now > 60 * args.session_minutes)
                    )
                ]
            )
            if distributed:  # every process must stop at the same step
                dist.all_reduce(over)
            if over.item() > 0:
                stop = True
                break
        bar.close()
        counters["epoch"] += 1
        counters["wall_time_s"] = wall_before + time.time() - session_start
        if rank == 0:
            val = validation_ap(model, val_set, args.val_views, config.num_points, args.val_max, seed=args.seed)
            val["epoch"] = counters["epoch"]
            record = {
                "epoch": counters["epoch"],
                "step": counters["step"],
                "lr": optimizer.param_groups[0]["lr"],
                **{f"loss_{k}": v / max(n_steps, 1) for k, v in sums.items()},
                "val_ap_h": val["ap_h"],
                "val_ap_e": val["ap_e"],
                "samples_per_s": n_steps * args.batch_size * world / max(time.time() - t_epoch, 1e-9),
                "wall_time_s": counters["wall_time_s"],
            }
            with open(out / "metrics.jsonl", "a") as f:
                f.write(json.dumps(record) + "\n")
            print(json.dumps(record), file=sys.stderr)
            counters["sessions"][-1]["end_step"] = counters["step"]
            best = (
                json.loads((best_dir / "model_card.json").read_text())["val"]
                if (best_dir / "model_card.json").is_file()
                else None
            )
            if val["ap_h"] > counters["best_ap_h"]:
                counters["best_ap_h"] = val["ap_h"]
                best = val
                save_checkpoint(best_dir, model, gripper, card(val, best))
            save_checkpoint(last, model, gripper, card(val, best))
            save_train_state(last, optimizer, counters)
        if distributed:
            dist.barrier()
    if distributed:
        dist.destroy_process_group()
    return 0


if __name__ == "__main__":
    sys.exit(main())
