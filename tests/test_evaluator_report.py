"""The report is written for any counts: an object that succeeds every time (Rate(n, n), whose
Wilson bound once fell below the rate and crashed the error bars), one that always fails, and
errors, which are listed per object."""

from __future__ import annotations

from evaluator import single
from evaluator.__main__ import finish
from evaluator.results import ResultsStore, error_record


def test_report_is_written_when_an_object_succeeds_every_time(tmp_path):
    store = ResultsStore(tmp_path)
    for i in range(13):
        store.append(
            {"task": "single", "key": f"single/{i:05d}", "object": "always", "outcome": "success", "reason": "success"}
        )
        store.append(
            {"task": "single", "key": f"single/1{i:04d}", "object": "never", "outcome": "failure", "reason": "slipped"}
        )
    store.append(
        {
            "task": "single",
            "key": "single/20000",
            "object": "never",
            "runs": 2,
            **error_record("timeout", "timeout: took more than 300 s (--timeout)"),
        }
    )
    summary = finish(store, {"url": "http://example"}, seed=0)
    s = summary["single"]
    assert s["per_object"]["always"]["rate"] == 1.0 and s["per_object"]["always"]["ci95"][1] == 1.0
    assert s["success"]["trials"] == 26 and s["success_errors_as_failures"]["trials"] == 27
    assert s["errors_by_object"] == {
        "never": [
            {
                "key": "single/20000",
                "error": "timeout",
                "runs": 2,
                "reason": "timeout: took more than 300 s (--timeout)",
            }
        ]
    }
    assert single.summarize(store.records("single")) == s
    page = (tmp_path / "report.html").read_text()
    assert "100.0% (13/13" in page and "0.0% (0/13" in page and "single/20000" in page
    assert (tmp_path / "report.md").exists() and (tmp_path / "summary.json").exists()


def test_taking_a_picture_never_changes_the_simulation():
    """A clutter pile stepped after a picture with the hand in the middle of it moves exactly as
    the same pile stepped without one, and holds the same bodies: the picture is drawn in a world
    of its own. (Moving the scene's own hand for a picture once changed later clutter attempts.)"""
    import numpy as np
    import pybullet as p

    from evaluator.grasping import snapshot
    from evaluator.world import objects, physics, scene

    models = [objects.load_object(s) for s in objects.random_urdfs_objects()[:4]]
    piles = [scene.make_clutter_scene(models, seed=5) for _ in range(2)]
    try:
        centre = piles[0].pose(piles[0].bodies[0])[:3]
        bodies = p.getNumBodies(physicsClientId=piles[0].client)
        rgb = snapshot(piles[0], {"position": centre, "quaternion": [1.0, 0.0, 0.0, 0.0]})
        assert p.getNumBodies(physicsClientId=piles[0].client) == bodies
        assert rgb.shape == (480, 640, 3) and rgb.std() > 0
        for pile in piles:
            physics.step(pile.client, 240)
        poses = [np.array([pile.pose(b) for b in pile.bodies]) for pile in piles]
        assert np.array_equal(poses[0], poses[1])
    finally:
        for pile in piles:
            pile.close()


def test_failures_are_counted_by_what_and_where_they_touched_and_warnings_by_code():
    from evaluator.results import closed_on_counts, touched_counts, unseen_contacts, warning_counts

    rows = [{"touched": ["tray"]}, {"touched": ["object 003", "table", "target"]}, {}]
    assert touched_counts(rows) == {"tray": 1, "neighbour": 1, "table": 1, "target": 1}
    rows = [{"contact_unseen_by": 0.001}, {"contact_unseen_by": 0.02}, {"touched": ["tray"]}]
    assert unseen_contacts(rows) == {"contacts": 2, "unseen": 1}
    # Empty grasps, by what a finger closed on other than the target.
    rows = [{"closed_on": [["target"], ["tray"]]}, {"closed_on": [["object 003"], ["table", "tray"]]}]
    rows += [{"closed_on": [["target"], []]}, {"closed_on": [[], []]}, {"touched": ["tray"]}]
    assert closed_on_counts(rows) == {"tray": 2, "neighbour": 1, "table": 1, "target or nothing": 2}
    # What the service warned of, per attempt that used such an answer.
    rows = [{"warnings": ["backed_off", "collision_budget_spent"]}, {"warnings": ["backed_off"]}, {"touched": ["tray"]}]
    assert warning_counts(rows) == {"backed_off": 2, "collision_budget_spent": 1}


def test_every_attempt_detail_is_a_field_of_an_attempt():
    from dataclasses import fields

    from evaluator.grasping import ATTEMPT_DETAILS, Attempt

    assert set(ATTEMPT_DETAILS) <= {f.name for f in fields(Attempt)}  # clutter rows copy them by name
