"""The evaluator's command line, run for real in subprocesses (issue 12 item 5): help that exits 0
and shows every default, and `report` refusing a folder that holds no run."""

from __future__ import annotations

import argparse
import subprocess
from pathlib import Path

from conftest import run_evaluator

from evaluator.__main__ import build_parser

REPO = Path(__file__).resolve().parent.parent


def evaluator(*args: str) -> subprocess.CompletedProcess:
    # A wide terminal keeps each option's help text on one line.
    return run_evaluator(*args, env={"COLUMNS": "1000"}, timeout=120)


def subcommands() -> dict[str, argparse.ArgumentParser]:
    (sub,) = [a for a in build_parser()._actions if isinstance(a, argparse._SubParsersAction)]
    return dict(sub.choices)


def test_every_subcommands_help_exits_0_and_shows_each_default():
    assert evaluator("--help").returncode == 0
    commands = subcommands()
    assert {"ap", "single", "clutter", "all", "report"} <= set(commands)
    for name, parser in commands.items():
        run = evaluator(name, "--help")
        assert run.returncode == 0, (name, run.stderr)
        # One entry per option: its line, plus the next when a long flag pushes the text below it.
        entries = run.stdout.split("\n  -")
        for action in parser._actions:
            if not action.option_strings or action.default in (None, False, argparse.SUPPRESS):
                continue
            flag = action.option_strings[0]  # the help line starts with it (--x, --no-x for a boolean pair)
            (line,) = [" ".join(x.split()) for x in entries if x.startswith((flag[1:] + " ", flag[1:] + ","))]
            assert "default" in line, f"{name} {flag}: no default in its help: {line!r}"
            if "%(default)" in (action.help or "") or "(default" not in (action.help or ""):
                assert str(action.default) in line, f"{name} {flag}: default {action.default!r} not shown"


def test_report_on_a_folder_without_a_run_exits_2_naming_out(tmp_path):
    missing = tmp_path / "no_such_run"
    run = evaluator("report", "--out", str(missing))
    assert run.returncode == 2
    errors = [x for x in run.stderr.splitlines() if x.startswith("error:")]
    assert len(errors) == 1 and "--out" in errors[0] and str(missing) in errors[0] and "no such folder" in errors[0]
    assert not missing.exists()  # not created, so no empty report either
    empty = tmp_path / "empty"
    empty.mkdir()
    run = evaluator("report", "--out", str(empty))
    assert run.returncode == 2 and "--out" in run.stderr and "trials.jsonl" in run.stderr
    assert list(empty.iterdir()) == []


def test_clearance_shows_the_protocols_value_and_a_negative_one_exits_2_naming_it():
    from evaluator.grasping import CLEARANCE

    run = evaluator("single", "--help")
    (line,) = [" ".join(x.split()) for x in run.stdout.split("\n  -") if x.startswith("-clearance ")]
    assert f"the protocol's, {CLEARANCE}" in line
    run = evaluator("single", "--clearance", "-0.001", "--url", "http://127.0.0.1:9")
    assert run.returncode == 2 and "--clearance must be a non-negative number" in run.stderr, run.stderr
