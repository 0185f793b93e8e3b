"""scripts/compare_runs.py pairs two results folders' trials by key: records written as the evaluator's
ResultsStore writes them (a later line for a key wins, a key in one folder only does not count), summed
as the tasks' own summaries sum them (an error is left out of the rate and counted apart)."""

from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

from evaluator.results import ResultsStore, error_record

REPO = Path(__file__).resolve().parent.parent


def single(i: int, won: bool, reason: str = "dropped") -> dict:
    return {
        "task": "single",
        "key": f"single/{i:05d}",
        "object": "box",
        "outcome": "success" if won else "failure",
        "reason": "success" if won else reason,
    }


def scene(i: int, attempts: list[bool], n_objects: int = 3) -> dict:
    recs = [{"outcome": "success" if w else "failure", "reason": "success" if w else "empty_grasp"} for w in attempts]
    removed = sum(attempts)
    return {
        "task": "clutter",
        "key": f"clutter/{i:04d}",
        "objects": [f"o{j}" for j in range(n_objects)],
        "outcome": "success" if removed == n_objects else "failure",
        "reason": "cleared" if removed == n_objects else "three failures on one object",
        "remaining": [f"o{j}" for j in range(removed, n_objects)],
        "attempts": recs,
        "removed": removed,
        "n_objects": n_objects,
    }


def compare(a: Path, b: Path) -> dict:
    res = subprocess.run(
        [sys.executable, str(REPO / "scripts" / "compare_runs.py"), str(a), str(b), "--json"],
        capture_output=True,
        text=True,
        check=True,
    )
    return json.loads(res.stdout)


def test_trials_pair_by_key_and_each_side_names_what_it_won(tmp_path):
    a, b = ResultsStore(tmp_path / "a"), ResultsStore(tmp_path / "b")
    for r in (single(0, True), single(1, False), single(1, True), single(2, False), single(3, True)):
        a.append(r)  # single/00001 failed, then its rerun line succeeded: the later line wins
    for r in (single(0, True), single(1, False, "contact_before_closing"), single(2, True), single(9, True)):
        b.append(r)
    a.append({**single(4, False), **error_record("timeout", "ran past 600 s")})
    b.append(single(4, True))
    a.append(scene(0, [True, True, True]))
    a.append(scene(1, [True, False, False, False]))
    b.append(scene(0, [True, False, True, True]))
    b.append(scene(1, [True, True, True]))

    out = compare(tmp_path / "a", tmp_path / "b")
    s, c = out["single"], out["clutter"]
    assert s["paired"] == 4  # 00000-00002 and 00004; 00003 and 00009 are in one folder only
    assert s["won_by_a"] == ["single/00001"] and s["won_by_b"] == ["single/00002", "single/00004"]
    assert (s["a"]["success"]["successes"], s["a"]["success"]["trials"], s["a"]["errors"]) == (2, 3, 1)
    assert (s["b"]["success"]["successes"], s["b"]["success"]["trials"], s["b"]["errors"]) == (3, 4, 0)
    assert s["a"]["reasons"] == {"failure: dropped": 1, "error: ran past 600 s": 1}
    assert s["b"]["reasons"] == {"failure: contact_before_closing": 1}
    assert c["paired"] == 2 and c["won_by_a"] == [] and c["won_by_b"] == ["clutter/0001"]
    assert [c[x]["grasp_success"]["successes"] for x in "ab"] == [4, 6]
    assert [c[x]["grasp_success"]["trials"] for x in "ab"] == [7, 7]
    assert [c[x]["completion"]["successes"] for x in "ab"] == [1, 2]
    assert c["a"]["percent_cleared"] == 4 / 6 and c["a"]["attempt_reasons"] == {"success": 4, "empty_grasp": 3}


def test_pairs_pool_with_keys_numbered_by_pair(tmp_path):
    """The same key in two pairs (another seed) is two trials: both count, each won under its pair's number."""
    stores = {name: ResultsStore(tmp_path / name) for name in ("a0", "b0", "a1", "b1")}
    stores["a0"].append(scene(0, [True, True, True]))
    stores["b0"].append(scene(0, [False, False, False]))
    stores["a1"].append(scene(0, [False, False, False]))
    stores["b1"].append(scene(0, [True, True, True]))
    stores["b1"].append(scene(1, [True, True, True]))  # in one folder of its pair only: not counted
    res = subprocess.run(
        [sys.executable, str(REPO / "scripts" / "compare_runs.py"), str(tmp_path / "a0"), str(tmp_path / "b0")]
        + ["--pair", str(tmp_path / "a1"), str(tmp_path / "b1"), "--json"],
        capture_output=True,
        text=True,
        check=True,
    )
    c = json.loads(res.stdout)["clutter"]
    assert c["paired"] == 2 and c["won_by_a"] == ["0:clutter/0000"] and c["won_by_b"] == ["1:clutter/0000"]
    assert [c[x]["grasp_success"]["successes"] for x in "ab"] == [3, 3]
    assert [c[x]["grasp_success"]["trials"] for x in "ab"] == [6, 6]


def test_a_folder_without_trials_is_named(tmp_path):
    (tmp_path / "empty").mkdir()
    res = subprocess.run(
        [sys.executable, str(REPO / "scripts" / "compare_runs.py"), str(tmp_path / "empty"), str(tmp_path / "empty")],
        capture_output=True,
        text=True,
    )
    assert res.returncode == 1 and "empty: no trials.jsonl" in res.stderr


def rule(a: Path, b: Path, *pairs: tuple[Path, Path]) -> dict:
    extra = [str(f) for pair in pairs for f in ("--pair", *pair)]
    res = subprocess.run(
        [sys.executable, str(REPO / "scripts" / "compare_runs.py"), str(a), str(b), *extra, "--rule", "--json"],
        capture_output=True,
        text=True,
        check=True,
    )
    return json.loads(res.stdout)["rule"]


def test_sign_test_is_the_exact_binomial_tail(monkeypatch):
    monkeypatch.syspath_prepend(str(REPO / "scripts"))
    from compare_runs import sign_test

    assert sign_test(0, 0) == 1.0
    assert sign_test(3, 0) == 1 / 8  # A won all three split scenes: 1 chance in 8 under a fair coin
    assert abs(sign_test(7, 3) - 176 / 1024) < 1e-12  # P(X >= 7), X ~ Bin(10, 1/2)
    assert sign_test(3, 7) > 0.9


def split_scenes(folder: Path, shared: int, base: bool, lost_grasps: int) -> Path:
    """`shared` scenes both sides clear with three grasps, then four the base completes and the candidate
    does not (it fails `lost_grasps` times on the last object), then one the candidate completes and the
    base does not (one failed grasp)."""
    store = ResultsStore(folder)
    for i in range(shared):
        store.append(scene(i, [True, True, True]))
    for i in range(shared, shared + 4):
        store.append(scene(i, [True, True, True] if base else [True, True] + [False] * lost_grasps))
    store.append(scene(shared + 4, [True, True, False] if base else [True, True, True]))
    return folder


def test_choice_rule_rejects_a_candidate_shown_worse_or_with_lower_grasp_success(tmp_path):
    a, b = ResultsStore(tmp_path / "a" / "val"), ResultsStore(tmp_path / "b" / "val")
    for i in range(6):  # six scenes the base completes and the candidate does not: p = 1/64
        a.append(scene(i, [True, True, True]))
        b.append(scene(i, [True, True, False, False, False]))
    r = rule(tmp_path / "a" / "val", tmp_path / "b" / "val")
    assert r["p_b_worse"] == 1 / 64 and not r["passes"]

    # Four scenes against one (p = P(X >= 4), X ~ Bin(5, 1/2) = 6/32) is not shown worse. Over 100 shared
    # scenes, one failed grasp in each lost scene is 311/315 against 314/315, 0.95 points lower: passes.
    r = rule(split_scenes(tmp_path / "c" / "val", 100, True, 1), split_scenes(tmp_path / "d" / "val", 100, False, 1))
    assert abs(r["p_b_worse"] - 6 / 32) < 1e-12
    assert -1 < r["grasp_points_b_minus_a"] < -0.9 and r["passes"]
    # The same split with three failed grasps in each lost scene: 311/323 against 314/315, 3.4 points lower.
    r = rule(split_scenes(tmp_path / "e" / "val", 100, True, 3), split_scenes(tmp_path / "f" / "val", 100, False, 3))
    assert abs(r["p_b_worse"] - 6 / 32) < 1e-12
    assert r["grasp_points_b_minus_a"] < -3 and not r["passes"]


def test_choice_rule_rejects_a_candidate_shown_worse_on_one_object_set_even_when_the_pool_is_even(tmp_path):
    """A trade: the candidate loses six validation scenes and wins six household ones. Pooled, the split is
    even (p = 0.61); the validation part alone shows it worse (p = 1/64), and that is enough to fail."""
    folders = {(side, part): tmp_path / side / part for side in ("base", "cand") for part in ("val", "household")}
    base_val, cand_val, base_house, cand_house = (
        ResultsStore(folders[k])
        for k in (("base", "val"), ("cand", "val"), ("base", "household"), ("cand", "household"))
    )
    for i in range(6):
        base_val.append(scene(i, [True, True, True]))
        cand_val.append(scene(i, [True, True, False, False, False]))
        base_house.append(scene(i, [True, True, False, False, False]))
        cand_house.append(scene(i, [True, True, True]))
    r = rule(
        folders["base", "val"], folders["cand", "val"], (folders["base", "household"], folders["cand", "household"])
    )
    assert abs(r["p_b_worse"] - 2510 / 4096) < 1e-12  # P(X >= 6), X ~ Bin(12, 1/2)
    assert r["part_p_b_worse"] == {"val": 1 / 64, "household": 1.0}
    assert r["grasp_points_b_minus_a"] == 0 and not r["passes"]


def test_choice_rule_names_a_pair_whose_folders_name_different_object_sets(tmp_path):
    ResultsStore(tmp_path / "base" / "val").append(scene(0, [True, True, True]))
    ResultsStore(tmp_path / "cand" / "household").append(scene(0, [True, True, True]))
    res = subprocess.run(
        [
            sys.executable,
            str(REPO / "scripts" / "compare_runs.py"),
            str(tmp_path / "base" / "val"),
            str(tmp_path / "cand" / "household"),
            "--rule",
        ],
        capture_output=True,
        text=True,
    )
    assert res.returncode == 1 and "groups pairs into parts by folder name" in res.stderr
