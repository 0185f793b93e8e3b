"""A real Ray cluster on this machine, for the tests and bench/bench_cluster.py: a head node and
worker nodes, each a `ray start --block` process tree with its own CPUs, joined over TCP.

Ray will not keep a node on 127.0.0.1 (it swaps in the machine's network address), so the cluster
lives in a private network namespace of its own that has only a loopback device: every port Ray
binds and dials is loopback, and nothing reaches the network. Whatever talks to the cluster (the
driver: the evaluator or the builder with --backend ray, and the grasp service it calls) runs in
the same namespace through `run`, `popen` and `start_service`. Needs root (a network namespace) and Ray; `why_not()`
says what is missing. `stop()` ends every process the cluster started.

    with RayCluster(tmp_path, node_cpus=[1, 1]) as cluster:     # a head and one worker node
        cluster.run([sys.executable, "-m", "evaluator", ..., "--backend", "ray", "--address", cluster.address])
"""

from __future__ import annotations

import importlib.util
import os
import shutil
import signal
import subprocess
import sys
import tempfile
import time
from pathlib import Path

REPO = Path(__file__).resolve().parent.parent
RAY = Path(sys.executable).with_name("ray")
GCS_PORT = 6379  # in the cluster's own namespace: no other process can hold it


def why_not() -> str | None:
    """Why a cluster cannot start here (None: it can)."""
    if importlib.util.find_spec("ray") is None:
        return "Ray is not installed (the cluster extra: pip install '.[cluster]')"
    if os.geteuid() != 0 or not shutil.which("unshare") or not shutil.which("nsenter"):
        return "a private network namespace for the cluster needs root, unshare and nsenter"
    return None


class RayCluster:
    def __init__(self, log_dir: Path, node_cpus: list[int], env: dict[str, str] | None = None):
        """node_cpus: each node's CPUs, the head's first. `env`: more environment for the nodes
        (their workers inherit it) and for what `run` starts."""
        self.log_dir = Path(log_dir)
        self.log_dir.mkdir(parents=True, exist_ok=True)
        # Short: Ray's socket paths live under it and a Unix socket path has at most 107 bytes.
        self.temp_dir = tempfile.mkdtemp(prefix="ray-", dir="/tmp")
        self.address = f"127.0.0.1:{GCS_PORT}"
        self.env = {
            **os.environ,
            # the test modules (a task of the tests) import in Ray's workers as in this process
            "PYTHONPATH": os.pathsep.join([str(REPO), str(REPO / "tests"), os.environ.get("PYTHONPATH", "")]),
            "RAY_USAGE_STATS_ENABLED": "0",
            "RAY_GRACEFUL_SHUTDOWN_DRAIN_TIMEOUT_S": "1",
            "OMP_NUM_THREADS": "1",
            **(env or {}),
        }
        self.nodes: list[subprocess.Popen] = []
        # The namespace lives as long as this process does (a bounded sleep, should stop() never run).
        self.holder = subprocess.Popen(
            ["unshare", "--net", "sh", "-c", "ip link set lo up && echo up && exec sleep 7200"],
            stdout=subprocess.PIPE,
            text=True,
        )
        try:
            if self.holder.stdout.readline().strip() != "up":
                raise RuntimeError("could not bring up the cluster's loopback device")
            for i, cpus in enumerate(node_cpus):
                self._start_node(i, cpus)
        except BaseException:
            self.stop()
            raise

    def _in_namespace(self, argv: list[str]) -> list[str]:
        return ["nsenter", f"--net=/proc/{self.holder.pid}/ns/net", "--", *map(str, argv)]

    def _start_node(self, i: int, cpus: int) -> None:
        base = 20000 + 100 * i  # every node's ports apart from the others'
        ports = {
            "--node-manager-port": base,
            "--object-manager-port": base + 1,
            "--dashboard-agent-listen-port": base + 2,
            "--dashboard-agent-grpc-port": base + 3,
            "--runtime-env-agent-port": base + 4,
            "--metrics-export-port": base + 5,
            "--min-worker-port": base + 10,
            "--max-worker-port": base + 60,
        }
        role = ["--head", "--port", GCS_PORT, "--include-dashboard", "false"] if i == 0 else ["--address", self.address]
        argv = [RAY, "start", "--block", *role, "--node-ip-address", "127.0.0.1", "--num-cpus", cpus]
        argv += ["--object-store-memory", 100 * 2**20, "--temp-dir", self.temp_dir, "--disable-usage-stats"]
        argv += [str(x) for item in ports.items() for x in item]
        log = self.log_dir / f"ray-node-{i}.log"
        with open(log, "wb") as out:
            node = subprocess.Popen(
                self._in_namespace(argv), env=self.env, stdout=out, stderr=subprocess.STDOUT, start_new_session=True
            )
        self.nodes.append(node)
        deadline = time.monotonic() + 120
        while "Ray runtime started" not in log.read_text(errors="replace"):
            if node.poll() is not None or time.monotonic() > deadline:
                raise RuntimeError(f"Ray node {i} did not start:\n{log.read_text(errors='replace')[-3000:]}")
            time.sleep(0.2)

    def run(self, argv: list, timeout: float = 300, **env: str) -> subprocess.CompletedProcess:
        """Run a command in the cluster's namespace from the repository (stdout, stderr captured)."""
        return subprocess.run(
            self._in_namespace(argv),
            cwd=REPO,
            env={**self.env, **env},
            capture_output=True,
            text=True,
            timeout=timeout,
            check=False,
        )

    def popen(self, argv: list, log: Path, **env: str) -> subprocess.Popen:
        """Start a long-lived command (a service) in the cluster's namespace, its output into `log`."""
        with open(log, "wb") as out:
            return subprocess.Popen(
                self._in_namespace(argv), cwd=REPO, env={**self.env, **env}, stdout=out, stderr=subprocess.STDOUT
            )

    def start_service(self, log: Path) -> tuple[subprocess.Popen, str]:
        """`python -m service` (shipped checkpoint, 1 torch thread) in the namespace; (process, its URL).
        The caller waits for it (the evaluator's --wait-ready) and stops it."""
        port = 8000  # the namespace has no other server
        env = {"GDN_HOST": "127.0.0.1", "GDN_PORT": str(port), "GDN_TORCH_THREADS": "1", "GDN_LOG_LEVEL": "warning"}
        return self.popen([sys.executable, "-m", "service"], log, **env), f"http://127.0.0.1:{port}"

    def stop(self) -> None:
        """Stop the worker nodes, then the head; kill what is left of their process trees."""
        for node in reversed(self.nodes):
            if node.poll() is None:
                node.send_signal(signal.SIGTERM)
                try:
                    node.wait(30)
                except subprocess.TimeoutExpired:
                    pass
            try:
                os.killpg(node.pid, signal.SIGKILL)  # the node's own session: its raylet, agents, workers
            except ProcessLookupError:
                pass
            node.wait()
        for pid in self._leftovers():  # a worker that left the session still names the cluster's temp dir
            try:
                os.kill(pid, signal.SIGKILL)
            except ProcessLookupError:
                pass
        if self.holder.poll() is None:
            self.holder.kill()
        self.holder.wait()
        shutil.rmtree(self.temp_dir, ignore_errors=True)

    def _leftovers(self) -> list[int]:
        pids = []
        for proc in Path("/proc").iterdir():
            if proc.name.isdigit():
                try:
                    if self.temp_dir.encode() in (proc / "cmdline").read_bytes():
                        pids.append(int(proc.name))
                except OSError:
                    continue
        return pids

    def __enter__(self) -> RayCluster:
        return self

    def __exit__(self, *exc) -> None:
        self.stop()
