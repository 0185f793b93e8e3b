"""The model card's tables: model.evaluate --key, and scripts/card_simulation.py."""

import json
import shutil
import subprocess
import sys
from pathlib import Path

import pytest

from model import evaluate
from model.checkpoint import WEIGHTS, file_sha256

ROOT = Path(__file__).resolve().parent.parent
TINY = ROOT / "tests" / "data" / "tiny_dataset"


@pytest.fixture
def checkpoint(tmp_path):
    out = tmp_path / "ckpt"
    shutil.copytree(ROOT / "model" / "checkpoints" / "default", out)
    return out


def test_evaluate_writes_the_held_out_table_beside_the_validation_one(checkpoint):
    before = json.loads((checkpoint / "model_card.json").read_text())
    assert evaluate.main(["--checkpoint", str(checkpoint), "--data", str(TINY), "--key", "heldout", "--write"]) == 0
    card = json.loads((checkpoint / "model_card.json").read_text())
    assert card["evaluation"] == before["evaluation"]  # the validation table is left alone
    assert [r["views"] for r in card["heldout"]["views"]] == [1, 5, 20] and card["heldout"]["views"][0]["clouds"] == 1
    assert "held-out objects of" in card["heldout"]["note"]
    md = (checkpoint / "model_card.md").read_text()
    assert "## Public held-out set AP by number of views" in md and "## Validation AP by number of views" in md


def summary(weights: str, successes: int, trials: int) -> dict:
    rate = {"rate": successes / trials, "successes": successes, "trials": trials, "ci95": [0.5, 0.9]}
    return {
        "seed": 11,
        "service": {"checkpoint_hash": weights},
        "single": {"success": rate},
        "clutter": {"completion": rate, "grasp_success": rate, "percent_cleared": 0.75},
    }


def run_card_simulation(run: Path, checkpoint: Path):
    cmd = [sys.executable, "scripts/card_simulation.py", "--run", str(run), "--checkpoint", str(checkpoint)]
    return subprocess.run(cmd, cwd=ROOT, capture_output=True, text=True, timeout=120)


def test_card_simulation_stores_the_headline_rates_of_this_checkpoint_only(checkpoint, tmp_path):
    run = tmp_path / "run"
    weights = file_sha256(checkpoint / WEIGHTS)
    for name, k in (("val", 9), ("heldout", 6)):
        (run / name).mkdir(parents=True)
        (run / name / "summary.json").write_text(json.dumps(summary(weights, k, 10)))
        (run / name / "run.json").write_text(json.dumps({"single": {"protocol": 6}, "clutter": {"protocol": 6}}))
    res = run_card_simulation(run, checkpoint)
    assert res.returncode == 0, res.stderr
    assert "evaluator protocol 6;" in json.loads((checkpoint / "model_card.json").read_text())["simulation"]["note"]
    rows = json.loads((checkpoint / "model_card.json").read_text())["simulation"]["rows"]
    assert [r["single_success"] for r in rows] == ["90.0% (9/10, CI 50.0-90.0%)", "60.0% (6/10, CI 50.0-90.0%)"]
    assert rows[1]["objects"].startswith("public held-out") and rows[0]["cleared"] == "75.0%"
    assert "## Grasp success in simulation" in (checkpoint / "model_card.md").read_text()
    # A run made with other weights is refused, naming the file.
    (run / "heldout" / "summary.json").write_text(json.dumps(summary("0" * 64, 6, 10)))
    res = run_card_simulation(run, checkpoint)
    assert res.returncode != 0 and "heldout/summary.json" in res.stderr and "not this checkpoint" in res.stderr
