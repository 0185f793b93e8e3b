"""Copies a built dataset's object labels from the local cache into one bundle of the label store.

    python -m evaluator.world.export_labels --data datasets/mixed_v8 --out evaluator/data/labels/mixed_v8.npz

Judging labels in physics is most of a build's time (docs/dataset.md). A build looks for each
object's labels in the local cache, then in the store (evaluator/data/labels, or $GDN_LABEL_STORE;
labels.cached_labels), and judges only what neither has. So with the shipped training set's bundle
committed, a fresh machine rebuilds that set without the physics, and gets the same files. An
entry is named by the mesh's bytes, the resting pose, the label parameters, the gripper, the physics
settings and the labeller version (labels.store_key): anything else finds nothing and is judged anew.
"""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np

from .store import dataset_export_parser, write_bundle


def export(data: Path, out: Path, objects: str | None = None) -> dict:
    """Writes the bundle of every object file in `data` (a finished build or one still under way);
    returns {"exported": n, "missing": [names not in the local cache]}. `objects`: the build's --objects,
    by default the manifest's."""
    from . import labels, sources
    from .build_dataset import object_label_params

    built = json.loads((data / "build_params.json").read_text())
    params, seed = built["params"], built["seed"]
    if objects is None:
        objects = json.loads((data / "manifest.json").read_text())["params"]["objects"]
    specs, _ = sources.select(objects, scale=params["scale"])
    entries, missing = {}, []
    for path in sorted((data / "objects").glob("*.npz")):
        spec = specs[path.stem]
        with np.load(path) as z:
            pose = z["object_pose"]
        label_params = object_label_params(params, spec.name, seed)
        cached = labels.cache_path(spec, pose, label_params)
        if not cached.exists():
            missing.append(spec.name)
            continue
        with np.load(cached) as z:
            entries[labels.store_key(spec, pose, label_params)] = {field: z[field] for field in labels.LABEL_FIELDS}
    return {"exported": write_bundle(out, entries), "missing": missing}


def main(argv=None) -> None:
    args = dataset_export_parser(__doc__, "labels").parse_args(argv)
    result = export(args.data, args.out, args.objects)
    print(f"{args.out}: {result['exported']} objects' labels")
    if result["missing"]:
        print(f"not in the local cache (built elsewhere?): {', '.join(result['missing'])}")
        raise SystemExit(1)


if __name__ == "__main__":
    main()
