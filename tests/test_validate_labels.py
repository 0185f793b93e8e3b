"""validate_labels on a dataset folder: real PyBullet executions of the folder's labels."""

import json
import shutil

import numpy as np

from evaluator.world import validate_labels

TINY = "tests/data/tiny_dataset"


def run(tmp_path, *extra):
    out = tmp_path / f"result{len(list(tmp_path.glob('result*')))}.json"
    argv = ["--dataset", TINY, "--limit", "1", "--per-class", "2", "--out", str(out), *extra]
    validate_labels.main(argv)
    return json.loads(out.read_text())


def test_labels_of_a_folder_are_executed_and_a_change_is_judged_by_its_additions(tmp_path):
    full = run(tmp_path)
    assert full["good"]["trials"] == 2 and full["bad"]["trials"] == 2
    assert full["per_object"][0]["name"] == "000"
    # Against itself nothing was added; against a folder where the object kept only its bad labels,
    # the good ones are the additions.
    assert run(tmp_path, "--new-against", TINY)["good"]["trials"] == 0
    other = tmp_path / "fewer"
    shutil.copytree(TINY, other)
    f = other / "objects" / "000.npz"
    with np.load(f) as z:
        arrays = dict(z)
    bad = ~arrays["grasp_good"]
    for k in ("grasp_position", "grasp_rotation", "grasp_width", "grasp_good"):
        arrays[k] = arrays[k][bad]
    np.savez(f, **arrays)
    added = run(tmp_path, "--new-against", str(other))
    assert added["good"]["trials"] == 2 and added["bad"]["trials"] == 0
    assert added["good"]["successes"] == full["good"]["successes"]  # the same labels, the same seeds


def test_a_folder_of_any_objects_source_names_its_meshes(tmp_path):
    """A household folder's objects resolve to their generated meshes (it used to be refused)."""
    from types import SimpleNamespace

    from evaluator.world import sources

    specs = sources.select("household:5")[0]
    names = sorted(specs)[:2]
    manifest = {
        "params": {"objects": "household:5", "scale": None},
        "objects": [{"name": n, "file": f"objects/{n}.npz"} for n in names],
    }
    (tmp_path / "manifest.json").write_text(json.dumps(manifest))
    jobs = validate_labels._jobs(SimpleNamespace(dataset=str(tmp_path), limit=10))
    assert [(name, spec, file) for _, name, spec, file in jobs] == [
        (n, specs[n], str(tmp_path / "objects" / f"{n}.npz")) for n in names
    ]
