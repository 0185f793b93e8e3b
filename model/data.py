"""The dataset folder of docs/contracts.md: its reader, its clouds and the training samples (numpy
only, so the evaluator reads datasets with the same code without torch).

Reading: `GraspDataset(root, split)` reads manifest.json and the split's objects/NAME.npz
(`read_object_file`, every array checked against the contract). It keeps the objects that can
teach or be scored (at least one view with points and one good grasp) and says why it left out
the others (`skipped`); `failures` are the objects the builder could not make (manifest.json).

Evaluation clouds, one routine for model.evaluate, the trainer's validation and the evaluator's
`ap` task: `object_cloud(obj, n_views, n_points, seed, index)` fuses n_views of the object's
views and keeps at most n_points of their points, both drawn from streams named by (seed, index,
...) (model.seeding), in the world frame; they go through the Detector as the service's clouds do.

Training: each epoch every object gives a cloud fused from a random subset of its views (5 by
default), resampled to the network's input size in a random order (the network's uniform
subsampling is a prefix of that order, see model.network), turned by a random yaw about the
vertical (the table is z = 0, so only yaw keeps the scene physical), centred, with C2F targets for
its first M points. Every random choice comes from the stream (seed, epoch, sample). The batches
are numpy arrays; the trainer makes tensors of them.
"""

from __future__ import annotations

import hashlib
import json
from dataclasses import dataclass
from pathlib import Path
from typing import TYPE_CHECKING

import numpy as np

from .c2f_encoding import assign_targets
from .geometry import Grasps
from .gripper import DEFAULT_GRIPPER, GripperSpec
from .seeding import derive_seed, generator

if TYPE_CHECKING:
    from .network import NetConfig

# The arrays every object file must hold besides the grasps (Grasps.from_npz checks those): ndim, dtype kind.
NPZ_KEYS = {
    "grasp_good": (1, np.bool_),
    "view_points": (2, np.floating),
    "view_offsets": (1, np.integer),
}


def resample_indices(n: int, size: int, rng: np.random.Generator) -> np.ndarray:
    """`size` indices into n points in random order: a permutation of all n first (so every prefix
    is a uniform sample without repeats), then, when n < size, repeats drawn uniformly."""
    if n <= 0:
        raise ValueError("cannot resample an empty cloud")
    order = rng.permutation(n)
    if n >= size:
        return order[:size]
    return np.concatenate([order, rng.integers(0, n, size - n)])


def subsample(points: np.ndarray, n: int, seed) -> np.ndarray:
    """At most n of the points, chosen uniformly without repeats; their order is kept. `seed`: an
    int, a Generator, or anything else np.random.default_rng takes."""
    if len(points) <= n:
        return points
    return points[np.sort(np.random.default_rng(seed).choice(len(points), n, replace=False))]


def yaw_matrix(angle: float) -> np.ndarray:
    c, s = np.cos(angle), np.sin(angle)
    return np.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]])


@dataclass
class ObjectRecord:
    name: str
    view_points: np.ndarray  # (P, 3) float32, world frame
    view_offsets: np.ndarray  # (V + 1,)
    good: Grasps  # the good ground-truth grasps, world frame
    path: Path | None = None  # the file it was read from

    @property
    def n_views(self) -> int:
        return len(self.view_offsets) - 1

    def views(self, ids) -> np.ndarray:
        """The chosen views' points, fused (concatenated in the order of `ids`)."""
        return np.concatenate([self.view_points[self.view_offsets[v] : self.view_offsets[v + 1]] for v in ids])


def read_object_file(path: str | Path) -> ObjectRecord:
    """One objects/NAME.npz of a dataset folder, checked against docs/contracts.md (ValueError
    naming the file and the array when it does not hold)."""
    path = Path(path)
    with np.load(path, allow_pickle=False) as z:
        for key, (ndim, kind) in NPZ_KEYS.items():
            if key not in z.files:
                raise ValueError(f"{path}: missing array {key!r}")
            if z[key].ndim != ndim or not np.issubdtype(z[key].dtype, kind):
                raise ValueError(f"{path}: {key} has shape {z[key].shape} dtype {z[key].dtype}")
        pts, off, good = z["view_points"].astype(np.float32), z["view_offsets"].astype(np.int64), z["grasp_good"]
        if pts.shape[1] != 3 or off[0] != 0 or off[-1] != len(pts) or np.any(np.diff(off) < 0):
            raise ValueError(f"{path}: view_points / view_offsets are inconsistent")
        if not np.all(np.isfinite(pts)):
            raise ValueError(f"{path}: view_points holds non-finite values")
        grasps = Grasps.from_npz(z, source=str(path))
        if len(good) != len(grasps):
            raise ValueError(f"{path}: grasp_good has {len(good)} labels for {len(grasps)} grasps")
    return ObjectRecord(path.stem, pts, off, grasps[good], path)


class GraspDataset:
    """The objects of one split (None: every object), loaded into memory (clouds and good grasps
    are small), in the manifest's order: an object's position there is its `index` in
    object_cloud. `records`: "objects" (the manifest's objects), "scenes" (its clutter scenes,
    evaluator/world/scene_dataset.py, read the same way) or "all" (objects, then scenes)."""

    def __init__(self, root: str | Path, split: str | None, records: str = "objects"):
        if records not in ("objects", "scenes", "all"):
            raise ValueError(f"records must be objects, scenes or all, not {records!r}")
        self.root = Path(root)
        manifest_path = self.root / "manifest.json"
        if not manifest_path.is_file():
            raise ValueError(f"{self.root} is not a dataset folder: no manifest.json")
        raw = manifest_path.read_bytes()
        self.manifest = json.loads(raw)
        self.manifest_sha256 = hashlib.sha256(raw).hexdigest()
        # Failures have no split in folders built before it was recorded: those count for every split.
        self.failures: list[dict] = [
            f for f in self.manifest.get("failures", []) if split is None or f.get("split") in (None, split)
        ]
        self.objects: list[ObjectRecord] = []
        self.skipped: list[dict] = []  # {"name", "reason"}
        object_entries = [] if records == "scenes" else self.manifest.get("objects", [])
        scene_entries = [] if records == "objects" else self.manifest.get("scenes", [])
        self.n_scenes = 0  # how many of self.objects are clutter scenes (they come last)
        for is_scene, o in [(False, o) for o in object_entries] + [(True, o) for o in scene_entries]:
            if split is not None and o.get("split") != split:
                continue
            path = self.root / o.get("file", f"objects/{o['name']}.npz")
            # A missing file is one the builder has not written yet (an incomplete dataset); an
            # object with no view or no good grasp teaches nothing and cannot be scored.
            record = read_object_file(path) if path.is_file() else None
            if record is None:
                reason = "no file (the dataset is incomplete)"
            elif len(record.view_points) == 0:
                reason = "no view points"
            else:
                reason = "no good grasp" if len(record.good) == 0 else None
            if reason:
                self.skipped.append({"name": o["name"], "reason": reason})
            else:
                self.objects.append(record)
                self.n_scenes += is_scene
        if not self.objects:
            what = "scenes" if records == "scenes" else "objects"
            raise ValueError(f"{self.root}: no usable {what}" + (f" in split {split!r}" if split else ""))

    def __len__(self) -> int:
        return len(self.objects)

    def summary(self) -> dict:
        return {
            "path": str(self.root),
            "manifest_sha256": self.manifest_sha256,
            "complete": bool(self.manifest.get("complete", False)),
            "generator_version": self.manifest.get("generator_version"),
            "objects": len(self.objects) - self.n_scenes,
            "scenes": self.n_scenes,
            "skipped": len(self.skipped),
        }


def object_cloud(
    obj: ObjectRecord, n_views: int, n_points: int, seed: int, index: int, cloud: int = 0
) -> tuple[np.ndarray, np.ndarray]:
    """(points, view ids): cloud number `cloud` of object `index` of a dataset, n_views of its
    views (all when it has fewer) fused, at most n_points of their points kept.

    The views come from the stream (seed, index, n_views), so every point count sees the same
    views, and the points from (seed, index, n_views, n_points). Cloud 0 is the one model.evaluate
    scores; cloud c > 0 draws the same way from the seed derive_seed(seed, "cloud", c)."""
    if cloud:
        seed = derive_seed(seed, "cloud", cloud)
    chosen = generator(seed, index, n_views).choice(obj.n_views, size=min(n_views, obj.n_views), replace=False)
    view_ids = np.sort(chosen)
    return subsample(obj.views(view_ids), n_points, generator(seed, index, n_views, n_points)), view_ids


def training_sample(
    obj: ObjectRecord,
    rng: np.random.Generator,
    config: NetConfig,
    n_views: int,
    gripper: GripperSpec = DEFAULT_GRIPPER,
    min_views: int | None = None,
):
    """One augmented cloud: points (N, 3) float32, targets (M, Ny, Nz, 8), positives (M, Ny, Nz).

    It fuses n_views views, or a uniform draw of min_views..n_views of them when min_views is
    given and smaller (one camera's cloud is what the evaluator posts)."""
    if min_views is not None and min_views < n_views:
        n_views = int(rng.integers(min_views, n_views + 1))
    views = rng.choice(obj.n_views, size=min(n_views, obj.n_views), replace=False)
    pts = obj.views(np.sort(views))
    if len(pts) == 0:  # every drawn view happened to be empty: fall back to all views
        pts = obj.view_points
    pts = pts[resample_indices(len(pts), config.num_points, rng)].astype(np.float64)
    rot = yaw_matrix(rng.uniform(-np.pi, np.pi))
    pts = pts @ rot.T
    centre = pts.mean(0)
    pts -= centre
    grasps = obj.good.transformed(rot, -centre)
    target, positive = assign_targets(pts[: config.num_grasp_points], grasps, config.out_grid, gripper, config.cos_roll)
    return pts.astype(np.float32), target, positive


def training_batch(
    dataset: GraspDataset,
    indices,
    seed: int,
    epoch: int,
    config: NetConfig,
    n_views: int,
    gripper=DEFAULT_GRIPPER,
    min_views: int | None = None,
):
    """The samples `indices` (positions in the epoch's order) stacked: points (B, N, 3) float32,
    targets (B, M, Ny, Nz, 8) float32, positives (B, M, Ny, Nz) bool, as numpy arrays."""
    order = generator(seed, epoch).permutation(len(dataset))
    pts, tgt, pos = zip(
        *(
            training_sample(
                dataset.objects[order[i % len(dataset)]], generator(seed, epoch, i), config, n_views, gripper, min_views
            )
            for i in indices
        )
    )
    return np.stack(pts), np.stack(tgt), np.stack(pos)
