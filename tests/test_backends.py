"""--backend ray against --backend local (evaluator/backends.py), on a real Ray cluster: a head and
a second worker node started by the test (tests/ray_cluster.py), never a mock.

Same seed, same results: the runner's records (its own test task: trials that pass, raise,
segfault or hang), the dataset builder's files, and the evaluator's single-object trials and
summary against a real service. Resume works the same way, and SIGTERM stops a Ray run with
nothing lost. Skipped, with the reason, where Ray or a network namespace is not available.
"""

from __future__ import annotations

import json
import shutil
import signal
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pybullet_data
import pytest
from ray_cluster import RayCluster, why_not
from test_evaluator_runner import _specs
from test_world_dataset import QUICK, make_object_folder

from evaluator.results import ResultsStore
from evaluator.runner import run_trials
from evaluator.world import build_dataset

REPO = Path(__file__).resolve().parent.parent
ACTIONS = ["ok", "raise", "ok", "segfault", "hang", "ok"]
# run_trials on the cluster, from a driver inside its namespace: prints the counts.
RUN_TRIALS_ON_RAY = """
import json, sys
from evaluator.backends import Backend
from evaluator.results import ResultsStore
from evaluator.runner import run_trials
from test_evaluator_runner import _specs
out, address, actions = sys.argv[1], sys.argv[2], sys.argv[3].split(",")
store = ResultsStore(out)
backend = Backend("ray", address)
counts = run_trials("t", "test_evaluator_runner", _specs(actions), {"seed": 1}, store, workers=2, timeout=4,
                    progress=False, backend=backend)
print(json.dumps(counts))
"""


def comparable(record: dict) -> dict:
    """A record less what depends on the worker that ran it: its pid, timings and how a crash was seen."""
    drop = {"pid", "timings"} | ({"reason"} if record.get("error") == "crash" else set())
    return {k: v for k, v in record.items() if k not in drop}


@pytest.fixture(scope="module")
def cluster(tmp_path_factory):
    reason = why_not()
    if reason:
        pytest.skip(reason)
    with RayCluster(tmp_path_factory.mktemp("ray"), node_cpus=[1, 1]) as running:
        yield running


def test_backend_flags_are_checked_by_name():
    for module in ("evaluator", "evaluator.world.build_dataset"):
        res = subprocess.run(
            [sys.executable, "-m", module, *(["single"] if module == "evaluator" else []), "--out", "x"]
            + ["--address", "127.0.0.1:1"],
            cwd=REPO,
            capture_output=True,
            text=True,
            check=False,
        )
        assert res.returncode == 2 and "--address" in res.stderr and "--backend ray" in res.stderr
    # Without Ray installed (hidden from the import system here), --backend ray says what to install.
    hide_ray = "import sys; sys.modules['ray'] = None; from evaluator.__main__ import main; main(sys.argv[1:])"
    res = subprocess.run(
        [sys.executable, "-c", hide_ray, "single", "--backend", "ray", "--out", "x"],
        cwd=REPO,
        capture_output=True,
        text=True,
        check=False,
    )
    assert res.returncode == 2 and "--backend ray needs Ray" in res.stderr and "[cluster]" in res.stderr


@pytest.mark.slow
def test_runner_on_ray_records_resumes_as_local_does(cluster, tmp_path):
    local = ResultsStore(tmp_path / "local")
    specs = _specs(ACTIONS)
    local_counts = run_trials(
        "t", "test_evaluator_runner", specs, {"seed": 1}, local, workers=2, timeout=4, progress=False
    )
    argv = [sys.executable, "-c", RUN_TRIALS_ON_RAY, tmp_path / "ray", cluster.address, ",".join(ACTIONS)]
    res = cluster.run(argv, timeout=180)
    assert res.returncode == 0, res.stderr[-3000:]
    assert json.loads(res.stdout.splitlines()[-1]) == local_counts == {"run": 6, "skipped": 0, "errors": 3}
    on_ray = ResultsStore(tmp_path / "ray").records("t")
    assert [comparable(r) for r in on_ray] == [comparable(r) for r in local.records("t")]
    by_key = {r["key"]: r for r in on_ray}
    assert (by_key["t/003"]["error"], by_key["t/004"]["error"]) == ("crash", "timeout")
    assert "died" in by_key["t/003"]["reason"] and "(--timeout)" in by_key["t/004"]["reason"]
    # Resume: the crash and the timeout run once more, nothing else does.
    lines = (tmp_path / "ray" / "trials.jsonl").read_text().splitlines()
    res = cluster.run(argv, timeout=180)
    assert res.returncode == 0, res.stderr[-3000:]
    assert json.loads(res.stdout.splitlines()[-1]) == {"run": 2, "skipped": 4, "errors": 2}
    again = (tmp_path / "ray" / "trials.jsonl").read_text().splitlines()
    assert again[: len(lines)] == lines and len(again) == len(lines) + 2


@pytest.mark.slow
def test_dataset_builder_on_ray_writes_the_local_files(cluster, tmp_path, monkeypatch):
    meshes = tmp_path / "meshes"
    make_object_folder(meshes)
    (meshes / "box_b.obj").unlink()  # one box and the broken mesh: a success and a failure are enough
    args = ["--objects", meshes, "--scale", "1.0", "--views", "4", "--max-view-points", "256"]
    args += sum((["--label-param", q] for q in QUICK), [])
    # Separate label caches: neither build reads labels the other made.
    monkeypatch.setenv("GDN_WORLD_CACHE", str(tmp_path / "cache-local"))
    # the local backend's 2 processes (the builder's in-process run: tests/test_world_dataset.py)
    argv = ["--out", str(tmp_path / "local"), *map(str, args), "--workers", "2"]
    local = build_dataset.build(build_dataset.parse_args(argv))
    ray_argv = [sys.executable, "-m", "evaluator.world.build_dataset", "--out", tmp_path / "ray", *args]
    ray_argv += ["--backend", "ray", "--address", cluster.address, "--workers", "2"]
    res = cluster.run(ray_argv, timeout=240, GDN_WORLD_CACHE=str(tmp_path / "cache-ray"))
    assert res.returncode == 0, res.stderr[-3000:]
    assert (tmp_path / "cache-ray").is_dir()  # the actors took the driver's GDN_WORLD_CACHE
    on_ray = json.loads((tmp_path / "ray" / "manifest.json").read_text())
    assert on_ray["complete"] and [f["name"] for f in on_ray["failures"]] == ["broken"]
    assert on_ray["objects"] == local["objects"] and on_ray["failures"] == local["failures"]
    for obj in local["objects"]:
        with np.load(tmp_path / "local" / obj["file"]) as a, np.load(tmp_path / "ray" / obj["file"]) as b:
            assert a.files == b.files and all(np.array_equal(a[k], b[k]) for k in a.files)
    # Resume: a rerun finds every object done and rebuilds none.
    stamps = {p.name: p.stat().st_mtime_ns for p in (tmp_path / "ray" / "objects").iterdir()}
    res = cluster.run(ray_argv, timeout=240, GDN_WORLD_CACHE=str(tmp_path / "cache-ray"))
    assert res.returncode == 0, res.stderr[-3000:]
    assert {p.name: p.stat().st_mtime_ns for p in (tmp_path / "ray" / "objects").iterdir()} == stamps


@pytest.mark.slow
def test_single_trials_on_ray_match_local_and_survive_sigterm(cluster, tmp_path):
    objects = tmp_path / "objects"
    for name in ("002", "008", "012"):
        shutil.copytree(Path(pybullet_data.getDataPath()) / "random_urdfs" / name, objects / name)
    service, url = cluster.start_service(tmp_path / "service.log")
    try:
        common = ["single", "--url", url, "--seed", "5", "--objects", objects]
        common += ["--trials", "4", "--workers", "2", "--no-progress", "--wait-ready", "180"]
        ray_flags = ["--backend", "ray", "--address", cluster.address]
        evaluator = [sys.executable, "-m", "evaluator", *common]
        # Ray, stopped by SIGTERM after its first trial, then rerun: the folder resumes, nothing lost.
        out = tmp_path / "ray"
        run = cluster.popen([*evaluator, "--out", out, *ray_flags], tmp_path / "ray.log")
        deadline = time.monotonic() + 240
        while run.poll() is None and time.monotonic() < deadline:
            if (out / "trials.jsonl").exists() and (out / "trials.jsonl").read_text().count('"single"') >= 1:
                break
            time.sleep(0.1)
        run.send_signal(signal.SIGTERM)
        stopped = run.wait(60)
        log_text = (tmp_path / "ray.log").read_text()
        kept = ResultsStore(out).records("single")
        assert kept and (stopped == 128 + signal.SIGTERM or len(kept) == 4), log_text[-3000:]
        res = cluster.run([*evaluator, "--out", out, *ray_flags], timeout=300)
        assert res.returncode == 0, res.stderr[-3000:]
        assert f"single: {4 - len(kept)} run, {len(kept)} already done" in res.stderr
        res = cluster.run([*evaluator, "--out", tmp_path / "local"], timeout=300)
        assert res.returncode == 0, res.stderr[-3000:]
    finally:
        service.send_signal(signal.SIGTERM)
        service.wait(30)
    on_ray, local = (ResultsStore(tmp_path / d) for d in ("ray", "local"))
    assert [r["key"] for r in on_ray.records("single")] == [f"single/{i:05d}" for i in range(4)]
    assert [comparable(r) for r in on_ray.records("single")] == [comparable(r) for r in local.records("single")]
    summaries = [json.loads((tmp_path / d / "summary.json").read_text())["single"] for d in ("ray", "local")]
    assert summaries[0] == summaries[1]
