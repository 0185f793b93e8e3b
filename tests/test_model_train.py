"""Training: the loss goes down, the CLI writes metrics and checkpoints and resumes, DDP runs.

Datasets: the committed tiny test dataset (tests/data/tiny_dataset, built by the evaluator) and
the synthetic box dataset of model.synthetic, written in the contract format."""

import json
import os
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
import torch

from model import train
from model.checkpoint import load_checkpoint
from model.data import GraspDataset, training_batch
from model.losses import gdn_loss
from model.network import GDN, named_config
from model.synthetic import write_box_dataset

TINY = ["--config", "tiny", "--batch-size", "4", "--samples-per-epoch", "8", "--threads", "1", "--no-progress"]


@pytest.fixture(scope="module")
def dataset_dir(tmp_path_factory):
    return write_box_dataset(tmp_path_factory.mktemp("boxes"), n_objects=10, n_views=6, points_per_view=150, seed=0)


TINY_DATASET = Path(__file__).parent / "data" / "tiny_dataset"


@pytest.mark.parametrize("which", ["tiny_dataset", "boxes"])
def test_a_few_steps_lower_the_loss(which, dataset_dir):
    torch.manual_seed(0)
    torch.set_num_threads(1)
    config = named_config("tiny")
    ds = GraspDataset(TINY_DATASET if which == "tiny_dataset" else dataset_dir, "train")
    pts, tgt, pos = training_batch(ds, range(8), seed=0, epoch=0, config=config, n_views=5)
    assert pos.sum() > 0
    model = GDN(config)
    opt = torch.optim.Adam(model.parameters(), lr=3e-3)
    losses = []
    for _ in range(25):
        loss = gdn_loss(model(pts), tgt, pos, config.out_grid)["total"]
        opt.zero_grad()
        loss.backward()
        opt.step()
        losses.append(loss.item())
    assert np.isfinite(losses).all()
    assert np.mean(losses[-3:]) < 0.8 * losses[0], losses


def test_same_seed_same_batch(dataset_dir):
    config = named_config("tiny")
    ds = GraspDataset(dataset_dir, "train")
    a, b = (training_batch(ds, range(3), 7, 2, config, 5) for _ in range(2))
    for x, y in zip(a, b):
        assert torch.equal(x, y)
    c = training_batch(ds, range(3), 7, 3, config, 5)
    assert not torch.equal(a[0], c[0])


def test_cli_trains_writes_and_resumes(dataset_dir, tmp_path):
    out = tmp_path / "run"
    assert train.main(["--data", str(dataset_dir), "--out", str(out), "--epochs", "2", *TINY]) == 0
    lines = [json.loads(x) for x in (out / "metrics.jsonl").read_text().splitlines()]
    assert [r["epoch"] for r in lines] == [1, 2] and all(0 <= r["val_ap_h"] <= 1 for r in lines)
    model, _, card, sha = load_checkpoint(out / "last")
    assert card["steps"] == 4 and card["epochs"] == 2 and card["weights_sha256"] == sha
    assert card["dataset"]["manifest_sha256"] and "model.train" in card["command"] and card["wall_time_s"] > 0
    assert (out / "best" / "model.safetensors").is_file()
    # A rerun with more epochs resumes from last/ instead of starting over.
    assert train.main(["--data", str(dataset_dir), "--out", str(out), "--epochs", "3", *TINY]) == 0
    lines = [json.loads(x) for x in (out / "metrics.jsonl").read_text().splitlines()]
    assert [r["step"] for r in lines] == [2, 4, 6]


def test_cli_rejects_a_missing_dataset(tmp_path):
    with pytest.raises(ValueError, match="manifest.json"):
        train.main(["--data", str(tmp_path), "--out", str(tmp_path / "o"), *TINY])


def test_two_process_ddp_run_completes(dataset_dir, tmp_path):
    out = tmp_path / "ddp"
    torchrun = Path(sys.executable).with_name("torchrun")
    env = {**os.environ, "OMP_NUM_THREADS": "1"}
    proc = subprocess.run(
        [str(torchrun), "--standalone", "--nproc_per_node", "2", "-m", "model.train", "--data", str(dataset_dir), "--out", str(out),
         "--epochs", "1", *TINY],
        capture_output=True, text=True, timeout=240, env=env, cwd=Path(__file__).resolve().parents[1],
    )
    assert proc.returncode == 0, proc.stderr[-3000:]
    (record,) = [json.loads(x) for x in (out / "metrics.jsonl").read_text().splitlines()]
    # 8 samples per epoch over 2 processes of batch 4: one step, 8 samples.
    assert record["step"] == 1
    _, _, card, _ = load_checkpoint(out / "last")
    assert card["world_size"] == 2 and card["samples_seen"] == 8 and card["command"].startswith("torchrun")
