"""Clutter scenes for training: objects of a built dataset dropped together into the tray, with
each object's labels carried into the pile and kept only where the open hand clears the rest.

    python -m evaluator.world.build_dataset --out DIR ... --scenes 300   (after the objects)

Scene i (seeded by --seed and its name `scene_NNNN`):
1. 2-10 objects (SCENE_OBJECTS) drawn from the objects of the scene's split (every fifth scene is
   "val", drawing from val objects only, so no val object is ever trained on), left out where the
   builder could not make them;
2. dropped into the tray and settled as the evaluator's clutter task does
   (scene.make_clutter_scene), but each in the orientation it was labelled in, turned by a random
   yaw: its labels were drawn from above the table in that pose, and in a random orientation
   most of them would point into the table. When the scene store (SCENE_STORE) holds the pile
   already, its objects are placed at its settled poses instead, without stepping the physics;
3. labels: each object's labels from its objects/NAME.npz, judged there alone on the table, moved
   with the object into its pose in the pile. A good label stays good only where the open hand,
   at the grasp and along the straight approach from the pre-grasp pose, clears the other
   objects, the tray's walls and the table (labels' own collision test, on points sampled over
   their surfaces); a good label that hits them becomes bad (it is a bad grasp in this scene).
   Objects that left the tray keep no labels but stay as obstacles;
4. SCENE_VIEWS depth views from the evaluator's clutter cameras (scene.tray_views), the tray walls
   and every object in them, as the evaluator's clutter clouds are.
The file has an object file's arrays (docs/contracts.md) plus `object_names` and `object_poses`.
"""

from __future__ import annotations

import hashlib
import json
from pathlib import Path

import numpy as np

from model.fileio import savez_atomic
from model.geometry import Grasps
from model.gripper import DEFAULT_GRIPPER, closing_region_mask
from model.seeding import derive_seed, object_seed

from .store import BundleStore

SCENE_OBJECTS = (2, 10)  # objects per scene, both ends included
SCENE_VIEWS = 8  # views stored per scene; training fuses a random subset (model.train --min-views)
OBSTACLE_POINTS = 3000  # surface points per neighbour: under 5 mm apart on a 10 cm object
TRAY_POINT_SPACING = 0.003  # m between points on the tray walls
# Stored in every scene file; a build rebuilds the scenes of an older version (their objects stay).
# 2: a good label also holds no neighbour or wall between the open fingers (`clear_of`).
SCENE_LABELS_VERSION = 2
# The settled piles of built scenes, named by scene_entry: evaluator/data/scenes, or $GDN_SCENE_STORE
# (export_scenes writes its bundles). Settling is half to two thirds of a scene's CPU (docs/dataset.md).
SCENE_STORE = BundleStore("GDN_SCENE_STORE", "scenes")
# How make_clutter_scene drops and settles a pile; a change there must bump it (it names every entry anew).
SCENE_POSES_VERSION = 1


def scene_name(index: int) -> str:
    return f"scene_{index:04d}"


def scene_split(index: int) -> str:
    return "val" if index % 5 == 4 else "train"


def scene_labels_version(path) -> int:
    """The SCENE_LABELS_VERSION a scene file was built with (files from before it was stored: 1)."""
    with np.load(path) as z:
        return int(z["labels_version"]) if "labels_version" in z.files else 1


def scene_members(index: int, names: list[str], seed: int) -> list[str]:
    """The objects of scene `index`: a seeded draw of 2-10 different names (fewer when there are fewer)."""
    rng = np.random.default_rng(derive_seed(seed, "scene", index))
    k = min(int(rng.integers(SCENE_OBJECTS[0], SCENE_OBJECTS[1] + 1)), len(names))
    return sorted(rng.choice(sorted(names), size=k, replace=False).tolist())


def tray_points(spacing: float = TRAY_POINT_SPACING) -> np.ndarray:
    """Points on every face of the tray's four walls (scene.tray_walls), `spacing` apart."""
    from . import scene

    out = []
    for centre, half in zip(*scene.tray_walls()):
        axes = [np.linspace(-a, a, max(2, int(np.ceil(2 * a / spacing)) + 1)) for a in half]
        grid = np.stack(np.meshgrid(*axes, indexing="ij"), -1).reshape(-1, 3)
        on_face = np.any(np.isclose(np.abs(grid), half), axis=1)
        out.append(grid[on_face] + centre)
    return np.concatenate(out)


def yawed(quat: np.ndarray, yaw: float) -> np.ndarray:
    """The orientation `quat` (x, y, z, w) turned by `yaw` about the vertical."""
    from model.data import yaw_matrix
    from model.geometry import matrix_to_quaternion, quaternion_to_matrix

    return matrix_to_quaternion(yaw_matrix(yaw) @ quaternion_to_matrix(quat))


def carried_labels(
    grasps: Grasps, good: np.ndarray, labelled_pose: np.ndarray, pose: np.ndarray
) -> tuple[Grasps, np.ndarray]:
    """An object's labels (world frame, the object at `labelled_pose`) moved with it to `pose`."""
    from .scene import object_pose_matrix

    r0, t0 = object_pose_matrix(labelled_pose)
    r1, t1 = object_pose_matrix(pose)
    rot = r1 @ r0.T
    return grasps.transformed(rot, t1 - rot @ t0), good


def clear_of(obstacles: np.ndarray, grasps: Grasps, params) -> np.ndarray:
    """(N,) bool: the open hand clears the obstacle points and the table, at the grasp and along
    the approach (labels' test, with the labeller's margins), and no obstacle point lies between
    its open fingers: closing, they would squeeze a neighbour or a wall with the object, or stop on it."""
    from .labels import _approach_shifts, _collision_free

    if len(grasps) == 0:
        return np.zeros(0, dtype=bool)
    shifts = _approach_shifts(params, DEFAULT_GRIPPER)
    free = _collision_free(obstacles, grasps, DEFAULT_GRIPPER, params, 0.0, shifts)
    free[free] = ~closing_region_mask(obstacles, grasps[np.flatnonzero(free)], DEFAULT_GRIPPER).any(axis=1)
    return free


def drop_orientations(scene_seed: int, labelled_poses: list[np.ndarray]) -> list[np.ndarray]:
    """Each member's drop quaternion: the orientation it was labelled in, turned by a seeded random yaw."""
    yaws = np.random.default_rng(derive_seed(scene_seed, "yaw")).uniform(-np.pi, np.pi, len(labelled_poses))
    return [yawed(pose[3:7], yaw) for pose, yaw in zip(labelled_poses, yaws)]


def scene_entry(name: str, scene_seed: int, specs: list, drops: list[np.ndarray]) -> str:
    """The scene store's name of a pile: from everything its settling depends on, namely the scene's seed,
    its members' geometry (objects.geometry_entry, from the meshes' bytes), their drop orientations (to
    1e-6), the physics settings, the tray and SCENE_POSES_VERSION. A changed input names another entry."""
    from . import scene
    from .labels import physics_settings
    from .objects import geometry_entry

    tray = [scene.TABLE_HALF_EXTENTS, scene.TRAY_INNER_HALF, scene.TRAY_WALL_HEIGHT, scene.TRAY_WALL_THICKNESS]
    dropping = [scene.CLUTTER_RADIUS, scene.PLACEMENT_TRIES, tray, SCENE_POSES_VERSION]
    members = [[geometry_entry(spec), np.round(d, 6).tolist()] for spec, d in zip(specs, drops)]
    blob = json.dumps([scene_seed, members, physics_settings()["physics"], dropping], sort_keys=True)
    return f"{name}-{hashlib.sha256(blob.encode()).hexdigest()[:16]}"


def build_scene(index: int, members: list, out: str, params: dict, seed: int) -> dict:
    """Builds scenes/scene_NNNN.npz from `members` [(spec, objects/NAME.npz path)]; returns its
    manifest record, or {"name", "split", "reason"} on failure."""
    import traceback

    from . import camera, objects, scene
    from .labels import LabelParams

    name, split = scene_name(index), scene_split(index)
    if len(members) < 2:
        return {"name": name, "split": split, "reason": f"{len(members)} object(s) built in split {split!r}, need 2"}
    s = object_seed(seed, name)
    sc = None
    try:
        models = [objects.load_object(spec) for spec, _ in members]
        labelled = []
        for _, path in members:
            with np.load(path) as z:
                labelled.append((Grasps.from_npz(z, source=str(path)), z["grasp_good"].astype(bool), z["object_pose"]))
        drops = drop_orientations(s, [pose for _, _, pose in labelled])
        stored = SCENE_STORE.get(scene_entry(name, s, [spec for spec, _ in members], drops))
        if stored is None:
            sc = scene.make_clutter_scene(models, seed=s, orientations=drops)
        else:
            sc = scene.placed_clutter_scene(models, stored[0]["poses"], seed=s)
        poses = [sc.pose(b) for b in sc.bodies]
        surfaces = [
            (m.mesh.sample(OBSTACLE_POINTS, seed=derive_seed(s, "surface", i)) @ scene.object_pose_matrix(p)[0].T)
            + p[:3]
            for i, (m, p) in enumerate(zip(models, poses))
        ]
        walls = tray_points()
        lp = {k: v for k, v in params["labels"].items() if k in LabelParams.__dataclass_fields__}
        label_params = LabelParams(**lp)
        all_grasps, all_good = [], []
        for i, ((g, good, labelled_pose), body, pose) in enumerate(zip(labelled, sc.bodies, poses)):
            if not sc.in_workspace(body):
                continue  # fell out of the tray: an obstacle only
            g, good = carried_labels(g, good, labelled_pose, pose)
            others = np.concatenate([walls, *(surfaces[j] for j in range(len(models)) if j != i)])
            good = good & clear_of(others, g, label_params)
            all_grasps.append(g)
            all_good.append(good)
        views = scene.tray_views(SCENE_VIEWS, seed=s)
        clouds = camera.render_views(sc.client, views, max_points_per_view=params["max_points_per_view"], seed=s)
    except Exception as e:  # one scene's crash must not stop the build: record it
        reason = f"{type(e).__name__}: {e} | {traceback.format_exc(limit=3)}"
        return {"name": name, "split": split, "reason": reason}
    finally:
        if sc is not None:
            sc.close()
    grasps = Grasps.concatenate(all_grasps) if all_grasps else Grasps.empty()
    offsets = np.concatenate([[0], np.cumsum([len(c) for c in clouds])]).astype(np.int64)
    path = Path(out) / "scenes" / f"{name}.npz"
    savez_atomic(
        path,
        compressed=True,
        **grasps.to_npz(np.float32, score=False),
        grasp_good=np.concatenate(all_good) if all_good else np.zeros(0, bool),
        view_points=np.concatenate(clouds).astype(np.float32),
        view_offsets=offsets,
        camera_pose=views.astype(np.float32),
        object_names=np.array([spec.name for spec, _ in members]),
        object_poses=np.array(poses, dtype=np.float64),
        labels_version=np.int32(SCENE_LABELS_VERSION),
    )
    return {"name": name, "split": split, "file": f"scenes/{path.name}", "n_objects": len(members)}
