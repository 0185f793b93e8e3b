"""Runs trials in worker processes, so a crash or a hang costs one trial, not the run.

A task is a module with two functions:
    setup(config: dict) -> ctx            once per worker process (simulator, HTTP client, ...)
    run_trial(ctx, spec: dict) -> dict    one trial; returns the record's fields (outcome, ...)
Each spec has a unique `key` and everything the trial needs, its seed included, so the outcome
depends on the spec alone, never on which worker ran it or in what order: that is what makes a
run deterministic under --seed and resumable by key.

The workers (evaluator.backends.fan_out: spawned processes of this machine, or Ray actors with
--backend ray) are kept for many trials. The parent kills a worker whose trial passes the timeout, notices one that
died (a simulator segfault), records that trial as an error with the reason, and starts a fresh
worker. An exception inside a trial is an error record too. A ServiceError (the service went
away) stops the run instead: it is not the trial's fault, so that trial is not recorded and a
rerun retries it. Records carry `runs` (how often the trial ran); a rerun runs a timed-out or
crashed trial once more (results.needs_rerun). An interrupt (Ctrl-C, or SIGTERM turned into one
by the CLI) kills every worker before it propagates, so no process outlives the run and the
folder stays resumable. Local workers ignore SIGINT and SIGTERM themselves (Ctrl-C reaches the
whole process group): the parent decides, so an interrupted trial is simply not recorded, never a crash.
"""

from __future__ import annotations

from contextlib import closing

from tqdm import tqdm

from . import backends
from .backends import ON_THIS_MACHINE, Backend, RunAborted, fan_out
from .client import ServiceError
from .results import CRASH, EXCEPTION, PREPARE, TIMEOUT, ResultsStore, error_record

__all__ = ["RunAborted", "run_trials"]


def _full_record(task: str, spec: dict, record: dict) -> dict:
    # The spec comes first so a record always says what was asked, whatever the trial returned.
    return {"task": task, **{k: v for k, v in spec.items() if not k.startswith("_")}, **record}


def run_trials(
    task: str,
    task_module: str,
    specs: list[dict],
    config: dict,
    store: ResultsStore,
    workers: int = 1,
    timeout: float = 300.0,
    progress: bool = True,
    timeout_flag: str = "--timeout",
    unavailable: dict[str, str] | None = None,
    rerun_all: bool = False,
    backend: Backend = ON_THIS_MACHINE,
) -> dict:
    """Run the specs without a final record in the store; returns counts {run, skipped, errors}.

    `unavailable` maps keys of specs that cannot run (their object failed preparation) to the
    reason: those are recorded as errors of kind `prepare` without running. `timeout_flag` is the
    CLI flag that sets `timeout`, named in a timeout's reason. `rerun_all`: run every spec given,
    whatever the store holds (the preparation passes only the objects that still need it).
    `backend`: where the workers run (evaluator.backends: this machine's processes, or Ray)."""
    stored = {r["key"]: r for r in store.records(task)}
    done = set() if rerun_all else store.done_keys(task)
    unavailable = unavailable or {}
    todo = [s for s in specs if s["key"] not in done]
    counts = {"run": 0, "skipped": len(specs) - len(todo), "errors": 0}
    for spec in [s for s in todo if s["key"] in unavailable]:
        record = error_record(PREPARE, unavailable[spec["key"]], runs=0)
        old = stored.get(spec["key"], {})
        if (old.get("error"), old.get("reason")) == (PREPARE, record["reason"]):  # recorded so by an earlier run
            counts["skipped"] += 1
        else:
            store.append(_full_record(task, spec, record))
            counts["errors"] += 1
    todo = [s for s in todo if s["key"] not in unavailable]
    if not todo:
        return counts
    runs = {s["key"]: stored.get(s["key"], {}).get("runs", 0) + 1 for s in todo}
    bar = tqdm(
        total=len(specs),
        initial=len(specs) - len(todo),
        desc=task,
        unit="trial",
        disable=not progress,
        dynamic_ncols=True,
    )

    def finish(spec: dict, record: dict) -> None:
        store.append(_full_record(task, spec, {**record, "runs": runs[spec["key"]]}))
        counts["run"] += 1
        counts["errors"] += record.get("outcome") == "error"
        bar.update(1)
        if record.get("outcome") == "error":
            bar.write(f"{spec['key']}: error: {record.get('reason')}")

    ended_trials = fan_out(
        todo,
        task_module,
        config,
        backend=backend,
        workers=workers,
        timeout=timeout,
        abort_on=(ServiceError,),
        name=task,
    )
    try:
        with closing(ended_trials):  # leaving early (an interrupt, an abort) stops every worker
            for ended in ended_trials:
                if ended.kind == backends.DONE:
                    record = ended.value
                elif ended.kind == backends.RAISED:
                    record = error_record(EXCEPTION, ended.value, traceback=ended.traceback)
                elif ended.kind == backends.CRASH:
                    record = error_record(CRASH, ended.value)
                else:  # backends.TIMEOUT
                    record = error_record(TIMEOUT, f"timeout: took more than {timeout:.0f} s ({timeout_flag})")
                if ended.seconds is not None:
                    record.setdefault("timings", {})["trial_s"] = ended.seconds
                finish(ended.job, record)
    finally:
        bar.close()
    return counts
