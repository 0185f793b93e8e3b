"""Paired comparison of two results folders that ran the same trials (same seed, objects and protocol;
e.g. two checkpoints, or two protocols with one checkpoint): single-object successes and clutter scenes,
and the trials each folder won that the other lost.

    python scripts/compare_runs.py runs/headline/val runs/headline_p3/val

Trials pair by key (single/00042, clutter/0007): the same key is the same seeded trial, so a gained or
lost trial is the change, not a different draw. Only keys both folders hold count; an error record
counts as a failure (the README's figures leave errors out, and their runs had none).
"""

from __future__ import annotations

import argparse
import json
import sys
from collections import Counter
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parent.parent))

from evaluator.results import ResultsStore  # noqa: E402


def records(folder: Path, task: str) -> dict[str, dict]:
    if not (folder / "trials.jsonl").is_file():
        raise SystemExit(f"error: {folder}: no trials.jsonl (not a results folder)")
    return {r["key"]: r for r in ResultsStore(folder).records(task)}


def won(record: dict) -> bool:
    return record["outcome"] == "success"


def compare_single(a: dict[str, dict], b: dict[str, dict]) -> dict:
    keys = sorted(set(a) & set(b))
    return {
        "trials": len(keys),
        "successes": [sum(won(r[k]) for k in keys) for r in (a, b)],
        "won_by_a": [k for k in keys if won(a[k]) and not won(b[k])],
        "won_by_b": [k for k in keys if won(b[k]) and not won(a[k])],
        "failures": [dict(Counter(r[k]["reason"] for k in keys if not won(r[k])).most_common()) for r in (a, b)],
    }


def compare_clutter(a: dict[str, dict], b: dict[str, dict]) -> dict:
    keys = sorted(set(a) & set(b))

    def totals(run: dict[str, dict]) -> dict:
        attempts = [x for k in keys for x in run[k].get("attempts", [])]
        return {
            "completed": sum(won(run[k]) for k in keys),
            "grasps": [sum(won(x) for x in attempts), len(attempts)],
            "cleared": [sum(run[k].get("removed", 0) for k in keys), sum(run[k].get("n_objects", 0) for k in keys)],
            "failures": dict(Counter(x["reason"] for x in attempts if not won(x)).most_common()),
        }

    return {
        "scenes": len(keys),
        "a": totals(a),
        "b": totals(b),
        "won_by_a": [k for k in keys if won(a[k]) and not won(b[k])],
        "won_by_b": [k for k in keys if won(b[k]) and not won(a[k])],
    }


def pct(n: int, d: int) -> str:
    return f"{n}/{d} = {100 * n / d:.1f}%" if d else "-"


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("a", type=Path, help="a results folder (--out of python -m evaluator)")
    ap.add_argument("b", type=Path, help="the folder to compare it with")
    ap.add_argument("--json", action="store_true", help="print the comparison as JSON")
    args = ap.parse_args(argv)
    out = {
        "single": compare_single(records(args.a, "single"), records(args.b, "single")),
        "clutter": compare_clutter(records(args.a, "clutter"), records(args.b, "clutter")),
    }
    if args.json:
        print(json.dumps(out, indent=1))
        return 0
    s, c = out["single"], out["clutter"]
    if s["trials"]:
        print(
            f"single, {s['trials']} paired trials: A {pct(s['successes'][0], s['trials'])}, "
            f"B {pct(s['successes'][1], s['trials'])}; A won {len(s['won_by_a'])}, B won {len(s['won_by_b'])}"
        )
        for name, failures in zip("AB", s["failures"]):
            print(f"  {name}'s failures: {failures}")
    if c["scenes"]:
        print(
            f"clutter, {c['scenes']} paired scenes; A won {len(c['won_by_a'])} {c['won_by_a']}, "
            f"B won {len(c['won_by_b'])} {c['won_by_b']}"
        )
        for name in "ab":
            t = c[name]
            print(
                f"  {name.upper()}: completion {pct(t['completed'], c['scenes'])}, grasp success {pct(*t['grasps'])}, "
                f"cleared {pct(*t['cleared'])}; failures {t['failures']}"
            )
    if not (s["trials"] or c["scenes"]):
        print("the two folders share no single or clutter trial (other seeds, objects or tasks?)")
        return 1
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
