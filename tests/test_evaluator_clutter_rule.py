"""The clutter scene rule (evaluator.clutter.scene_verdict): a pure function of the tally."""

from __future__ import annotations

from evaluator.clutter import Tally, after_attempt, after_leaving, scene_verdict


def play(n_objects: int, events: list) -> tuple[Tally, list]:
    """Apply events ("left", names) or (target, success) in order; the verdict after each."""
    t, verdicts = Tally(n_objects), []
    for event in events:
        t = after_leaving(t, event[1]) if event[0] == "left" else after_attempt(t, *event)
        verdicts.append(scene_verdict(t))
    return t, verdicts


def test_every_object_removed_by_a_grasp_completes_the_scene():
    t, verdicts = play(3, [("a", True), ("b", False), ("b", True), ("c", True)])
    assert verdicts[:-1] == [None, None, None] and verdicts[-1] == ("success", "cleared")
    assert t.removed == ("a", "b", "c")


def test_three_failures_on_one_object_end_the_scene_failures_spread_over_objects_do_not():
    _, verdicts = play(3, [("a", False), ("b", False), ("a", False), ("b", False), ("a", False)])
    assert verdicts[:4] == [None] * 4
    assert verdicts[4] == ("failure", "object a failed 3 times")
    # a success in between does not reset an object's count
    _, verdicts = play(3, [("a", False), ("b", True), ("a", False), ("a", False)])
    assert verdicts[-1] == ("failure", "object a failed 3 times")


def test_an_object_that_left_the_workspace_is_not_cleared():
    """The table empties with 2 grasps and 1 object rolled away: not complete, and it says why."""
    t, verdicts = play(3, [("left", ["c"]), ("a", True), ("b", True)])
    outcome, reason = verdicts[-1]
    assert (
        outcome == "failure"
        and "c" in reason
        and "left the workspace" in reason
        and "2 of 3 removed by grasps" in reason
    )
    assert t.left_workspace == ("c",) and verdicts[:2] == [None, None]


def test_three_attempts_in_a_row_without_a_grasp_fail_the_scene_and_a_try_resets_the_count():
    _, verdicts = play(3, [(None, False), (None, False), ("a", False), (None, False), (None, False)])
    assert verdicts == [None] * 5
    _, verdicts = play(3, [(None, False)] * 3)
    assert verdicts[-1][0] == "failure" and "3 attempts in a row" in verdicts[-1][1]


def test_the_tally_is_not_changed_in_place():
    t = Tally(2)
    after_attempt(t, "a", False)
    after_leaving(t, ["b"])
    assert t == Tally(2) and t.failures == {}


def test_the_summary_counts_each_objects_attempts_and_the_scenes_it_ended(tmp_path):
    """Per object: grasp success over its attempts, its failure reasons, and the scenes it ended (the
    rule replayed); an attempt that tried no object is counted apart, and an error scene not at all.
    The report and the summary file carry the same table."""
    from evaluator import clutter
    from evaluator.__main__ import finish
    from evaluator.results import ResultsStore, error_record

    def attempt(obj, won, reason="dropped"):
        return {"object": obj, "outcome": "success" if won else "failure", "reason": "success" if won else reason}

    def scene(i, attempts, outcome, removed):
        return {
            "task": "clutter",
            "key": f"clutter/{i:04d}",
            "objects": ["mug", "box"],
            "n_objects": 2,
            "outcome": outcome,
            "reason": "?",
            "attempts": attempts,
            "removed": removed,
            "remaining": [],
        }

    store = ResultsStore(tmp_path)
    # scene 0: the mug fails three times (two drops, one contact) and ends it; the box was lifted
    store.append(
        scene(
            0,
            [
                attempt("box", True),
                attempt("mug", False),
                attempt(None, False, "no_grasp_detected"),
                attempt("mug", False, "contact_before_closing"),
                attempt("mug", False),
            ],
            "failure",
            1,
        )
    )
    # scene 1: two failures on the mug do not end it
    store.append(
        scene(
            1, [attempt("mug", False), attempt("mug", False), attempt("mug", True), attempt("box", True)], "success", 2
        )
    )
    store.append({**scene(2, [attempt("mug", False)] * 3, "failure", 0), **error_record("timeout", "ran past 600 s")})
    summary = finish(store, {"url": "http://example"}, seed=0)
    c = summary["clutter"]
    assert c["per_object"] == clutter.summarize(store.records("clutter"))["per_object"]
    mug, box = c["per_object"]["mug"], c["per_object"]["box"]
    assert (mug["successes"], mug["trials"], mug["ended_scenes"]) == (1, 6, 1)
    assert mug["reasons"] == {"dropped": 4, "contact_before_closing": 1}
    assert (box["successes"], box["trials"], box["ended_scenes"], box["reasons"]) == (2, 2, 0, {})
    assert set(c["per_object"]) == {"mug", "box"}  # the attempt on no object is not an object's
    assert c["attempt_reasons"]["no_grasp_detected"] == 1
    page = (tmp_path / "report.md").read_text()
    assert "Grasp success per object" in page and "dropped 4, contact_before_closing 1" in page
