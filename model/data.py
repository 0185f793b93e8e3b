"""Training and validation clouds from a dataset folder (docs/contracts.md).

Training: each epoch every object gives a cloud fused from a random subset of its views (5 by
default), resampled to the network's input size in a random order (the network's uniform
subsampling is a prefix of that order, see model.network), turned by a random yaw about the
vertical (the table is z = 0, so only yaw keeps the scene physical), centred, with C2F targets for
its first M points. Every random choice comes from a generator seeded by (seed, epoch, sample).

Validation: deterministic clouds (views and points drawn from generators seeded by the object's
index), in the world frame; they go through the Detector, as the service's clouds do.
"""

from __future__ import annotations

import hashlib
import json
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import torch

from .c2f import assign_targets
from .geometry import Grasps
from .gripper import DEFAULT_GRIPPER, GripperSpec
from .network import NetConfig

NPZ_KEYS = {
    "grasp_position": (2, np.floating),
    "grasp_rotation": (3, np.floating),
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


def yaw_matrix(angle: float) -> np.ndarray:
    c, s = np.cos(angle), np.sin(angle)
    return np.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]])


@dataclass
class ObjectRecord:
    name: str
    view_points: np.ndarray  # (P, 3) float32, world frame
    view_offsets: np.ndarray  # (V + 1,)
    good: Grasps  # the good ground-truth grasps, world frame

    @property
    def n_views(self) -> int:
        return len(self.view_offsets) - 1

    def views(self, ids) -> np.ndarray:
        return np.concatenate([self.view_points[self.view_offsets[v] : self.view_offsets[v + 1]] for v in ids])


def load_object(path: Path) -> ObjectRecord:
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
        width = z["grasp_width"][good] if "grasp_width" in z.files else 0.0
        grasps = Grasps(z["grasp_position"][good], z["grasp_rotation"][good], width, 1.0)
    return ObjectRecord(path.stem, pts, off, grasps)


class GraspDataset:
    """The objects of one split, loaded into memory (clouds and good grasps are small)."""

    def __init__(self, root: str | Path, split: str):
        self.root = Path(root)
        manifest_path = self.root / "manifest.json"
        if not manifest_path.is_file():
            raise ValueError(f"{self.root} is not a dataset folder: no manifest.json")
        raw = manifest_path.read_bytes()
        self.manifest = json.loads(raw)
        self.manifest_sha256 = hashlib.sha256(raw).hexdigest()
        entries = [o for o in self.manifest.get("objects", []) if o.get("split") == split]
        self.objects: list[ObjectRecord] = []
        self.skipped: list[str] = []
        for o in entries:
            path = self.root / o.get("file", f"objects/{o['name']}.npz")
            record = load_object(path) if path.is_file() else None
            # An object with no view or no good grasp teaches nothing; a missing file is one the
            # builder has not written yet (an incomplete dataset).
            if record is None or record.n_views == 0 or len(record.good) == 0 or len(record.view_points) == 0:
                self.skipped.append(o["name"])
            else:
                self.objects.append(record)
        if not self.objects:
            raise ValueError(f"{self.root}: no usable {split!r} objects")

    def __len__(self) -> int:
        return len(self.objects)

    def summary(self) -> dict:
        return {
            "path": str(self.root),
            "manifest_sha256": self.manifest_sha256,
            "complete": bool(self.manifest.get("complete", False)),
            "generator_version": self.manifest.get("generator_version"),
            "objects": len(self.objects),
            "skipped": len(self.skipped),
        }


def training_sample(obj: ObjectRecord, rng: np.random.Generator, config: NetConfig, n_views: int, gripper: GripperSpec = DEFAULT_GRIPPER):
    """One augmented cloud: points (N, 3) float32, targets (M, Ny, Nz, 8), positives (M, Ny, Nz)."""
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


def training_batch(dataset: GraspDataset, indices, seed: int, epoch: int, config: NetConfig, n_views: int, gripper=DEFAULT_GRIPPER):
    """Stack the samples `indices` (positions in the epoch's order) into torch tensors."""
    order = np.random.default_rng([seed, epoch]).permutation(len(dataset))
    pts, tgt, pos = zip(*(
        training_sample(dataset.objects[order[i % len(dataset)]], np.random.default_rng([seed, epoch, i]), config, n_views, gripper)
        for i in indices
    ))
    return torch.from_numpy(np.stack(pts)), torch.from_numpy(np.stack(tgt)), torch.from_numpy(np.stack(pos))


def validation_cloud(obj: ObjectRecord, index: int, n_views: int, n_points: int, seed: int = 0) -> np.ndarray:
    """The fixed validation cloud of object `index`: n_views views, at most n_points points."""
    rng = np.random.default_rng([seed, index, n_views])
    pts = obj.views(np.sort(rng.choice(obj.n_views, size=min(n_views, obj.n_views), replace=False)))
    if len(pts) > n_points:
        pts = pts[np.sort(np.random.default_rng([seed, index, n_views, n_points]).choice(len(pts), n_points, replace=False))]
    return pts
