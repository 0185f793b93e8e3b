"""Where a batch job's work runs: worker processes on this machine (the default) or Ray actors on a cluster.

The evaluator's trials (runner.run_trials) and the dataset builder's objects (build_dataset.build)
fan out through `fan_out`, so both behave the same on either backend. A job's task is a module with
    setup(config: dict) -> ctx           once per worker
    run_trial(ctx, job) -> result        one job
`fan_out` keeps `workers` long-lived workers, gives each one job at a time and yields an `Ended` per
job as it finishes, whichever worker ran it: what run_trial returned, the exception it raised, a
worker that died under it (a simulator segfault: CRASH) or one killed for running past `timeout`
(TIMEOUT). A dead or killed worker is replaced by a fresh one and the run goes on. An exception of
an `abort_on` class (the service went away: not the job's fault), a setup that fails, or a worker
that dies while starting stops the run with RunAborted; the job it ran is then not reported, so a
rerun runs it again. Leaving the loop early (an interrupt, an abort, a consumer that stops
iterating) kills every worker: none outlives the run.

    local   `workers` spawned processes of this machine (not forked: PyBullet and HTTP connections do
            not survive a fork well). They ignore SIGINT and SIGTERM: the parent decides when a run stops.
    ray     `workers` Ray actors (one CPU each, spread over the nodes) of the cluster at `--address`
            (default: RAY_ADDRESS, else the cluster this machine is a node of, else a Ray instance
            started here for the run: ray.init's rules). The actors take the run's GDN_* and
            OMP_NUM_THREADS variables. Every node needs the project installed (`pip install
            .[cluster,eval]`) and the results or dataset folder (and GDN_WORLD_CACHE) on paths that
            all of them share. Needs the `cluster` extra; the local backend never imports Ray.
"""

from __future__ import annotations

import argparse
import importlib
import multiprocessing as mp
import os
import signal
import time
import traceback
from collections.abc import Iterator
from dataclasses import dataclass
from multiprocessing.connection import wait as wait_for_connections
from typing import Any

LOCAL, RAY = "local", "ray"
BACKENDS = (LOCAL, RAY)
# How a job ended (Ended.kind).
DONE = "done"  # run_trial returned: Ended.value is what it returned
RAISED = "raised"  # run_trial raised: Ended.value is "Type: message", Ended.traceback the traceback
CRASH = "crash"  # the worker died while running it: Ended.value says how
TIMEOUT = "timeout"  # it ran past `timeout` and its worker was killed

_SPAWN = mp.get_context("spawn")
# The settings a Ray actor takes from the run's environment, as a local worker inherits them: the
# project's (GDN_WORLD_CACHE, ...) and the thread count. The rest is the node's own.
FORWARDED_ENV = ("GDN_", "OMP_NUM_THREADS")


class RunAborted(RuntimeError):
    """The run stopped for a reason that is not one job's fault (the service went away, a worker
    could not set up); the job it was running is not reported, so a rerun runs it again."""


@dataclass(frozen=True)
class Backend:
    name: str = LOCAL
    address: str | None = None  # the Ray cluster's (ray only)


ON_THIS_MACHINE = Backend()  # the default: local processes


@dataclass
class Ended:
    job: Any
    kind: str  # DONE, RAISED, CRASH or TIMEOUT
    value: Any
    seconds: float | None = None  # time spent in run_trial (DONE, RAISED)
    traceback: str | None = None  # RAISED


def add_backend_arguments(parser: argparse.ArgumentParser) -> None:
    """--backend and --address: the evaluator's and the dataset builder's one pair of flags."""
    parser.add_argument(
        "--backend",
        choices=BACKENDS,
        default=LOCAL,
        help="where the workers run: processes on this machine, or Ray actors on a cluster (the cluster "
        "extra) (default: %(default)s)",
    )
    parser.add_argument(
        "--address",
        default=None,
        help="the Ray cluster to use with --backend ray, HOST:PORT of its head (default: RAY_ADDRESS, else the "
        "cluster this machine is a node of, else a Ray instance started here for the run)",
    )


def backend_from_args(parser: argparse.ArgumentParser, args) -> Backend:
    """The Backend the flags ask for; a clear error (the flag's name) when they cannot be honoured."""
    if args.address is not None and args.backend != RAY:
        parser.error("--address is a Ray cluster's address: it needs --backend ray")
    if args.backend == RAY:
        try:
            import ray  # noqa: F401
        except ImportError:
            parser.error(
                "--backend ray needs Ray, which is not installed: pip install '.[cluster]' "
                "(or leave --backend out to run on this machine's processes)"
            )
    return Backend(args.backend, args.address)


class _Session:
    """A worker's side, on either backend: the task's context, and one job at a time. Every answer
    is a (kind, payload) pair that the parent reads."""

    def __init__(self, task_module: str, config: dict, abort_on: tuple[type[BaseException], ...]):
        self.task_module, self.config, self.abort_on = task_module, config, abort_on

    def start(self) -> tuple[str, Any]:
        try:
            self.task = importlib.import_module(self.task_module)
            self.ctx = self.task.setup(self.config)
        except self.abort_on as exc:
            return "abort", str(exc)
        except Exception:  # a broken setup fails every job: report it once, clearly
            return "setup_error", traceback.format_exc(limit=5)
        return "ready", None

    def run(self, job) -> tuple[str, Any]:
        start = time.perf_counter()
        try:
            result = self.task.run_trial(self.ctx, job)
        except self.abort_on as exc:
            return "abort", str(exc)
        except Exception as exc:
            text = f"{type(exc).__name__}: {exc}"
            return RAISED, (text, traceback.format_exc(limit=8), time.perf_counter() - start)
        return DONE, (result, time.perf_counter() - start)


def _serve(conn, task_module: str, config: dict, abort_on) -> None:
    """A local worker process: a _Session driven over a pipe."""
    for signum in (signal.SIGINT, signal.SIGTERM):  # the parent decides when a run stops
        signal.signal(signum, signal.SIG_IGN)
    session = _Session(task_module, config, abort_on)
    answer = session.start()
    conn.send(answer)
    if answer[0] != "ready":
        return
    while (job := conn.recv()) is not None:
        conn.send(session.run(job))


class _Worker:
    """What the parent knows of one worker, whichever backend runs it."""

    def __init__(self):
        self.ready = False
        self.job = None
        self.started = 0.0
        self.jobs_run = 0

    def give(self, job) -> None:
        self.job, self.started = job, time.monotonic()


class _LocalWorker(_Worker):
    def __init__(self, task_module: str, config: dict, abort_on):
        super().__init__()
        self.conn, child = _SPAWN.Pipe()
        self.process = _SPAWN.Process(target=_serve, args=(child, task_module, config, abort_on), daemon=True)
        self.process.start()
        child.close()

    def give(self, job) -> None:
        super().give(job)
        self.conn.send(job)

    def death_reason(self) -> str:
        # The pipe can report EOF before the dead process is reaped; join so the exit code is known.
        self.process.join(timeout=5)
        return f"worker process died (exit code {self.process.exitcode}; simulator crash?)"

    def stop(self, kill: bool = False) -> None:
        if kill:
            self.process.kill()
        else:
            try:
                self.conn.send(None)
            except (BrokenPipeError, OSError):
                pass
        self.process.join(timeout=5)
        if self.process.is_alive():
            self.process.kill()
            self.process.join()
        self.conn.close()


class _LocalPool:
    def start(self, task_module: str, config: dict, abort_on) -> _LocalWorker:
        return _LocalWorker(task_module, config, abort_on)

    def answers(self, workers: list[_LocalWorker], timeout: float) -> list[tuple[_LocalWorker, str, Any]]:
        """(worker, kind, payload) of every worker that answered or died within `timeout` seconds."""
        ready = wait_for_connections([w.conn for w in workers] + [w.process.sentinel for w in workers], timeout)
        found = []
        for w in workers:
            if w.conn in ready:
                try:
                    found.append((w, *w.conn.recv()))
                except (EOFError, OSError):
                    found.append((w, "died", w.death_reason()))
            elif w.process.sentinel in ready and not w.process.is_alive():
                found.append((w, "died", w.death_reason()))
        return found


class _RayWorker(_Worker):
    def __init__(self, actor_class, task_module: str, config: dict, abort_on):
        super().__init__()
        env = {k: v for k, v in os.environ.items() if k.startswith(FORWARDED_ENV)}
        options = {"scheduling_strategy": "SPREAD", "runtime_env": {"env_vars": env}}
        self.actor = actor_class.options(**options).remote(task_module, config, abort_on)
        self.pending = self.actor.start.remote()  # the answer it owes: to start, then to each job

    def give(self, job) -> None:
        super().give(job)
        self.pending = self.actor.run.remote(job)

    def stop(self, kill: bool = False) -> None:
        import ray

        ray.kill(self.actor, no_restart=True)  # an actor holds nothing to flush: stopping is killing


class _RayPool:
    def __init__(self, address: str | None):
        import ray

        self.ray = ray
        if not ray.is_initialized():
            # ray.init installs its own SIGTERM handler; the caller's (the evaluator turns SIGTERM
            # into an interrupt that stops the workers) must stay in force.
            handlers = {s: signal.getsignal(s) for s in (signal.SIGINT, signal.SIGTERM)}
            ray.init(address=address, log_to_driver=False, logging_level="WARNING")
            for signum, handler in handlers.items():
                signal.signal(signum, handler)
        self.actor_class = ray.remote(num_cpus=1, max_restarts=0)(_Session)

    def start(self, task_module: str, config: dict, abort_on) -> _RayWorker:
        return _RayWorker(self.actor_class, task_module, config, abort_on)

    def answers(self, workers: list[_RayWorker], timeout: float) -> list[tuple[_RayWorker, str, Any]]:
        owed = {w.pending: w for w in workers if w.pending is not None}
        if not owed:
            return []
        ready, _ = self.ray.wait(list(owed), num_returns=1, timeout=timeout)
        if ready:  # and every other answer that is in already
            ready, _ = self.ray.wait(list(owed), num_returns=len(owed), timeout=0)
        found = []
        for ref in ready:
            w = owed[ref]
            w.pending = None
            try:
                found.append((w, *self.ray.get(ref)))
            except self.ray.exceptions.RayError as exc:  # the actor died (a segfault, its node went away)
                why = (str(exc).strip().splitlines() or [type(exc).__name__])[0][:300]
                found.append((w, "died", f"worker process died (Ray: {why}; simulator crash?)"))
        return found


def fan_out(
    jobs: list,
    task_module: str,
    config: dict,
    *,
    backend: Backend = ON_THIS_MACHINE,
    workers: int = 1,
    timeout: float | None = None,
    abort_on: tuple[type[BaseException], ...] = (),
    max_jobs_per_worker: int | None = None,
    name: str = "run",
) -> Iterator[Ended]:
    """Run every job on `workers` workers of `backend`; yields an Ended per job, in the order they
    finish. `timeout`: seconds a job may run before its worker is killed (None: no limit).
    `max_jobs_per_worker`: a worker is replaced after that many jobs (bounds a leak's growth).
    `name` names the run in RunAborted's message. Close the generator (or let it finish) to stop
    the workers; run it under contextlib.closing when the loop may be left early."""
    pool = _RayPool(backend.address) if backend.name == RAY else _LocalPool()
    queue = list(reversed(jobs))  # pop() from the end keeps the job order
    slots: list[_Worker] = []
    try:
        for _ in range(min(workers, len(jobs))):  # inside the try: an interrupt here stops those started
            slots.append(pool.start(task_module, config, abort_on))
        while queue or any(w.job is not None for w in slots):
            for w in slots:
                if w.ready and w.job is None and queue:
                    w.give(queue.pop())
            ended: list[tuple[_Worker, Ended | None]] = []  # None: the worker must be replaced
            for w, kind, payload in pool.answers(slots, 1.0):
                job, w.job = w.job, None
                if kind == "ready":
                    w.ready = True
                elif kind in (DONE, RAISED):
                    w.jobs_run += 1
                    seconds = payload[-1]
                    if kind == DONE:
                        ended.append((w, Ended(job, DONE, payload[0], seconds)))
                    else:
                        ended.append((w, Ended(job, RAISED, payload[0], seconds, traceback=payload[1])))
                elif kind == "abort":
                    raise RunAborted(payload)
                elif kind == "setup_error":
                    raise RunAborted(f"{name}: worker setup failed:\n{payload}")
                elif not w.ready:  # died
                    raise RunAborted(f"{name}: a worker died while starting ({payload})")
                else:
                    ended.append((w, Ended(job, CRASH, payload) if job is not None else None))
            for w in slots:
                if w.job is not None and timeout is not None and time.monotonic() - w.started > timeout:
                    ended.append((w, Ended(w.job, TIMEOUT, f"ran past {timeout:.0f} s")))
            for w, end in ended:
                dead = end is None or end.kind in (CRASH, TIMEOUT)
                if dead or (max_jobs_per_worker is not None and w.jobs_run >= max_jobs_per_worker):
                    w.job = None
                    w.stop(kill=dead)
                    if queue:  # a fresh one in its place
                        slots[slots.index(w)] = pool.start(task_module, config, abort_on)
                    else:
                        slots.remove(w)
                if end is not None:
                    yield end
    except BaseException:  # an interrupt, an abort, a closed generator: no worker may outlive the run
        for w in slots:
            w.stop(kill=True)
        raise
    for w in slots:
        w.stop()
