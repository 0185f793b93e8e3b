"""The results folder: one JSON line per trial, atomic JSON files, and what a resume needs.

Layout of OUT/:
    trials.jsonl   one record per finished trial (all tasks), appended and fsynced as it ends
    run.json       the parameters each task ran with; a rerun must match them to resume
    commands.txt   every invocation on this folder, with its time
    summary.json   the figures, recomputed from trials.jsonl at the end of every run
    report.md, report.html, images/
    views/         the posted cloud and returned grasps of each pictured single trial (evaluator.view)
    view.html      the 3D view of them, written with the report and by `python -m evaluator view`
A record's `key` ("single/00042") names the trial; a rerun with the same OUT skips keys that are
already there, so an interrupted run goes on where it stopped. An error record says what kind of
error it was (`error`) and how often the trial ran (`runs`): a trial that timed out or whose
worker crashed is run once more by a rerun (`needs_rerun`), one whose object could not be prepared
is run as soon as the object prepares; the others are final.
"""

from __future__ import annotations

import json
import os
import shlex
import time
from pathlib import Path

from model.fileio import jsonable, write_json_atomic

# Error kinds of a record (its `error` field).
EXCEPTION = "exception"  # the trial raised (a broken mesh, a rejected request, a bug)
TIMEOUT = "timeout"  # the trial ran past its time budget and its worker was killed
CRASH = "crash"  # the worker process died (a simulator segfault)
PREPARE = "prepare"  # the trial's object could not be prepared: the trial did not run
SCENE = "scene"  # the world could not set the trial up (the object would not rest in the workspace)
RETRIED_ERRORS = (TIMEOUT, CRASH)  # not the trial's own doing: a rerun tries them again ...
MAX_RUNS = 2  # ... once


def error_record(kind: str, reason: str, **fields) -> dict:
    """The fields of an error record (the runner adds the spec's)."""
    return {"outcome": "error", "error": kind, "reason": reason, **fields}


def first_line(text: str, limit: int = 120) -> str:
    """A reason as tables show it: its first line, cut to `limit` characters."""
    return (text.splitlines() or [""])[0][:limit]


def verdict(record: dict) -> str:
    """How a trial or attempt ended, in words: "success", or the outcome and its reason's first line."""
    if record["outcome"] == "success":
        return "success"
    return f"{record['outcome']}: {first_line(record.get('reason', '?'))}"


def touched_counts(attempts: list[dict]) -> dict[str, int]:
    """Of the attempts that touched something before closing: how many touched the target, a
    neighbour (another object), the table or the tray (an attempt that touched two counts in both)."""
    counts: dict[str, int] = {}
    for a in attempts:
        for kind in sorted({"neighbour" if t.startswith("object ") else t for t in a.get("touched", ())}):
            counts[kind] = counts.get(kind, 0) + 1
    return counts


def closed_on_counts(attempts: list[dict]) -> dict[str, int]:
    """Of the empty grasps that say what the fingers closed on: how many had a finger on the tray, on a
    neighbour, on the table, or on the target alone (the other finger met nothing: the target slipped
    away or was missed); a grasp with fingers on two of these counts in both."""
    counts: dict[str, int] = {}
    for a in attempts:
        if a.get("closed_on") is None:
            continue
        on = {"neighbour" if t.startswith("object ") else t for finger in a["closed_on"] for t in finger} - {"target"}
        for kind in sorted(on) or ["target or nothing"]:
            counts[kind] = counts.get(kind, 0) + 1
    return counts


def warning_counts(attempts: list[dict]) -> dict[str, int]:
    """How many attempts used an answer the service gave with each warning (`Attempt.warnings`)."""
    counts: dict[str, int] = {}
    for a in attempts:
        for code in a.get("warnings", ()):
            counts[code] = counts.get(code, 0) + 1
    return dict(sorted(counts.items()))


# A contact point farther than this from every posted point was on a surface the camera did not see
# (the posted clouds' points lie a few mm apart on what it saw).
UNSEEN_CONTACT = 0.005  # m


def unseen_contacts(attempts: list[dict]) -> dict[str, int]:
    """Of the contact failures that say where they touched: how many touched a surface the camera did not see."""
    where = [a["contact_unseen_by"] for a in attempts if a.get("contact_unseen_by") is not None]
    return {"contacts": len(where), "unseen": sum(d > UNSEEN_CONTACT for d in where)}


def needs_rerun(record: dict) -> bool:
    """A stored record that a rerun runs again: a timeout or crash not yet retried, or a trial
    that waited for its object's preparation (it runs once the object prepares)."""
    if record.get("outcome") != "error":
        return False
    if record.get("error") == PREPARE:
        return True
    return record.get("error") in RETRIED_ERRORS and record.get("runs", 1) < MAX_RUNS


class RunMismatch(ValueError):
    """OUT holds a run made with other parameters: resuming it would mix two experiments."""


class ResultsStore:
    def __init__(self, out: Path):
        self.out = Path(out)
        self.out.mkdir(parents=True, exist_ok=True)
        self.trials_path = self.out / "trials.jsonl"
        self.run_path = self.out / "run.json"
        self.images = self.out / "images"

    def records(self, task: str | None = None) -> list[dict]:
        """All finished records (of one task), sorted by key; a torn last line (a kill mid-write) is skipped."""
        found: dict[str, dict] = {}
        if self.trials_path.exists():
            for line in self.trials_path.read_text().splitlines():
                try:
                    record = json.loads(line)
                except json.JSONDecodeError:
                    continue
                if task is None or record.get("task") == task:
                    found[record["key"]] = record  # a later line for a key wins
        return [found[k] for k in sorted(found)]

    def done_keys(self, task: str | None = None) -> set[str]:
        """Keys of final records (those a rerun does not run again)."""
        return {r["key"] for r in self.records(task) if not needs_rerun(r)}

    def append(self, record: dict) -> None:
        line = json.dumps(jsonable(record), sort_keys=True)
        # A torn line from a killed run must not glue onto this one: start on a fresh line.
        with open(self.trials_path, "a+b") as f:
            torn = False
            if f.seek(0, os.SEEK_END) > 0:
                f.seek(-1, os.SEEK_END)
                torn = f.read(1) != b"\n"
            f.write((("\n" if torn else "") + line + "\n").encode())
            f.flush()
            os.fsync(f.fileno())

    def check_run(self, task: str, params: dict) -> None:
        """Record a task's parameters, or refuse to resume with different ones."""
        runs = json.loads(self.run_path.read_text()) if self.run_path.exists() else {}
        params = jsonable(params)
        if task in runs and runs[task] != params:
            diff = {
                k: (runs[task].get(k), params.get(k))
                for k in set(runs[task]) | set(params)
                if runs[task].get(k) != params.get(k)
            }
            raise RunMismatch(
                f"{self.out} holds a '{task}' run with other parameters (stored, given): {diff}. "
                f"Use another --out folder, or the same parameters to resume."
            )
        runs[task] = params
        write_json_atomic(self.run_path, runs, sort_keys=True)

    def log_command(self, argv: list[str]) -> None:
        """Append the invocation to commands.txt: the report names the commands that made it."""
        with open(self.out / "commands.txt", "a") as f:
            f.write(f"{time.strftime('%Y-%m-%dT%H:%M:%S')}  {shlex.join(argv)}\n")

    def commands(self) -> list[str]:
        path = self.out / "commands.txt"
        return path.read_text().splitlines() if path.exists() else []

    def load_json(self, name: str, default=None):
        path = self.out / name
        return json.loads(path.read_text()) if path.exists() else default
