"""`python -m evaluator` (or `gdn-eval`): judge a running grasp service in PyBullet.

    python -m evaluator single  --trials 100  --out runs/eval
    python -m evaluator clutter --scenes 10   --out runs/eval
    python -m evaluator ap --views 1 5 20 --points 2048 1024 512 256 --out runs/eval
    python -m evaluator all --out runs/eval
    python -m evaluator report --out runs/eval          # rebuild the report from the folder
    python -m evaluator view --out runs/eval            # the 3D view of the pictured trials (view.html)

The sim tasks first prepare their objects (convex decomposition, cached; --prepare-timeout
each), then run the trials (--timeout each). Rerunning with the same --out resumes: finished
trials are skipped, a timed-out or crashed one is run once more. Exit codes: 0 done, 2 bad
arguments (as argparse; also `report` on an --out that holds no run), 3 the service is unreachable
/ not ready or went away (rerun to resume), 130 / 143 stopped by Ctrl-C / SIGTERM (the workers are
stopped; rerun to resume). Each subcommand's --help shows its options' defaults.
"""

from __future__ import annotations

import argparse
import functools
import importlib
import signal
import sys
from pathlib import Path

from model.fileio import jsonable, write_json_atomic

from .backends import add_backend_arguments, backend_from_args
from .client import DEFAULT_URL, GraspClient, ServiceError
from .object_sets import PREPARE_TASK, prepare, resolve
from .results import ResultsStore, RunMismatch, first_line
from .runner import RunAborted, run_trials

# Task name -> module with params(args), specs(args, service), setup, run_trial, summarize(records).
TASKS = {"ap": "evaluator.ap", "single": "evaluator.single", "clutter": "evaluator.clutter"}


class _HelpFormatter(argparse.RawDescriptionHelpFormatter, argparse.ArgumentDefaultsHelpFormatter):
    """Help that shows every option's default, except where its text already says it (`default`)
    or there is none to show (None, an off switch)."""

    def _get_help_string(self, action):
        text = action.help or ""
        if action.default is None or action.default is False or "default" in text:
            return text
        return super()._get_help_string(action)


def _common(p: argparse.ArgumentParser) -> None:
    p.add_argument("--url", default=DEFAULT_URL, help="base URL of the grasp service (default: %(default)s)")
    p.add_argument(
        "--out",
        type=Path,
        default=Path("runs/eval"),
        help="results folder; rerun with the same one to resume (default: %(default)s)",
    )
    p.add_argument("--seed", type=int, default=0, help="seed of every random choice: same seed, same scenes")
    p.add_argument(
        "--objects",
        type=Path,
        default=None,
        help="folder of URDF/OBJ/STL objects, or a named set: heldout, household[:COUNT[:SEED[:FAMILY,...]]] (its val "
        "part) (default: the random_urdfs validation split)",
    )
    p.add_argument(
        "--scale",
        type=float,
        default=None,
        help="metres per mesh unit of bare OBJ/STL files in --objects (e.g. 0.001 for mm)",
    )
    p.add_argument("--max-objects", type=int, default=None, help="use only the first N objects of the set (quick runs)")
    p.add_argument(
        "--workers", type=int, default=1, help="parallel workers: processes, or Ray actors with --backend ray"
    )
    add_backend_arguments(p)
    p.add_argument(
        "--timeout",
        type=float,
        default=300.0,
        help="seconds before a trial is killed and recorded as an error (retried once by a rerun)",
    )
    p.add_argument(
        "--prepare-timeout",
        type=float,
        default=3600.0,
        help="seconds to prepare one object (convex decomposition, once per machine) before it is given up: "
        "its trials are then errors (default: %(default)s)",
    )
    p.add_argument(
        "--wait-ready",
        type=float,
        default=0.0,
        help="seconds to wait for the service to become ready (default: fail at once)",
    )
    p.add_argument(
        "--top-k",
        type=int,
        default=50,
        help=(
            "grasps asked from /detect per cloud: the sim tasks execute the best feasible one, "
            "AP scores the top 10 (default: %(default)s)"
        ),
    )
    p.add_argument("--no-progress", action="store_true", help="no progress bars")


def _single(p):
    p.add_argument("--trials", type=int, default=100, help="single-object attempts (the paper: 3000)")


def _clutter(p):
    p.add_argument("--scenes", type=int, default=10, help="clutter scenes")
    p.add_argument("--scene-objects", type=int, default=7, help="objects dropped per scene (the paper: 7)")


def _protocol(p):
    """How an attempt asks the service for grasps (evaluator.grasping.protocol_params, recorded in run.json)."""
    p.add_argument(
        "--clearance",
        type=float,
        default=None,
        help="metres the service's collision check keeps around the open hand (its collision_margin; default: "
        "the protocol's, 0.006): grasps that fill the hand or pass a finger a hair from a neighbour meet the "
        "sides the camera did not see; 0.002, the client's own approach test, was protocol 2",
    )
    p.add_argument(
        "--clear-environment",
        action=argparse.BooleanOptionalAction,
        default=True,
        help="give the service keep-out boxes, the table top and the tray's walls, so that it drops grasps "
        "whose open hand enters either, at the grasp or on its way in, "
        "as a robot that knows its bin would ask; --no-clear-environment leaves that to chance (the protocol "
        "before 2026-12-17)",
    )
    p.add_argument(
        "--camera-position",
        action=argparse.BooleanOptionalAction,
        default=True,
        help="post the camera's position with each cloud, so that the service also drops grasps whose fingers "
        "sweep through space just behind a surface the camera saw (its camera_position: where a hidden "
        "neighbour may be; protocol 6); --no-camera-position asks as protocol 5 did",
    )
    p.add_argument(
        "--complete-hidden",
        action="store_true",
        help="with --camera-position, ask the service to guess each object's unseen far side by symmetry and keep "
        "the hand out of it too (its complete_hidden); off by default: it gained nothing measurable on the "
        "choice rule's scenes or the held-out set, at 20 times the other filters' cost (docs/results-history.md)",
    )
    p.add_argument(
        "--outline-check",
        action=argparse.BooleanOptionalAction,
        default=True,
        help="with --antipodal-check and --camera-position, ask the service to judge also a finger sliding on a "
        "seen face (a flat object's top) by that face's outline (its outline_check; protocol 7); "
        "--no-outline-check asks as protocol 6 did",
    )
    p.add_argument(
        "--antipodal-check",
        action=argparse.BooleanOptionalAction,
        default=True,
        help="ask the service to drop grasps where the points show a finger landing on a surface that leans "
        "beyond the fingers' friction cone (its antipodal_check; protocol 5, the objects' points judged; 4 judged "
        "them all); --no-antipodal-check with --no-camera-position asks as protocol 3 did",
    )


def _ap(p):
    p.add_argument(
        "--dataset",
        type=Path,
        default=None,
        help="dataset folder (manifest.json + objects/); default: built for the object set and cached",
    )
    p.add_argument(
        "--views",
        type=int,
        nargs="+",
        default=[5],
        help="fused view counts to sweep at --ref-points, e.g. 1 5 20 (Table 3)",
    )
    p.add_argument(
        "--points",
        type=int,
        nargs="+",
        default=[2048],
        help="point counts to sweep at --ref-views, e.g. 2048 1024 512 256 (Table 4)",
    )
    p.add_argument(
        "--ref-views",
        type=int,
        default=5,
        help="views of the points sweep and of the headline AP (the model card's: 5)",
    )
    p.add_argument(
        "--ref-points",
        type=int,
        default=2048,
        help="points of the views sweep and of the headline AP (the model card's: 2048)",
    )
    p.add_argument("--clouds", type=int, default=1, help="clouds per object and setting (different view subsets)")
    p.add_argument(
        "--physics",
        action="store_true",
        help="also AP_P at the reference setting: a top-10 grasp is true when it holds in PyBullet at its pose "
        "and 2 poses moved 5 mm and turned 5 degrees, as a good label must (no labels; a few s per cloud)",
    )


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(prog="gdn-eval", description=__doc__, formatter_class=_HelpFormatter)
    # Every subcommand's help shows its defaults, a subcommand added later's too.
    sub = parser.add_subparsers(
        dest="command",
        required=True,
        parser_class=functools.partial(argparse.ArgumentParser, formatter_class=_HelpFormatter),
    )
    for name, extra, text in [
        ("ap", [_ap], "grasp AP (AP_H, AP_E) on dataset clouds through /detect"),
        ("single", [_single, _protocol], "single-object grasping trials in PyBullet"),
        ("clutter", [_clutter, _protocol], "clutter removal scenes in PyBullet"),
        ("all", [_ap, _single, _clutter, _protocol], "ap, single and clutter into one report"),
    ]:
        p = sub.add_parser(name, help=text)
        _common(p)
        for add in extra:
            add(p)
    p = sub.add_parser("report", help="rebuild summary.json and the report from a results folder")
    p.add_argument("--out", type=Path, default=Path("runs/eval"), help="results folder of an earlier run")
    p = sub.add_parser(
        "view", help="write the 3D view (posted cloud and grasps of the pictured single trials) as one HTML file"
    )
    p.add_argument("--out", type=Path, default=Path("runs/eval"), help="results folder of an earlier run")
    p.add_argument("--trial", default=None, help="a trial key (e.g. single/00042) to show first")
    p.add_argument("--html", type=Path, default=None, help="the file to write (default: OUT/view.html)")
    return parser


def summarize(store: ResultsStore, service: dict, seed) -> dict:
    """Figures of every task the folder holds records of (the report describes the folder)."""
    summary = {"service": service, "seed": seed}
    prepared = store.records(PREPARE_TASK)
    if prepared:
        summary["prepare"] = {
            "objects": len(prepared),
            "failed": {r["object"]: first_line(r.get("reason", "?"), 300) for r in prepared if r["outcome"] != "ok"},
            "prepare_s": sum(r.get("prepare_s", 0.0) for r in prepared),
        }
    for name in TASKS:
        records = store.records(name)
        if records:
            summary[name] = importlib.import_module(TASKS[name]).summarize(records)
    return summary


def print_summary(summary: dict) -> None:
    from model.metrics import Rate

    def rate(d):
        return str(Rate(d["successes"], d["trials"]))

    if summary.get("prepare", {}).get("failed"):
        failed = summary["prepare"]["failed"]
        print(f"prepare: {len(failed)} object(s) could not be prepared: {', '.join(failed)}")
    if "single" in summary:
        s = summary["single"]
        print(
            f"single : success {rate(s['success'])}, "
            f"counting errors as failures {rate(s['success_errors_as_failures'])}, errors {s['errors']}"
        )
    if "clutter" in summary:
        c = summary["clutter"]
        print(
            f"clutter: completion {rate(c['completion'])}, grasp success {rate(c['grasp_success'])}, "
            f"cleared {c['percent_cleared']:.1%}, "
            f"{c['left_workspace']} object(s) left the workspace, errors {c['errors']}"
        )
        enders = sorted(
            ((v["ended_scenes"], k) for k, v in c.get("per_object", {}).items() if v["ended_scenes"]), reverse=True
        )
        if enders:
            print("         scenes ended by: " + ", ".join(f"{k} {n}" for n, k in enders[:5]))
    if "ap" in summary:
        a = summary["ap"]
        print(
            f"ap     : AP_H {a['overall']['ap_h']:.1%}, AP_E {a['overall']['ap_e']:.1%} "
            + (f"AP_P (by physics) {a['overall']['ap_p']:.1%} " if "ap_p" in a["overall"] else "")
            + f"over {a['overall']['clouds']} clouds "
            f"({a['reference']['views']} view(s), {a['reference']['points']} points)"
        )


def finish(store: ResultsStore, service: dict, seed) -> dict:
    from .report import write_report

    summary = summarize(store, service, seed)
    write_json_atomic(store.out / "summary.json", jsonable(summary), sort_keys=True)
    md, page = write_report(store.out, summary)
    print_summary(summary)
    print(
        f"results: {store.out / 'trials.jsonl'}\nsummary: {store.out / 'summary.json'}\nreport : {page} (and {md.name})"
    )
    return summary


def card_ap(card: dict, args) -> dict | None:
    """The card's AP at the report's reference setting: its full validation table when it has one,
    else the last validation during training (fewer clouds)."""
    views, points = getattr(args, "ref_views", 5), getattr(args, "ref_points", 2048)
    rows = [*card.get("evaluation", {}).get("views", []), *card.get("evaluation", {}).get("points", [])]
    match = [r for r in rows if r.get("views") == views and r.get("points") == points]
    return match[0] if match else card.get("val")


_stopped_by = [signal.SIGINT]  # the signal that stopped the run (for the exit code)


def _interrupt(signum, frame) -> None:
    # SIGTERM (docker stop, kill, a batch system) stops a run as Ctrl-C does: the runner kills its
    # workers on the way out and the folder stays resumable.
    _stopped_by[0] = signum
    raise KeyboardInterrupt


def view(parser: argparse.ArgumentParser, args) -> int:
    from .view import NoViews, write_view

    if not (args.out / "trials.jsonl").is_file():
        parser.error(f"--out {args.out}: not a results folder (no trials.jsonl)")
    if args.html is not None and not args.html.parent.is_dir():
        parser.error(f"--html {args.html}: its folder does not exist")
    try:
        print(write_view(args.out, args.html, args.trial))
    except KeyError as exc:
        parser.error(f"--trial: {exc.args[0]}")
    except NoViews as exc:
        print(f"error: {exc}", file=sys.stderr)
        return 2
    return 0


def main(argv: list[str] | None = None) -> int:
    signal.signal(signal.SIGTERM, _interrupt)
    signal.signal(signal.SIGINT, _interrupt)
    parser = build_parser()
    args = parser.parse_args(argv)
    for flag in ("workers", "trials", "scenes", "scene_objects", "clouds", "top_k", "max_objects"):
        if getattr(args, flag, None) is not None and getattr(args, flag) < 1:
            parser.error(f"--{flag.replace('_', '-')} must be at least 1")
    for flag in ("timeout", "prepare_timeout"):
        if getattr(args, flag, None) is not None and not getattr(args, flag) > 0:
            parser.error(f"--{flag.replace('_', '-')} must be a positive number of seconds")
    if getattr(args, "clearance", None) is not None and not args.clearance >= 0:
        parser.error("--clearance must be a non-negative number of metres")
    if getattr(args, "scale", None) is not None and not args.scale > 0:
        parser.error("--scale must be a positive number (metres per mesh unit)")
    if args.command == "view":
        return view(parser, args)
    if args.command == "report" and not (args.out / "trials.jsonl").is_file():
        # Checked before ResultsStore, which would create the folder and report on nothing.
        what = "holds no trial records (trials.jsonl)" if args.out.is_dir() else "no such folder"
        print(f"error: --out {args.out}: {what}; run a task with this --out first", file=sys.stderr)
        return 2
    backend = backend_from_args(parser, args) if args.command != "report" else None
    store = ResultsStore(args.out)
    if args.command == "report":
        old = store.load_json("summary.json", {})
        finish(store, old.get("service", {}), old.get("seed"))
        return 0
    tasks = ["ap", "single", "clutter"] if args.command == "all" else [args.command]
    store.log_command(["python", "-m", "evaluator", *(sys.argv[1:] if argv is None else argv)])
    try:
        with GraspClient(args.url) as client:
            info = client.wait_ready(timeout=args.wait_ready)
        card = info.get("model_card", {})
        # The card's AP was measured in process by the trainer: the report sets it beside ours.
        service = {
            "url": args.url,
            "model": card.get("name") or info.get("name"),
            "checkpoint_hash": info.get("checkpoint_hash"),
            "preliminary": card.get("preliminary"),
            "card_val": card_ap(card, args),
        }
        failed_objects = {}
        workers = {"workers": args.workers, "backend": backend, "progress": not args.no_progress}  # every phase's
        for name in tasks:
            task = importlib.import_module(TASKS[name])
            params = {**task.params(args), "seed": args.seed, "checkpoint_hash": service["checkpoint_hash"]}
            store.check_run(name, params)
            config = {**params, "url": args.url, "out": str(args.out)}
            specs = task.specs(args)
            unavailable = {}
            if hasattr(task, "objects_of"):  # a sim task: the objects its trials use are prepared before any starts
                used = {n for spec in specs for n in task.objects_of(spec)}
                used -= set(failed_objects)  # (`all`: an object that failed for one task is not tried again)
                todo = [o for o in resolve(args.objects, args.scale, args.max_objects) if o.name in used]
                failed_objects |= prepare(todo, store, timeout=args.prepare_timeout, **workers)
                for spec in specs:
                    reasons = [f"{n}: {failed_objects[n]}" for n in task.objects_of(spec) if n in failed_objects]
                    if reasons:
                        unavailable[spec["key"]] = "; ".join(reasons)
            counts = run_trials(
                name,
                TASKS[name],
                specs,
                config,
                store,
                timeout=args.timeout,
                unavailable=unavailable,
                **workers,
            )
            print(
                f"{name}: {counts['run']} run, {counts['skipped']} already done, {counts['errors']} error(s)",
                file=sys.stderr,
            )
    except (ServiceError, RunAborted) as exc:
        print(
            f"error: {exc}\nFinished trials are kept in {store.trials_path}; rerun the same command to resume.",
            file=sys.stderr,
        )
        return 3
    except KeyboardInterrupt:
        print(
            f"stopped: the workers are stopped; finished trials are kept in {store.trials_path}; "
            "rerun the same command to resume.",
            file=sys.stderr,
        )
        return 128 + _stopped_by[0]
    except (RunMismatch, ValueError, FileNotFoundError) as exc:
        print(f"error: {exc}", file=sys.stderr)
        return 2
    finish(store, service, args.seed)
    return 0


if __name__ == "__main__":
    sys.exit(main())
