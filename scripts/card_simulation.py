"""Store the grasp-success figures of a `scripts/headline.sh` run in a checkpoint's model card.

    python scripts/card_simulation.py --run runs/headline --checkpoint model/checkpoints/default

Reads RUN/SET/summary.json for every object set the run has (val, heldout, household), checks
that the run was made with this checkpoint's weights, and writes the card's "simulation" table
(rendered in model_card.md) with the rates, their counts and Wilson 95% intervals.
"""

from __future__ import annotations

import argparse
import json
import shlex
import sys
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parent.parent))

from model.checkpoint import WEIGHTS, file_sha256, write_card  # noqa: E402

SETS = {
    "val": "validation split of random_urdfs",
    "heldout": "public held-out set (never trained on)",
    "household": "validation part of the household shapes",
}


def rate(r: dict | None) -> str:
    if not r or not r.get("trials"):
        return "-"
    lo, hi = r["ci95"]
    return f"{100 * r['rate']:.1f}% ({r['successes']}/{r['trials']}, CI {100 * lo:.1f}-{100 * hi:.1f}%)"


def rows(run: Path, weights_sha256: str) -> list[dict]:
    out = []
    for name, title in SETS.items():
        path = run / name / "summary.json"
        if not path.is_file():
            continue
        s = json.loads(path.read_text())
        made_with = s.get("service", {}).get("checkpoint_hash")
        if made_with != weights_sha256:
            raise SystemExit(f"{path}: made with weights {made_with}, not this checkpoint's {weights_sha256}")
        single, clutter = s.get("single", {}), s.get("clutter", {})
        cleared = clutter.get("percent_cleared")
        out.append(
            {
                "objects": title,
                "single_success": rate(single.get("success")),
                "clutter_completion": rate(clutter.get("completion")),
                "clutter_grasp_success": rate(clutter.get("grasp_success")),
                "cleared": "-" if cleared is None else f"{100 * cleared:.1f}%",
                "seed": s.get("seed"),
            }
        )
    if not out:
        raise SystemExit(f"{run}: no SET/summary.json for any of {sorted(SETS)}")
    return out


def protocols(run: Path) -> list:
    """The evaluator protocols the run's folders were made under (their run.json), for the note."""
    found = set()
    for name in SETS:
        path = run / name / "run.json"
        if path.is_file():
            found |= {task.get("protocol") for task in json.loads(path.read_text()).values()}
    return sorted(p for p in found if p is not None)


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--run", required=True, help="the OUT folder of scripts/headline.sh")
    ap.add_argument("--checkpoint", required=True)
    ap.add_argument("--command", default="", help="the headline command, for the note")
    args = ap.parse_args(argv)
    ckpt = Path(args.checkpoint)
    card = json.loads((ckpt / "model_card.json").read_text())
    table = rows(Path(args.run), file_sha256(ckpt / WEIGHTS))
    stored_by = shlex.join(["python", "scripts/card_simulation.py", *(argv or sys.argv[1:])])
    card["simulation"] = {
        "rows": table,
        "note": (
            f"One camera view per attempt, seed {table[0]['seed']}"
            + "".join(f", evaluator protocol {p}" for p in protocols(Path(args.run)))
            + "; "
            f"command: `{args.command or 'bash scripts/headline.sh'}`, stored by `{stored_by}`."
        ),
    }
    write_card(ckpt, card)
    print(json.dumps(table, indent=1))
    return 0


if __name__ == "__main__":
    sys.exit(main())
