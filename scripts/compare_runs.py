"""Paired comparison of two results folders that ran the same trials (same seed, objects and protocol;
e.g. two checkpoints, or two protocols with one checkpoint): single-object successes and clutter scenes,
and the trials each folder won that the other lost.

    python scripts/compare_runs.py runs/headline/val runs/headline_p3/val

Trials pair by key (single/00042, clutter/0007): the same key is the same seeded trial, so a gained or
lost trial is the change, not a different draw. Only keys both folders hold count. The rates are the
tasks' own summaries (evaluator.single/clutter.summarize, as in summary.json: errors are left out of
the denominator) of those paired trials.

    python scripts/compare_runs.py s11/A s11/B --pair s12/A s12/B --pair s13/A s13/B

pools more pairs (the same two checkpoints on other seeds, say) into one comparison: each pair is
paired on its own, and its keys are numbered by pair (0:clutter/0007, 1:clutter/0007) since the same
key under another seed is another trial.

    python scripts/compare_runs.py BASE11/val CAND11/val --pair ... --rule

also judges B against A by the choice rule a candidate checkpoint must pass to replace the shipped one
(docs/results-history.md): over the paired clutter scenes, a one-sided sign test on the scenes one side
completed and the other did not must not show B worse (p >= RULE_P), neither pooled nor in any one part,
and B's grasp success must not be more than RULE_GRASP_POINTS below A's. A part is an object set: the
pairs whose folders share a name (val, household, as scripts/headline.sh names them), so a candidate
cannot pass by trading one set's scenes for another's.
"""

from __future__ import annotations

import argparse
import json
import math
import sys
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parent.parent))

from evaluator import clutter, single  # noqa: E402
from evaluator.results import ResultsStore  # noqa: E402
from model.metrics import Rate  # noqa: E402


def records(folder: Path, task: str, prefix: str = "") -> dict[str, dict]:
    if not (folder / "trials.jsonl").is_file():
        raise SystemExit(f"error: {folder}: no trials.jsonl (not a results folder)")
    return {prefix + r["key"]: r for r in ResultsStore(folder).records(task)}


def pooled(pairs: list[tuple[Path, Path]], task: str) -> tuple[dict[str, dict], dict[str, dict]]:
    """Both sides' records over every pair, keys numbered by pair when there is more than one."""
    a, b = {}, {}
    for i, (folder_a, folder_b) in enumerate(pairs):
        prefix = f"{i}:" if len(pairs) > 1 else ""
        a.update(records(folder_a, task, prefix))
        b.update(records(folder_b, task, prefix))
    return a, b


def compare(a: dict[str, dict], b: dict[str, dict], summarize) -> dict:
    """Each folder's summary of the paired trials, and the keys each one won that the other did not."""
    keys = sorted(set(a) & set(b))

    def won(r: dict) -> bool:
        return r["outcome"] == "success"

    return {
        "paired": len(keys),
        "a": summarize([a[k] for k in keys]),
        "b": summarize([b[k] for k in keys]),
        "won_by_a": [k for k in keys if won(a[k]) and not won(b[k])],
        "won_by_b": [k for k in keys if won(b[k]) and not won(a[k])],
    }


# The choice rule (docs/results-history.md): fixed before the candidates it judges were measured.
RULE_P = 0.1
RULE_GRASP_POINTS = 1.0


def sign_test(wins_a: int, wins_b: int) -> float:
    """One-sided exact sign test: the chance that A wins at least wins_a of the wins_a + wins_b scenes
    the two split, if each side were as likely to win each one (ties carry no information and drop out)."""
    n = wins_a + wins_b
    return sum(math.comb(n, k) for k in range(wins_a, n + 1)) / 2**n


def part_name(folder_a: Path, folder_b: Path) -> str:
    """The object set a pair of folders holds, read off their shared name (runs/X/s11/val: val)."""
    if folder_a.name != folder_b.name:
        raise SystemExit(
            f"error: --rule groups pairs into parts by folder name, and {folder_a} and {folder_b} differ "
            "(name both folders of a pair after the object set they ran)"
        )
    return folder_a.name


def choice_rule(clutter: dict, parts: dict[str, dict]) -> dict:
    """Whether B may replace A: not shown worse in completion, pooled or in any part (`parts`: each object
    set's own paired clutter comparison), and pooled grasp success not much lower."""
    p = sign_test(len(clutter["won_by_a"]), len(clutter["won_by_b"]))
    part_p = {name: sign_test(len(c["won_by_a"]), len(c["won_by_b"])) for name, c in parts.items()}
    grasp = [clutter[x]["grasp_success"] for x in "ab"]
    points = 100 * (grasp[1]["rate"] - grasp[0]["rate"])
    passes = p >= RULE_P and all(q >= RULE_P for q in part_p.values()) and points >= -RULE_GRASP_POINTS
    return {"p_b_worse": p, "part_p_b_worse": part_p, "grasp_points_b_minus_a": points, "passes": passes}


def rate(r: dict) -> str:
    return str(Rate(r["successes"], r["trials"])) if r["trials"] else "-"


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("a", type=Path, help="a results folder (--out of python -m evaluator)")
    ap.add_argument("b", type=Path, help="the folder to compare it with")
    ap.add_argument(
        "--pair",
        nargs=2,
        type=Path,
        action="append",
        default=[],
        metavar=("A2", "B2"),
        help="another pair of folders pooled with the first (repeatable)",
    )
    ap.add_argument("--rule", action="store_true", help="judge B against A by the choice rule (clutter scenes)")
    ap.add_argument("--json", action="store_true", help="print the comparison as JSON")
    args = ap.parse_args(argv)
    pairs = [(args.a, args.b), *map(tuple, args.pair)]
    out = {
        name: compare(*pooled(pairs, name), task.summarize) for name, task in (("single", single), ("clutter", clutter))
    }
    s, c = out["single"], out["clutter"]
    if args.rule:
        if not c["paired"]:
            print("error: --rule judges clutter scenes, and the folders share none", file=sys.stderr)
            return 1
        by_part: dict[str, list] = {}
        for folder_a, folder_b in pairs:
            by_part.setdefault(part_name(folder_a, folder_b), []).append((folder_a, folder_b))
        parts = {name: compare(*pooled(ps, "clutter"), clutter.summarize) for name, ps in by_part.items()}
        out["rule"] = choice_rule(c, parts)
    if args.json:
        print(json.dumps(out, indent=1))
    elif s["paired"] or c["paired"]:
        if s["paired"]:
            print(f"single, {s['paired']} paired trials; A won {len(s['won_by_a'])}, B won {len(s['won_by_b'])}")
            for name in "ab":
                t = s[name]
                print(f"  {name.upper()}: {rate(t['success'])}; {t['errors']} errors; failures {t['reasons']}")
        if c["paired"]:
            print(
                f"clutter, {c['paired']} paired scenes; A won {len(c['won_by_a'])} {c['won_by_a']}, "
                f"B won {len(c['won_by_b'])} {c['won_by_b']}"
            )
            for name in "ab":
                t = c[name]
                failed = {k: n for k, n in t["attempt_reasons"].items() if k != "success"}
                print(
                    f"  {name.upper()}: completion {rate(t['completion'])}, grasp success {rate(t['grasp_success'])}, "
                    f"cleared {100 * t['percent_cleared']:.1f}%; {t['errors']} errors; failed attempts {failed}"
                )
        if args.rule:
            r = out["rule"]
            per_part = ", ".join(f"{name} {q:.3f}" for name, q in r["part_p_b_worse"].items())
            print(
                f"choice rule: sign test p(B worse) = {r['p_b_worse']:.3f} pooled, {per_part} (each needs "
                f">= {RULE_P}), grasp success B - A = {r['grasp_points_b_minus_a']:+.1f} points (needs >= "
                f"-{RULE_GRASP_POINTS}): " + ("B may replace A" if r["passes"] else "B does not replace A")
            )
    if not (s["paired"] or c["paired"]):
        print("the two folders share no single or clutter trial (other seeds, objects or tasks?)", file=sys.stderr)
        return 1
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
