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
from conftest import free_port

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
    arrays = training_batch(ds, range(8), seed=0, epoch=0, config=config, n_views=5)
    pts, tgt, pos = (torch.from_numpy(a) for a in arrays)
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
        np.testing.assert_array_equal(x, y)
    c = training_batch(ds, range(3), 7, 3, config, 5)
    assert not np.array_equal(a[0], c[0])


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
    with pytest.raises(SystemExit) as exit_:
        train.main(["--data", str(tmp_path), "--out", str(tmp_path / "o"), *TINY])
    assert exit_.value.code == 2


@pytest.mark.parametrize(
    "args, named",
    [
        (["--data", "/no/such/dataset"], "argument --data: no such folder"),
        (["--val-data", "/no/such/dataset"], "argument --val-data: no such folder"),
        (["--init", "/no/such/checkpoint"], "argument --init: no such folder"),
        (["--epochs", "0"], "argument --epochs: must be positive"),
        (["--lr", "-1"], "argument --lr: must not be negative"),  # 0 is allowed: it keeps --init's weights
    ],
)
def test_cli_names_the_bad_argument_in_one_line_and_exits_2(dataset_dir, tmp_path, capsys, args, named):
    with pytest.raises(SystemExit) as exit_:
        train.parse_args(["--data", str(dataset_dir), "--out", str(tmp_path / "o"), *args])
    assert exit_.value.code == 2
    assert capsys.readouterr().err.strip().splitlines()[-1].startswith(f"gdn-train: error: {named}")


def test_cli_missing_data_and_help_as_a_user_runs_them(tmp_path):
    proc = subprocess.run(
        [sys.executable, "-m", "model.train", "--data", str(tmp_path / "nope"), "--out", str(tmp_path)],
        check=False,
        capture_output=True,
        text=True,
        timeout=120,
    )
    assert proc.returncode == 2 and "Traceback" not in proc.stderr and "argument --data" in proc.stderr
    proc = subprocess.run(
        [sys.executable, "-m", "model.train", "--help"], check=False, capture_output=True, text=True, timeout=120
    )
    assert proc.returncode == 0 and "--data" in proc.stdout and "(default: 100)" in proc.stdout


@pytest.mark.parametrize("nodes", [1, 2])
def test_two_process_ddp_run_completes(nodes, dataset_dir, tmp_path):
    """2 processes: one torchrun of 2, or two torchrun launchers of 1 each joined as 2 "nodes" by a
    c10d rendezvous on loopback (the README's multi-node command, both nodes on 127.0.0.1)."""
    out = tmp_path / "ddp"
    torchrun = Path(sys.executable).with_name("torchrun")
    # gloo on the loopback device: the two "nodes" never reach for the machine's network address
    env = {**os.environ, "OMP_NUM_THREADS": "1", "GLOO_SOCKET_IFNAME": "lo"}
    train_args = ["-m", "model.train", "--data", str(dataset_dir), "--out", str(out), "--epochs", "1", *TINY]
    if nodes == 1:
        launchers = [[str(torchrun), "--standalone", "--nproc_per_node", "2", *train_args]]
    else:
        rendezvous = ["--rdzv-backend", "c10d", "--rdzv-endpoint", f"127.0.0.1:{free_port()}", "--rdzv-id", "test"]
        node = [str(torchrun), "--nnodes", "2", "--nproc-per-node", "1", *rendezvous, "--local-addr", "127.0.0.1"]
        # Both "nodes" have the endpoint's address, so each would try to host the rendezvous store;
        # say which one does, as the endpoint's host alone would on real machines (a race otherwise).
        launchers = [[*node, "--rdzv-conf", f"is_host={host}", *train_args] for host in ("true", "false")]
    procs = [
        subprocess.Popen(
            argv,
            stdout=subprocess.PIPE,
            stderr=subprocess.STDOUT,
            text=True,
            env=env,
            cwd=Path(__file__).resolve().parents[1],
        )
        for argv in launchers
    ]
    try:
        logs = [p.communicate(timeout=240)[0] for p in procs]
    finally:
        for p in procs:
            p.kill()
    assert all(p.returncode == 0 for p in procs), "\n".join(log[-3000:] for log in logs)
    (record,) = [json.loads(x) for x in (out / "metrics.jsonl").read_text().splitlines()]
    # 8 samples per epoch over 2 processes of batch 4: one step, 8 samples.
    assert record["step"] == 1
    _, _, card, _ = load_checkpoint(out / "last")
    assert card["world_size"] == 2 and card["samples_seen"] == 8 and card["command"].startswith("torchrun")
    assert ("--nnodes 2 --nproc_per_node 1" in card["command"]) == (nodes == 2)


def test_init_starts_from_given_weights_and_says_so(dataset_dir, tmp_path):
    first = tmp_path / "first"
    assert train.main(["--data", str(dataset_dir), "--out", str(first), "--epochs", "1", *TINY]) == 0
    start, _, _, start_sha = load_checkpoint(first / "last")
    out = tmp_path / "tuned"
    # lr 0: the weights stay what --init gave, so any difference would come from a fresh init.
    assert (
        train.main(
            [
                "--data",
                str(dataset_dir),
                "--out",
                str(out),
                "--epochs",
                "1",
                "--init",
                str(first / "last"),
                "--lr",
                "0",
                *TINY,
            ]
        )
        == 0
    )
    tuned, _, card, _ = load_checkpoint(out / "last")
    for (name, a), b in zip(start.state_dict().items(), tuned.state_dict().values()):
        if "running" not in name and "num_batches" not in name:  # batch-norm statistics still move at lr 0
            assert torch.equal(a, b), name
    assert card["init"]["weights_sha256"] == start_sha and card["steps"] == 2
    # a fine-tune of the fine-tune keeps the whole lineage, and the card's markdown lists it
    again = tmp_path / "again"
    assert (
        train.main(
            ["--data", str(dataset_dir), "--out", str(again), "--epochs", "1", "--init", str(out / "last"), *TINY]
        )
        == 0
    )
    _, _, card2, _ = load_checkpoint(again / "last")
    assert (
        card2["init"]["weights_sha256"] == card["weights_sha256"]
        and card2["init"]["init"]["weights_sha256"] == start_sha
    )
    markdown = (again / "last" / "model_card.md").read_text()
    assert str(first / "last") in markdown and str(out / "last") in markdown
    with pytest.raises(ValueError, match="network config differs"):
        train.main(
            [
                "--data",
                str(dataset_dir),
                "--out",
                str(tmp_path / "bad"),
                "--epochs",
                "1",
                "--init",
                str(first / "last"),
                "--no-c2f",
                *TINY,
            ]
        )


def test_ablation_trains_each_variant_with_one_budget_and_records_failures(dataset_dir, tmp_path):
    from model import ablation

    out = tmp_path / "abl"
    common = [
        "--data",
        str(dataset_dir),
        "--out",
        str(out),
        "--config",
        "tiny",
        "--epochs",
        "1",
        "--samples-per-epoch",
        "8",
        "--batch-size",
        "4",
        "--val-max",
        "2",
        "--table-max",
        "1",
    ]
    assert ablation.main([*common, "--variants", "c2f_cos,no_c2f", "--parallel", "2"]) == 0
    table = json.loads((out / "ablation.json").read_text())
    rows = {r["switches"]: r for r in table["rows"]}
    assert set(rows) == {"(none)", "--no-c2f"}
    assert all(
        r["steps"] == 2 and r["samples_seen"] == 8 and 0 <= r["ap_h"] <= 1 and r["clouds"] == 1 for r in rows.values()
    )
    assert load_checkpoint(out / "no_c2f" / "last")[0].config.c2f is False
    # A variant that cannot train (here: its folder holds another variant's run) is recorded as
    # failed; the finished ones are kept, not retrained.
    import shutil

    shutil.copytree(out / "c2f_cos", out / "no_cos_roll")
    assert ablation.main([*common, "--variants", "c2f_cos,no_cos_roll"]) == 1
    rows = {r["switches"]: r for r in json.loads((out / "ablation.json").read_text())["rows"]}
    assert "failed" in rows["--no-cos-roll"] and "train.log" in rows["--no-cos-roll"]["failed"]
    assert rows["(none)"]["steps"] == 2 and "failed" not in rows["(none)"]
    assert "different network config" in (out / "no_cos_roll" / "train.log").read_text()
