"""The evaluator end to end: the real CLI in subprocesses, against a real service process
(tests/conftest.py's live_server, the shipped checkpoint), real PyBullet, a handful of trials.

What is checked is the plumbing and the bookkeeping, not the model's skill: every trial is
recorded, the summary agrees with the records, the report holds the summary's figures, a rerun
skips finished trials, a broken object is an error while the others run, and an unreachable
service is a clear error before anything runs.
"""

from __future__ import annotations

import json
import shutil
import subprocess
import typing
from pathlib import Path

import pybullet_data
import pytest
from conftest import run_evaluator

from model.metrics import Rate
from service.schemas import CloudWarning

REPO = Path(__file__).resolve().parent.parent
TINY_DATASET = REPO / "tests" / "data" / "tiny_dataset"
OBJECTS = ["002", "008", "012"]  # validation objects of random_urdfs, 9-12 cm


def evaluate(*args: str, timeout: float = 300) -> subprocess.CompletedProcess:
    return run_evaluator(*args, "--no-progress", timeout=timeout)


def records(out: Path, task: str) -> list[dict]:
    """The task's records sorted by key (workers finish in any order)."""
    rows = [r for r in map(json.loads, (out / "trials.jsonl").read_text().splitlines()) if r["task"] == task]
    return sorted(rows, key=lambda r: r["key"])


@pytest.fixture(scope="module")
def object_dirs(tmp_path_factory):
    """Two folders of real objects: clean, and the same plus a mesh file that is garbage."""
    root = tmp_path_factory.mktemp("objects")
    clean, broken = root / "clean", root / "broken"
    for name in OBJECTS:
        shutil.copytree(Path(pybullet_data.getDataPath()) / "random_urdfs" / name, clean / name)
    shutil.copytree(clean, broken)
    (broken / "zz_broken.obj").write_text("v 0 0 0\nthis is not an OBJ file\nf 1 2 9\n")
    return clean, broken


def test_unreachable_service_is_a_clear_error(tmp_path):
    from conftest import free_port

    url = f"http://127.0.0.1:{free_port()}"
    res = evaluate("single", "--url", url, "--out", str(tmp_path / "out"), "--trials", "2", timeout=60)
    assert res.returncode == 3, res.stderr
    assert f"grasp service at {url} is unreachable" in res.stderr and "python -m service" in res.stderr
    assert not (tmp_path / "out" / "trials.jsonl").exists()


@pytest.mark.slow
def test_tasks_results_report_and_resume(live_server, object_dirs, tmp_path):
    clean, broken = object_dirs
    out = tmp_path / "run"
    common = ["--url", live_server.url, "--out", str(out), "--seed", "3", "--workers", "2"]

    # single: 4 trials over 4 objects, the 4th (zz_broken) cannot load: an error, the rest run.
    res = evaluate("single", *common, "--objects", str(broken), "--scale", "1.0", "--trials", "4")
    assert res.returncode == 0, res.stderr + live_server.log()[-2000:]
    single = records(out, "single")
    assert [r["key"] for r in single] == [f"single/{i:05d}" for i in range(4)]
    by_object = {r["object"]: r for r in single}
    assert by_object["zz_broken"]["outcome"] == "error" and "zz_broken" in by_object["zz_broken"]["reason"]
    for r in (by_object[n] for n in ("002_002", "008_008", "012_012")):
        assert r["outcome"] in ("success", "failure") and r["reason"]
        assert r["timings"]["detect_s"] and r["points_sent"] > 0
        if "grasp_executed" in r:  # what was executed is a proper pose
            assert len(r["grasp_executed"]["position"]) == 3 and len(r["grasp_executed"]["rotation"]) == 3

    # clutter: one scene of 3 objects; every attempt is recorded with its object and reason.
    res = evaluate("clutter", *common, "--objects", str(clean), "--scenes", "1", "--scene-objects", "3")
    assert res.returncode == 0, res.stderr
    (scene,) = records(out, "clutter")
    assert scene["outcome"] in ("success", "failure") and scene["attempts"]
    assert scene["removed"] == sum(a["outcome"] == "success" for a in scene["attempts"])
    assert scene["outcome"] == "failure" or not scene["remaining"]

    # ap: the tiny dataset's clouds, 2 view counts x 2 point counts around the reference (5, 2048).
    res = evaluate("ap", *common, "--dataset", str(TINY_DATASET), "--views", "1", "5", "--points", "2048", "256")
    assert res.returncode == 0, res.stderr
    ap = records(out, "ap")
    val = [
        o["name"] for o in json.loads((TINY_DATASET / "manifest.json").read_text())["objects"] if o["split"] == "val"
    ]
    assert len(ap) == 3 * len(val) and all(0 <= r["ap_h"] <= r["ap_e"] <= 1 for r in ap)

    # The summary agrees with the records, and the report shows the summary's figures.
    summary = json.loads((out / "summary.json").read_text())
    judged = [r for r in single if r["outcome"] != "error"]
    assert summary["single"]["success"] == Rate(sum(r["outcome"] == "success" for r in judged), len(judged)).to_dict()
    assert summary["single"]["success_errors_as_failures"]["trials"] == len(single)
    per_object = summary["single"]["per_object"]
    assert summary["single"]["errors"] == 1 and set(per_object) == {"002_002", "008_008", "012_012", "zz_broken"}
    assert per_object["zz_broken"]["errors"] == 1 and per_object["zz_broken"]["trials"] == 0
    (err,) = summary["single"]["errors_by_object"]["zz_broken"]
    assert err["key"] == "single/00003" and err["error"] == "prepare" and "preparation failed" in err["reason"]
    assert list(summary["prepare"]["failed"]) == ["zz_broken"]
    assert summary["clutter"]["completion"]["trials"] == 1
    assert summary["clutter"]["grasp_success"]["trials"] == len(scene["attempts"])
    assert summary["clutter"]["redrops"] == scene["redrops"] >= 0
    # Each attempt names the warnings of the answer it executed from, in the service's codes; the summary counts them.
    codes = set(typing.get_args(CloudWarning.model_fields["code"].annotation))
    attempts = single + scene["attempts"]
    assert all(set(a.get("warnings", ())) <= codes for a in attempts)
    for task, rows in (("single", judged), ("clutter", scene["attempts"])):
        counted = {c: sum(c in a.get("warnings", ()) for a in rows) for c in sorted(codes)}
        assert summary[task]["warnings"] == {c: n for c, n in counted.items() if n}
    contacts = [a for a in scene["attempts"] if a["reason"] in ("contact_before_closing", "collision_at_pregrasp")]
    assert all(a["touched"] and a["contact_unseen_by"] >= 0 for a in contacts)  # what the hand hit, and where
    assert summary["clutter"]["unseen_contacts"]["contacts"] == len(contacts)
    empty = [a for a in scene["attempts"] if a["reason"] == "empty_grasp"]
    assert all(len(a["closed_on"]) == 2 for a in empty)  # what each finger closed on
    assert sum(summary["clutter"]["closed_on"].values()) >= len(empty)
    ref = [r for r in ap if r["views"] == 5 and r["points"] == 2048]
    assert summary["ap"]["overall"]["ap_h"] == pytest.approx(sum(r["ap_h"] for r in ref) / len(ref))
    assert [row["views"] for row in summary["ap"]["views"]] == [1, 5] and [
        row["points"] for row in summary["ap"]["points"]
    ] == [256, 2048]
    md, page = (out / "report.md").read_text(), (out / "report.html").read_text()
    for text in (md, page):
        assert f"{100 * summary['single']['success']['rate']:.1f}%" in text
        assert f"{100 * summary['clutter']['completion']['rate']:.1f}%" in text
        assert f"AP_H {100 * summary['ap']['overall']['ap_h']:.1f}%" in text
    assert page.count("data:image/png;base64,") >= 3  # per-object, AP sweeps, latency
    assert page.count("data:image/jpeg;base64,") >= 3  # a picture of each object's worst trial
    for text in (md, page):  # the broken object's error and its preparation failure are in the report
        assert "single/00003" in text and "zz_broken" in text and "preparation failed" in text
    assert 'src="figures/' not in page and "<script" not in page and "<link" not in page  # self-contained
    # The 3D view: every pictured trial that posted a cloud stored it with the grasps; the report links the page.
    pictured = [r for r in single if r.get("picture") and "n_grasps" in r]  # those that posted a cloud
    assert pictured and all((out / "views" / r["view"]).exists() for r in pictured)
    assert "view" not in by_object["zz_broken"]  # it never ran, so nothing was posted
    assert 'href="view.html"' in page and "(view.html)" in md
    view = (out / "view.html").read_text()
    assert all(f'"key":"{r["key"]}"' in view for r in pictured) and "http://" not in view and "https://" not in view

    # Resume: more trials in the same folder run only the new ones; the old records stay as they were.
    res = evaluate("single", *common, "--objects", str(broken), "--scale", "1.0", "--trials", "5")
    assert res.returncode == 0, res.stderr
    assert "single: 1 run, 4 already done" in res.stderr
    again = records(out, "single")
    assert again[:4] == single and len(again) == 5
    # ... and a rerun with another seed into the same folder is refused instead of mixing runs.
    res = evaluate(
        "single", *[c if c != "3" else "4" for c in common], "--objects", str(broken), "--scale", "1.0", "--trials", "5"
    )
    assert res.returncode == 2 and "other parameters" in res.stderr


@pytest.mark.slow
def test_same_seed_same_trials_whatever_the_workers(live_server, object_dirs, tmp_path):
    clean, _ = object_dirs
    runs = []
    for workers in ("1", "2"):
        out = tmp_path / f"w{workers}"
        res = evaluate(
            "single",
            "--url",
            live_server.url,
            "--out",
            str(out),
            "--seed",
            "5",
            "--workers",
            workers,
            "--objects",
            str(clean),
            "--trials",
            "2",
        )
        assert res.returncode == 0, res.stderr
        runs.append([{k: v for k, v in r.items() if k != "timings"} for r in records(out, "single")])
    assert runs[0] == runs[1]
    assert len({r["seed"] for r in runs[0]}) == 2


@pytest.mark.parametrize(
    ("flag", "name", "recorded"),
    [
        ("--no-outline-check", "outline_check", False),
        ("--no-camera-position", "camera_position", False),
        ("--no-antipodal-check", "antipodal_check", False),
    ],
)
def test_a_filter_flag_reaches_the_service_and_is_part_of_the_run(
    live_server, object_dirs, tmp_path, flag, name, recorded
):
    clean, _ = object_dirs
    out = tmp_path / "filtered"
    common = ["--url", live_server.url, "--out", str(out), "--seed", "5", "--workers", "1", "--objects", str(clean)]
    res = evaluate("single", *common, "--trials", "2", flag)
    assert res.returncode == 0, res.stderr
    # The service took the option with every cloud (a refused request would be a trial error).
    assert all(r["outcome"] in ("success", "failure") and r["timings"]["detect_s"] for r in records(out, "single"))
    assert json.loads((out / "run.json").read_text())["single"][name] == recorded
    # A folder run with it is not resumed without it: that would mix two ways of asking.
    res = evaluate("single", *common, "--trials", "3")
    assert res.returncode != 0 and name in res.stderr


@pytest.mark.slow
def test_client_rides_out_503_with_retry_after(tmp_path):
    """A service with one inference slot and no queue answers 503 + Retry-After to concurrent
    requests; the client's backoff gets every request through, and without retries it says why."""
    from concurrent.futures import ThreadPoolExecutor

    import numpy as np
    from conftest import serve

    from evaluator.client import GraspClient, ServiceError

    with np.load(TINY_DATASET / "objects" / "002.npz") as z:
        cloud = z["view_points"][:2048]
    with serve(tmp_path, GDN_MAX_CONCURRENT="1", GDN_QUEUE_SIZE="0") as server:
        with GraspClient(server.url, retries=8, backoff=0.2) as client, ThreadPoolExecutor(4) as pool:
            results = list(pool.map(lambda _: client.detect(cloud, top_k=5), range(4)))
        assert all(len(r.grasps) > 0 for r in results)
        with GraspClient(server.url, retries=0) as client, ThreadPoolExecutor(4) as pool:
            outcomes = list(pool.map(lambda _: _try(client.detect, cloud), range(4)))
        refused = [o for o in outcomes if isinstance(o, ServiceError)]
        assert refused and all("503" in str(o) for o in refused)


def _try(fn, *args):
    try:
        return fn(*args)
    except Exception as exc:  # noqa: BLE001 - the test inspects what came back
        return exc
