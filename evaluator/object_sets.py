"""Which objects a run uses: the validation split by default, a named set's val part (`--objects
heldout`, `household:500`: evaluator/world/sources.py), or any folder (`--objects DIR`).

The world's object module does the work (listing, split, loading); this turns CLI flags into a
sorted list of ObjectSpecs, prepares them once per run before any trial starts, and keeps loaded
models per worker so a long run loads each mesh once.

Preparation (`prepare`) is the slow part of loading: a concave mesh is decomposed into convex
pieces (CoACD), minutes for a mesh of a few thousand faces. It runs as its own phase of the run,
in the runner's worker processes (parallel, a progress bar, `--prepare-timeout` per object), and
leaves the pieces in the world's geometry cache, so a trial only reads them and its `--timeout`
covers the trial alone. Each preparation is a record of task `prepare` in the results folder;
an object that failed it is reported, and its trials are recorded as errors with that reason.
"""

from __future__ import annotations

import time
from collections import OrderedDict

from .backends import ON_THIS_MACHINE, Backend
from .world import objects as world_objects
from .world import sources

PREPARE_TASK = "prepare"


def resolve(
    objects_dir=None, scale: float | None = None, max_objects: int | None = None
) -> list[world_objects.ObjectSpec]:
    if objects_dir is None:
        val = set(world_objects.split_names("val"))
        specs = [s for s in world_objects.random_urdfs_objects() if s.name in val]
    elif sources.is_named(objects_dir):  # heldout, household[:N[:SEED]], random_urdfs: their val part
        by_name, split = sources.select(str(objects_dir))
        specs = [by_name[n] for n in split["val"]]
    else:
        specs = world_objects.folder_objects(objects_dir, scale=scale)
    specs = sorted(specs, key=lambda s: s.name)
    return specs[:max_objects] if max_objects else specs


def specs_from_dicts(items: list[dict]) -> dict[str, world_objects.ObjectSpec]:
    return {d["name"]: world_objects.ObjectSpec.from_dict(d) for d in items}


class ModelCache:
    """Loaded ObjectModels by name, the most recent `size` kept (meshes are a few MB each)."""

    def __init__(self, specs: dict[str, world_objects.ObjectSpec], size: int = 32):
        self.specs, self.size, self._models = specs, size, OrderedDict()

    def get(self, name: str) -> world_objects.ObjectModel:
        if name not in self._models:
            self._models[name] = world_objects.load_object(self.specs[name])  # BrokenMeshError -> an error record
            while len(self._models) > self.size:
                self._models.popitem(last=False)
        self._models.move_to_end(name)
        return self._models[name]


def prepare(
    specs: list[world_objects.ObjectSpec],
    store,
    workers: int = 1,
    timeout: float = 3600.0,
    progress: bool = True,
    backend: Backend = ON_THIS_MACHINE,
) -> dict[str, str]:
    """Prepare (decompose and cache) every object not cached yet; returns {name: reason} of those
    that could not be prepared. Cached objects are skipped; a failed one is tried again by each run.
    The check reads this machine's cache: with --backend ray, give every node one shared GDN_WORLD_CACHE,
    or trials on the other nodes decompose their objects again."""
    from .runner import run_trials

    todo = [
        {"key": f"{PREPARE_TASK}/{s.name}", "object": s.name, "spec": s.portable_dict()}
        for s in specs
        if not world_objects.is_prepared(s)
    ]
    if todo:
        run_trials(
            PREPARE_TASK,
            __name__,
            todo,
            {},
            store,
            workers=workers,
            timeout=timeout,
            progress=progress,
            timeout_flag="--prepare-timeout",
            rerun_all=True,
            backend=backend,
        )
    records = {r["object"]: r for r in store.records(PREPARE_TASK)}
    return {
        s.name: f"preparation failed: {records.get(s.name, {}).get('reason', 'not prepared')}"
        for s in specs
        if not world_objects.is_prepared(s)
    }


# The preparation as a runner task (setup / run_trial), run in the runner's worker processes.


def setup(config: dict) -> dict:
    return {}


def run_trial(ctx: dict, spec: dict) -> dict:
    t0 = time.perf_counter()
    # A BrokenMeshError becomes an error record.
    model = world_objects.load_object(world_objects.ObjectSpec.from_dict(spec["spec"]))
    return {
        "outcome": "ok",
        "reason": "",
        "parts": len(model.parts),
        "faces": len(model.mesh.faces),
        "prepare_s": time.perf_counter() - t0,
    }
