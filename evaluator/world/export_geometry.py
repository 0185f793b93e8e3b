"""Writes the convex pieces and mass properties of a set of objects into one bundle of the geometry store.

    python -m evaluator.world.export_geometry --objects random_urdfs+household+heldout --split val \
        --out evaluator/data/geometry/evaluation.npz

CoACD's decomposition of a concave mesh, and the Monte Carlo estimate of the centre of mass and inertia
of its pieces, are most of what a fresh machine spends on an object whose labels the label store already
holds (docs/dataset.md). `objects.load_object` looks for them in the local cache, then in the geometry
store (evaluator/data/geometry, or $GDN_GEOMETRY_STORE), and computes only what neither has. An entry is
named by the mesh's bytes, scale, mass and GEOMETRY_VERSION (objects.geometry_entry), so a changed mesh
finds nothing and is decomposed anew. Each object is loaded here (decomposed if this machine has not yet
done it), so any --objects value serves.
"""

from __future__ import annotations

import argparse
import json
from pathlib import Path

from tqdm import tqdm

from . import objects, sources
from .store import write_bundle


def export(objects_arg: str, out: Path, scale: float | None = None, split: str = "all") -> dict:
    """Writes the bundle of every object of `objects_arg` (of one split, or both); returns {"exported": n,
    "broken": {name: why}}."""
    specs, parts = sources.select(objects_arg, scale=scale)
    names = sorted(specs) if split == "all" else sorted(parts[split])
    entries, broken = {}, {}
    for spec in tqdm([specs[n] for n in names], desc="objects", unit="object"):
        try:
            objects.load_object(spec)  # decomposes and caches the pieces where this machine lacks them
        except objects.BrokenMeshError as e:
            broken[spec.name] = str(e)
            continue
        entries[objects.geometry_entry(spec)] = objects.stored_geometry_arrays(spec)
    return {"exported": write_bundle(out, entries), "broken": broken}


def main(argv=None) -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--objects", required=True, help="an --objects value (evaluator.world.sources), e.g. heldout")
    ap.add_argument("--out", required=True, type=Path, help="the bundle to write: evaluator/data/geometry/NAME.npz")
    ap.add_argument("--scale", type=float, default=None, help="metres per mesh unit, for a folder of bare meshes")
    ap.add_argument(
        "--split",
        choices=("all", "train", "val"),
        default="all",
        help="the objects of one split only: val for the evaluator's sets (random_urdfs+household+heldout)",
    )
    args = ap.parse_args(argv)
    print(json.dumps(export(args.objects, args.out, args.scale, args.split), indent=1))


if __name__ == "__main__":
    main()
