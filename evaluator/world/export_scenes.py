"""Writes the settled piles of a built dataset's clutter scenes into one bundle of the scene store.

    python -m evaluator.world.export_scenes --data datasets/mixed_v9 --out evaluator/data/scenes/mixed_v9.npz

Dropping a scene's objects into the tray and letting them settle is half to two thirds of what a scene
costs a build (docs/dataset.md). `scene_dataset.build_scene` looks for the pile in the scene store
(evaluator/data/scenes, or $GDN_SCENE_STORE) and places the objects at its poses when it is there, so
with the shipped training set's bundle committed a fresh machine renders and labels its scenes without
settling them, and gets the same files. An entry is named by the scene's seed, its members' geometry,
their drop orientations and the physics settings (scene_dataset.scene_entry): a scene drawn from other
objects, or settled under other physics, finds nothing and is settled anew.
"""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np

from .store import dataset_export_parser, write_bundle


def export(data: Path, out: Path, objects: str | None = None) -> int:
    """Writes the bundle of every scene file in `data`; returns how many it holds. `objects`: the build's
    --objects, by default the manifest's (the last growth's, which names every object of the folder)."""
    from model.seeding import object_seed

    from . import sources
    from .scene_dataset import drop_orientations, scene_entry

    built = json.loads((data / "build_params.json").read_text())
    if objects is None:
        objects = json.loads((data / "manifest.json").read_text())["params"]["objects"]
    specs, _ = sources.select(objects, scale=built["params"]["scale"])
    entries = {}
    for path in sorted((data / "scenes").glob("scene_*.npz")):
        with np.load(path) as z:
            names, poses = [str(n) for n in z["object_names"]], z["object_poses"]
        labelled = []
        for n in names:
            with np.load(data / "objects" / f"{n}.npz") as z:
                labelled.append(z["object_pose"])
        s = object_seed(built["seed"], path.stem)
        entries[scene_entry(path.stem, s, [specs[n] for n in names], drop_orientations(s, labelled))] = {"poses": poses}
    return write_bundle(out, entries)


def main(argv=None) -> None:
    args = dataset_export_parser(__doc__, "scenes").parse_args(argv)
    print(f"{args.out}: {export(args.data, args.out, args.objects)} scenes' settled poses")


if __name__ == "__main__":
    main()
