"""Service benchmark: the evaluator's request mix end to end, stage by stage, against the previous
post-processing and, with --peer, another service with the same /detect contract; /detect/batch
against single requests at every batch size; torch threads beside a CPU-bound neighbour; extras.

    python bench/bench_service.py [--reps 15] [--scenes 8 | --clouds box] [--peer URL] [--neighbour]
                                  [--threads N] [--device cuda] [--batch-reps 2] [--no-previous] [--extras]

Starts a real server process (`python -m service`, shipped checkpoint, the service's default
thread settings unless --threads, GDN_DEVICE from --device) and posts with the evaluator's own
client (evaluator.client.GraspClient: raw float32 bodies, options in the query string):
- scene: what `single --seed 21` posts (the object and the table around it, ~9k points, rendered
  by evaluator.grasping.render_scene_cloud; `--clouds box`: seeded 9,000-point box scenes
  instead, no PyBullet), top_k 50, collision_check, the evaluator's workspace crop;
- plain: a 2048-point box_scene, top_k 10, no options.
Each stage is the server's own timing of that request (parse, queue, preprocess, network,
decode+NMS+widths, collision); encode+transfer is the round trip less the server's total. The
previous post-processing (tests/reference_postprocess.py, as bench_postprocess.py runs it) is
timed in this process on the same clouds (on the CPU), interleaved with the current one, and
swapped into the round trip for the previous end-to-end figure. --peer URL posts the same
requests to that service, interleaved with ours (Contact-GraspNet cannot be installed here; any
URL that answers POST /detect as ours does works, e.g. a second instance of this service, or one
started from an earlier commit's tree: its ratio is the speed-up measured in the same run).
--neighbour compares thread settings, one server each, in rounds alone and beside a CPU-bound
process, alternating. The machine may be busy: compare the ratios, which are measured in the
same run. Prints figures; never passes or fails on time.
"""

from __future__ import annotations

import argparse
import json
import multiprocessing as mp
import os
import signal
import sys
import tempfile
import threading
import time
from contextlib import contextmanager
from pathlib import Path

import httpx
import numpy as np

# As the service runs torch and numpy (service/__init__.py): set before either is imported.
os.environ.setdefault("OMP_WAIT_POLICY", "PASSIVE")
os.environ.setdefault("OPENBLAS_NUM_THREADS", "1")
REPO = Path(__file__).resolve().parent.parent
sys.path.insert(0, str(REPO / "tests"))
sys.path.insert(0, str(REPO / "bench"))
from conftest import box_scene, start_server  # noqa: E402  (the tests' live-server helper)

from evaluator.client import GraspClient, ServiceError  # noqa: E402


def pct(samples: list[float], q: float) -> float:
    return float(np.percentile(samples, q)) * 1e3


DETECTOR_STAGES = ("preprocess_s", "network_s", "decode_nms_s")


def latency(http: httpx.Client, detector, cloud: np.ndarray, reps: int) -> tuple[dict, dict]:
    """Round-trip times per form, and per HTTP request what it added: the round trip less the
    detector's own stages as the server timed them in that request (robust to a noisy CPU)."""
    json_body = json.dumps({"points": cloud.tolist(), "top_k": 10}).encode()  # a client encodes once
    raw_body = cloud.astype("<f4").tobytes()
    forms = {
        "in-process Detector.detect": lambda: detector.detect(cloud, top_k=10),
        "HTTP JSON": lambda: http.post(
            "/detect", content=json_body, headers={"content-type": "application/json"}
        ).json(),
        "HTTP float32": lambda: http.post(
            "/detect", params={"top_k": 10}, content=raw_body, headers={"content-type": "application/octet-stream"}
        ).json(),
    }
    times: dict[str, list[float]] = {name: [] for name in forms}
    added: dict[str, list[float]] = {name: [] for name in forms if name.startswith("HTTP")}
    for _ in range(3):  # warm caches and connections
        for run in forms.values():
            run()
    for _ in range(reps):
        for name, run in forms.items():
            t0 = time.perf_counter()
            result = run()
            elapsed = time.perf_counter() - t0
            times[name].append(elapsed)
            if name in added:
                added[name].append(elapsed - sum(result["timings"][k] for k in DETECTOR_STAGES))
    return times, added


def throughput(url: str, cloud: np.ndarray, clients: int, seconds: float) -> tuple[float, int, float]:
    body = json.dumps({"points": cloud.tolist(), "top_k": 10}).encode()
    done, refused, latencies = [0], [0], []
    lock = threading.Lock()
    stop = time.perf_counter() + seconds

    def client():
        with httpx.Client(base_url=url, timeout=120) as http:
            while time.perf_counter() < stop:
                t0 = time.perf_counter()
                status = http.post("/detect", content=body, headers={"content-type": "application/json"}).status_code
                with lock:
                    if status == 200:
                        done[0] += 1
                        latencies.append(time.perf_counter() - t0)
                    else:
                        refused[0] += 1

    started = time.perf_counter()
    threads = [threading.Thread(target=client) for _ in range(clients)]
    for t in threads:
        t.start()
    for t in threads:
        t.join()
    return done[0] / (time.perf_counter() - started), refused[0], pct(latencies, 50) if latencies else float("nan")


def batch_vs_singles(http: httpx.Client, clouds: list[np.ndarray], reps: int) -> list[tuple[int, float, float]]:
    """(batch size, seconds per cloud in one /detect/batch, seconds per cloud posted one by one), at
    every size from 1 to len(clouds), the two forms interleaved; medians over `reps`."""
    bodies = [json.dumps({"points": c.tolist(), "top_k": 10}).encode() for c in clouds]
    headers = {"content-type": "application/json"}
    rows = []
    for size in range(1, len(clouds) + 1):
        batch = json.dumps({"clouds": [c.tolist() for c in clouds[:size]], "top_k": 10}).encode()
        t_batch, t_single = [], []
        for _ in range(reps):
            t0 = time.perf_counter()
            assert http.post("/detect/batch", content=batch, headers=headers).status_code == 200
            t_batch.append((time.perf_counter() - t0) / size)
            t0 = time.perf_counter()
            for body in bodies[:size]:
                assert http.post("/detect", content=body, headers=headers).status_code == 200
            t_single.append((time.perf_counter() - t0) / size)
        rows.append((size, float(np.median(t_batch)), float(np.median(t_single))))
    return rows


# The evaluator's request (evaluator.grasping.attempt): its workspace box, the table cut at its clearance.
SCENE_TOP_K, PLAIN_TOP_K = 50, 10
STAGES = (
    ("parse", "parse_s"),
    ("queue", "queue_s"),
    ("preprocess", "preprocess_s"),
    ("network", "network_s"),
    ("decode+NMS+widths", "decode_nms_s"),
    ("collision", "collision_s"),
)


def scene_options() -> dict:
    from evaluator.world.camera import TABLE_CLEARANCE, WORKSPACE

    lo, hi = WORKSPACE
    return {
        "top_k": SCENE_TOP_K,
        "collision_check": True,
        "workspace_min": [lo[0], lo[1], TABLE_CLEARANCE],
        "workspace_max": hi,
    }


def mix_requests(scene_clouds: list[np.ndarray], plain: int = 2) -> list[tuple[str, np.ndarray, dict]]:
    """(kind, cloud, options): the scene clouds with the evaluator's options, then `plain` 2048-point box scenes."""
    options = scene_options()
    return [("scene", c, options) for c in scene_clouds] + [
        ("plain", box_scene(2048, seed=s), {"top_k": PLAIN_TOP_K}) for s in range(plain)
    ]


def box_scene_clouds(n: int) -> list[np.ndarray]:
    """Seeded stand-ins for the evaluator's clouds, without PyBullet: 9,000-point box scenes."""
    return [box_scene(9000, seed=100 + i) for i in range(n)]


def measure_mix(clients: dict, requests: list, reps: int, each_round=None, warmup: bool = True) -> dict:
    """{(client name, kind): [(round trip s, the server's timings), ...]}: every request to every
    client in turn (GraspClient.detect), `reps` rounds after one warm-up round (unless not
    `warmup`); `each_round(rep)` runs after each counted round (in-process work interleaved)."""
    out: dict = {}
    for rep in range(0 if warmup else 1, reps + 1):
        for kind, cloud, options in requests:
            for name, client in clients.items():
                d = client.detect(cloud, **options)
                if rep:
                    out.setdefault((name, kind), []).append((d.latency_s, d.server_timings))
        if rep and each_round is not None:
            each_round(rep)
    return out


def stage_samples(samples: list) -> dict[str, list[float]]:
    """Per stage, the seconds of each request: the server's stages, then what they add up to."""
    rows = {label: [t[key] for _, t in samples] for label, key in STAGES}
    rows["post-processing (decode..collision)"] = [t["decode_nms_s"] + t["collision_s"] for _, t in samples]
    rows["server total"] = [t["total_s"] for _, t in samples]
    rows["encode + transfer"] = [rt - t["total_s"] for rt, t in samples]
    rows["round trip"] = [rt for rt, _ in samples]
    return rows


def print_stages(title: str, samples: list) -> dict[str, list[float]]:
    rows = stage_samples(samples)
    print(f"\n{title}: {len(samples)} requests")
    print(f"  {'stage':<38} {'p50 ms':>8} {'p95 ms':>8}")
    for label, values in rows.items():
        print(f"  {label:<38} {pct(values, 50):8.1f} {pct(values, 95):8.1f}")
    return rows


class PreviousPostprocessing:
    """The previous and the current post-processing of the scene requests, in this process (the
    requests of bench_postprocess.py: network output computed once, decode onwards timed)."""

    def __init__(self, clouds: list[np.ndarray], threads: int):
        from bench_postprocess import Request

        from model.detector import Detector

        self.detector = Detector.load(None, threads=threads)
        self.requests = [Request(self.detector, c, SCENE_TOP_K, True, True) for c in clouds]
        self.times: dict[str, list[float]] = {"previous": [], "current": []}
        self.round(1)  # warm-up, not counted
        self.times = {"previous": [], "current": []}

    def round(self, rep: int) -> None:
        for req in self.requests:
            for impl in ("previous", "current")[:: 1 if rep % 2 else -1]:  # either goes first in turn
                t0 = time.perf_counter()
                getattr(req, impl)(req.decode(), lambda _label, fn: fn())
                self.times[impl].append(time.perf_counter() - t0)


def print_mix(results: dict, previous: PreviousPostprocessing | None, peer: str | None) -> None:
    scene = print_stages(
        "scene requests (evaluator-shaped, top_k 50, collision check, workspace crop)", results[("ours", "scene")]
    )
    plain = print_stages("plain requests (2048-point box scene, top_k 10)", results[("ours", "plain")])
    rt, post, net = (np.median(scene[k]) for k in ("round trip", "post-processing (decode..collision)", "network"))
    print(
        f"\nscene: round trip p50 {rt * 1e3:.1f} ms (goal <= 60), post-processing / network {post / net:.2f} "
        f"(goal <= 1); plain: round trip p50 {np.median(plain['round trip']) * 1e3:.1f} ms (goal <= 35)"
    )
    if previous is not None:
        prev, cur = (np.median(previous.times[k]) for k in ("previous", "current"))
        before = rt - post + prev  # the same round trip with the previous post-processing in its place
        print(
            f"previous post-processing (in this process, same clouds, interleaved): p50 {prev * 1e3:.1f} ms, "
            f"current {cur * 1e3:.1f} ms: {prev / cur:.1f}x; scene round trip with it {before * 1e3:.0f} ms: "
            f"{before / rt:.1f}x end to end"
        )
    if peer is not None:
        for kind in ("scene", "plain"):
            ours = [s[0] for s in results[("ours", kind)]]
            theirs = [s[0] for s in results[("peer", kind)]]
            print(
                f"peer {peer}, {kind}: round trip p50 {pct(theirs, 50):.1f} ms, p95 {pct(theirs, 95):.1f} ms; "
                f"peer / ours p50 {np.median(theirs) / np.median(ours):.2f}x"
            )


def busy_neighbour(seconds: float) -> None:
    from bench_postprocess import busy

    busy(seconds)


@contextmanager
def neighbour():
    """One CPU-bound process, a second job on the box: yields `running(on)`, which lets it spin or
    stops it (SIGSTOP/SIGCONT), so rounds with and without it can alternate."""
    proc = mp.get_context("spawn").Process(target=busy_neighbour, args=(3600.0,), daemon=True)
    proc.start()
    time.sleep(1.0)  # let it import and start spinning

    def running(on: bool) -> None:
        os.kill(proc.pid, signal.SIGCONT if on else signal.SIGSTOP)

    try:
        yield running
    finally:
        os.kill(proc.pid, signal.SIGCONT)
        proc.terminate()
        proc.join()


# Thread settings compared beside a neighbour: (label, server environment).
THREAD_SETTINGS = (
    ("1 torch thread, OMP passive", {"GDN_TORCH_THREADS": "1", "OMP_WAIT_POLICY": "PASSIVE"}),
    ("2 torch threads, OMP passive", {"GDN_TORCH_THREADS": "2", "OMP_WAIT_POLICY": "PASSIVE"}),
    ("2 torch threads, OMP active", {"GDN_TORCH_THREADS": "2", "OMP_WAIT_POLICY": "ACTIVE"}),
)


def thread_check(requests: list, reps: int, log_dir: Path) -> None:
    """The mix against one server per thread setting, rounds alone and beside a neighbour alternating
    (so a change in the machine's other load falls on both alike). Only the server being measured
    runs: the others are stopped (SIGSTOP), so no idle server's OpenMP threads spin beside it."""
    servers = {}
    try:
        for label, env in THREAD_SETTINGS:
            servers[label] = start_server(log_dir, GDN_LOG_LEVEL="warning", **env)
        clients = {label: GraspClient(server.url) for label, server in servers.items()}
        measure_mix(clients, requests, 0)  # warm-up
        samples: dict = {False: {}, True: {}}

        def only(label: str) -> None:
            for other, server in servers.items():
                if other != label:
                    os.kill(server.process.pid, signal.SIGSTOP)
            os.kill(servers[label].process.pid, signal.SIGCONT)

        with neighbour() as running:
            for rep in range(2 * reps):
                beside = bool(rep % 2) != bool(rep // 2 % 2)  # off, on, on, off, ...: neither always first
                running(beside)
                labels = list(clients)[rep % len(clients) :] + list(clients)[: rep % len(clients)]
                for label in labels:  # each setting first in turn
                    only(label)
                    results = measure_mix({label: clients[label]}, requests, 1, warmup=False)
                    for key, values in results.items():
                        samples[beside].setdefault(key, []).extend(values)
        for server in servers.values():
            os.kill(server.process.pid, signal.SIGCONT)
        print(
            f"\nthread settings, {reps} rounds alone and {reps} beside one CPU-bound neighbour process, "
            "alternating, one server running at a time (round trip ms)"
        )
        print(
            f"  {'setting':<30} {'kind':<6} {'alone p50':>9} {'p95':>7} {'neighbour p50':>13} {'p95':>7} {'ratio':>6}"
        )
        for label in clients:
            for kind in ("scene", "plain"):
                a, b = ([s[0] for s in samples[on][(label, kind)]] for on in (False, True))
                print(
                    f"  {label:<30} {kind:<6} {pct(a, 50):9.1f} {pct(a, 95):7.1f} {pct(b, 50):13.1f} "
                    f"{pct(b, 95):7.1f} {np.median(b) / np.median(a):5.2f}x"
                )
        for client in clients.values():
            client.close()
    finally:
        for server in servers.values():
            os.kill(server.process.pid, signal.SIGCONT)  # a stopped process cannot act on SIGTERM
            server.stop()


def worst_cases(http: httpx.Client) -> None:
    """The costliest requests the default limits allow: 200,000 points with the filters that search the most."""
    rng = np.random.default_rng(0)
    cloud = (np.resize(box_scene(2048, seed=0), (200_000, 3)) + rng.normal(0, 1e-3, (200_000, 3))).astype("<f4")
    print("\nworst cases: 200,000 raw float32 points (ms)")
    for params in (
        {"top_k": 50, "collision_check": "true"},
        {"top_k": 50, "collision_check": "true", "max_opening": 0.005},
        {"top_k": 100, "max_opening": 0.001},
    ):
        t0 = time.perf_counter()
        r = http.post(
            "/detect", params=params, content=cloud.tobytes(), headers={"content-type": "application/octet-stream"}
        )
        elapsed = time.perf_counter() - t0
        body = r.json()
        stages = ", ".join(f"{k[:-2]} {v * 1e3:.0f}" for k, v in body.get("timings", {}).items())
        print(f"  {params}: {r.status_code}, {len(body.get('grasps', []))} grasps, {elapsed * 1e3:.0f} ms ({stages})")


def parse_memory(n: int = 200_000) -> None:
    """Peak memory of parsing one n-point body (tracemalloc, numpy included) per form, as a multiple of the body."""
    import io
    import tracemalloc

    from service.formats import PLY
    from service.parse import JSON, NPY, RAW, Limits, parse_detect
    from service.schemas import QueryOptions

    cloud = np.resize(box_scene(2048, seed=0), (n, 3))
    npy = io.BytesIO()
    np.save(npy, cloud.astype(np.float64))
    bodies = {
        "JSON, full floats": (JSON, json.dumps({"points": cloud.tolist()}).encode()),
        "JSON, short numbers": (JSON, json.dumps({"points": np.round(cloud * 100).astype(int).tolist()}).encode()),
        "raw float32": (RAW, cloud.astype("<f4").tobytes()),
        ".npy float64": (NPY, npy.getvalue()),
        "PLY ascii": (
            PLY,
            (
                f"ply\nformat ascii 1.0\nelement vertex {n}\nproperty float x\nproperty float y\n"
                f"property float z\nend_header\n"
            ).encode()
            + "\n".join(" ".join(f"{v:.6f}" for v in p) for p in cloud).encode(),
        ),
        "PLY binary": (
            PLY,
            (
                f"ply\nformat binary_little_endian 1.0\nelement vertex {n}\nproperty float x\n"
                f"property float y\nproperty float z\nend_header\n"
            ).encode()
            + cloud.astype("<f4").tobytes(),
        ),
    }
    limits = Limits(64, n, 0.1, 16)
    print(f"\nparse memory for {n} points (peak allocation while parsing, beyond the body / body size)")
    for name, (kind, body) in bodies.items():
        tracemalloc.start()
        parse_detect(kind, body, QueryOptions(), limits)
        peak = tracemalloc.get_traced_memory()[1]
        tracemalloc.stop()
        print(
            f"  {name:<20} body {len(body) / 2**20:6.1f} MiB   peak {peak / 2**20:6.1f} MiB   {peak / len(body):4.1f}x"
        )


def peak_rss_mib(pid: int) -> float:
    for line in Path(f"/proc/{pid}/status").read_text().splitlines():
        if line.startswith("VmHWM:"):
            return int(line.split()[1]) / 1024
    return float("nan")


def check_peer(url: str, parser: argparse.ArgumentParser) -> GraspClient:
    """A client of the peer, or exit 2 naming --peer when it does not answer a plain /detect."""
    from evaluator.client import RequestRejected

    client = GraspClient(url, retries=0)
    try:
        client.detect(box_scene(2048, seed=0), top_k=PLAIN_TOP_K)
    except (ServiceError, RequestRejected, httpx.HTTPError, ValueError, KeyError) as exc:
        parser.error(f"--peer {url}: it does not answer POST /detect as this service does ({exc})")
    client.retries = 5
    return client


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--reps", type=int, default=15, help="rounds over the request mix")
    parser.add_argument("--scenes", type=int, default=8, help="scene clouds in the mix")
    parser.add_argument(
        "--clouds", choices=("scenes", "box"), default="scenes", help="scenes: rendered `single --seed 21` trials"
    )
    parser.add_argument("--peer", metavar="URL", help="another service with the same POST /detect, timed alike")
    parser.add_argument("--threads", type=int, help="the server's GDN_TORCH_THREADS (default: 1, the service's)")
    parser.add_argument("--device", help="the server's GDN_DEVICE (cpu, cuda, cuda:N; default: cpu)")
    parser.add_argument("--neighbour", action="store_true", help="also compare thread settings beside a busy process")
    parser.add_argument("--batch-reps", type=int, default=2, help="rounds of the batch-size comparison (0: skip it)")
    parser.add_argument("--no-previous", action="store_true", help="leave out the previous post-processing")
    parser.add_argument("--extras", action="store_true", help="also: HTTP forms, throughput, worst cases, memory")
    parser.add_argument("--seconds", type=float, default=8.0, help="per throughput level (--extras)")
    args = parser.parse_args()
    for flag in ("reps", "scenes"):
        if getattr(args, flag) < 1:
            parser.error(f"--{flag} must be at least 1, got {getattr(args, flag)}")
    peer = check_peer(args.peer, parser) if args.peer else None

    log_dir = Path(tempfile.mkdtemp(prefix="bench_service_"))
    settings = {"GDN_MAX_CONCURRENT": "1", "GDN_QUEUE_SIZE": "64", "GDN_LOG_LEVEL": "warning"}
    if args.threads is not None:
        settings["GDN_TORCH_THREADS"] = str(args.threads)
    if args.device is not None:
        settings["GDN_DEVICE"] = args.device
    print(f"load average at start {os.getloadavg()[0]:.2f} on {os.cpu_count()} cores; server settings {settings}")
    clouds = box_scene_clouds(args.scenes) if args.clouds == "box" else None
    if clouds is None:
        from bench_postprocess import scene_clouds

        clouds = scene_clouds(args.scenes)[0]
    print(f"scene clouds: {len(clouds)} ({args.clouds}), median {np.median([len(c) for c in clouds]):,.0f} points")
    requests = mix_requests(clouds)
    server = start_server(log_dir, **settings)
    try:
        ours = GraspClient(server.url)
        clients = {"ours": ours} | ({"peer": peer} if peer is not None else {})
        previous = None if args.no_previous else PreviousPostprocessing(clouds, args.threads or 1)
        results = measure_mix(clients, requests, args.reps, None if previous is None else previous.round)
        print_mix(results, previous, args.peer)
        if args.batch_reps:
            with server.client() as http:
                rows = batch_vs_singles(http, [box_scene(2048, seed=s) for s in range(16)], args.batch_reps)
            print("\n/detect/batch against the same clouds posted one by one (2048 points, top_k 10; ms per cloud)")
            print(f"  {'clouds':>6} {'batch':>8} {'singles':>8} {'batch / singles':>16}")
            for size, t_batch, t_single in rows:
                print(f"  {size:>6} {t_batch * 1e3:8.1f} {t_single * 1e3:8.1f} {t_batch / t_single:15.2f}x")
        if args.neighbour:
            thread_check(requests, args.reps, log_dir)
        if args.extras:
            extras(server, args)
        print(f"\nserver peak resident memory (VmHWM): {peak_rss_mib(server.process.pid):.0f} MiB")
    finally:
        server.stop()
    print(f"load average at the end {os.getloadavg()[0]:.2f}")


def extras(server, args) -> None:
    """Detector.detect against the HTTP forms, throughput, the costliest requests, parse memory."""
    from model.detector import Detector

    cloud = box_scene(2048, seed=0)
    detector = Detector.load(None)
    with server.client() as http:
        times, added = latency(http, detector, cloud, args.reps)
        base = np.median(times["in-process Detector.detect"])
        print(f"\n/detect latency over {args.reps} interleaved runs, 2048 points, top_k 10 (ms)")
        print(
            f"{'form':<28} {'p50':>8} {'p95':>8} {'p50 vs in-process':>18} {'added by HTTP: p50':>19} "
            f"{'of in-process p50':>18}"
        )
        for name, samples in times.items():
            row = f"{name:<28} {pct(samples, 50):8.1f} {pct(samples, 95):8.1f} {np.median(samples) / base - 1:+17.1%}"
            if name in added:
                row += f" {pct(added[name], 50):19.1f} {np.median(added[name]) / base:18.1%}"
            print(row)
        print(f"\nthroughput, JSON /detect, {args.seconds:.0f} s per level")
        for clients in (1, 4, 16):
            rate, refused, p50 = throughput(server.url, cloud, clients, args.seconds)
            print(f"{clients:>3} clients: {rate:6.2f} requests/s, p50 latency {p50:7.1f} ms, {refused} refused")
        worst_cases(http)
    parse_memory()


if __name__ == "__main__":
    main()
