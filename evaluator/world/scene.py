"""Seeded PyBullet scenes: a table, one object in a random stable pose, or a clutter pile in a tray.

    from evaluator.world import objects, scene
    models = [objects.load_object(s) for s in objects.random_urdfs_objects()[:7]]
    sc = scene.make_single_object_scene(models[0], seed=3)     # Scene(client, table, bodies, poses)
    sc = scene.make_clutter_scene(models, seed=3)              # 7 objects dropped into the tray, settled
    sc.pose(body) -> (7,) position + quaternion (x, y, z, w); sc.in_tray(body); sc.close()

The table top is the plane z = 0 (world frame, z up); the workspace centre is the origin.
A stable pose comes from physics: the object is dropped in a uniformly random orientation from
just above the table and simulated until it rests, so the pose is one the object really rests in.
The same model and seed give the same scene (PyBullet is deterministic in DIRECT mode).

Clutter is dropped into a low-walled tray (as VGN/GIGA drop their piles into a box), but the walls
stay: they are static collision bodies the hand must clear, and cameras see them. The tray's
inner area is a 30 cm square (VGN's workspace) inside camera.WORKSPACE, and every camera of
`tray_views` sees the whole tray (tests/test_world_scene.py).
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np
import pybullet as p

from . import camera, physics
from .camera import WORKSPACE
from .objects import ObjectModel, spawn

TABLE_HALF_EXTENTS = (0.5, 0.5, 0.025)
CLUTTER_OBJECTS = 7  # the paper's clutter scene
CLUTTER_RADIUS = 0.08  # m: objects are dropped above a disc of this radius
TRAY_INNER_HALF = 0.15  # m: the tray's inner area is a 30 cm square, VGN's workspace
TRAY_WALL_HEIGHT = 0.03  # m: low enough for side grasps of most objects, high enough to stop a roll
TRAY_WALL_THICKNESS = 0.01  # m
# Cameras on a clutter scene: aimed at the pile from 0.6-0.75 m (the single-object views' 0.45 m
# would cut off the tray's near corners), so every view holds the whole tray.
TRAY_VIEW_TARGET = (0.0, 0.0, 0.05)
TRAY_VIEWS = camera.ViewSampling(distance=(0.6, 0.75))
PLACEMENT_TRIES = 8  # seeded drops of an object (single, or one of a pile) before it counts as one that will not rest


@dataclass
class Scene:
    client: int
    table: int
    bodies: list[int] = field(default_factory=list)  # object bodies, in the order of the models
    models: list[ObjectModel] = field(default_factory=list)
    seed: int = 0
    tray: int | None = None  # the tray's static body (clutter scenes), None without one

    def in_tray(self, body: int) -> bool:
        """The body's centre lies over the tray's inner area (True in a scene without a tray)."""
        x, y = self.pose(body)[:2]
        return self.tray is None or bool(max(abs(x), abs(y)) <= TRAY_INNER_HALF)

    placement_tries: int = 1  # drops it took for the single object to rest in the workspace
    redrops: int = 0  # clutter: drops of objects that had ended outside the tray

    def pose(self, body: int) -> np.ndarray:
        pos, quat = p.getBasePositionAndOrientation(body, physicsClientId=self.client)
        return np.array(pos + quat, dtype=np.float64)

    def remove(self, body: int) -> None:
        i = self.bodies.index(body)
        p.removeBody(body, physicsClientId=self.client)
        del self.bodies[i], self.models[i]

    def in_workspace(self, body: int) -> bool:
        """The body rests over the workspace, and in the tray if the scene has one (not rolled away,
        thrown over a wall or fallen off the table)."""
        lo, hi = WORKSPACE
        pos = self.pose(body)[:3]
        return bool(np.all(pos[:2] >= lo[:2]) and np.all(pos[:2] <= hi[:2]) and pos[2] > -0.05 and self.in_tray(body))

    def close(self) -> None:
        physics.disconnect(self.client)


def make_table(client: int) -> int:
    hx, hy, hz = TABLE_HALF_EXTENTS
    col = p.createCollisionShape(p.GEOM_BOX, halfExtents=[hx, hy, hz], physicsClientId=client)
    vis = p.createVisualShape(
        p.GEOM_BOX, halfExtents=[hx, hy, hz], rgbaColor=[0.6, 0.6, 0.6, 1], physicsClientId=client
    )
    table = p.createMultiBody(0, col, vis, [0, 0, -hz], physicsClientId=client)
    p.changeDynamics(table, -1, lateralFriction=physics.TABLE_FRICTION, physicsClientId=client)
    return table


def tray_walls() -> tuple[list, list]:
    """(centres, half extents) of the tray's four wall boxes, world frame."""
    h, t, inner = TRAY_WALL_HEIGHT, TRAY_WALL_THICKNESS, TRAY_INNER_HALF
    long_half, mid = inner + t, inner + t / 2  # walls along x span the corners
    halves = [[long_half, t / 2, h / 2], [long_half, t / 2, h / 2], [t / 2, inner, h / 2], [t / 2, inner, h / 2]]
    centres = [[0, mid, h / 2], [0, -mid, h / 2], [mid, 0, h / 2], [-mid, 0, h / 2]]
    return centres, halves


def make_tray(client: int) -> int:
    """Four static walls around the tray's inner area, one compound body standing on the table."""
    centres, halves = tray_walls()
    kw = {"shapeTypes": [p.GEOM_BOX] * 4, "halfExtents": halves, "physicsClientId": client}
    col = p.createCollisionShapeArray(collisionFramePositions=centres, **kw)
    vis = p.createVisualShapeArray(visualFramePositions=centres, rgbaColors=[[0.45, 0.45, 0.5, 1]] * 4, **kw)
    tray = p.createMultiBody(0, col, vis, [0, 0, 0], physicsClientId=client)
    p.changeDynamics(tray, -1, lateralFriction=physics.TABLE_FRICTION, physicsClientId=client)
    return tray


def tray_views(n: int, seed: int) -> np.ndarray:
    """(n, 4, 4) camera poses around the tray (camera.views_around with TRAY_VIEWS), each seeing all of it."""
    return camera.views_around(TRAY_VIEW_TARGET, n, seed=seed, sampling=TRAY_VIEWS)


def empty_scene(seed: int = 0, tray: bool = False) -> Scene:
    """The table (and the tray when asked for), no objects."""
    client = physics.connect()
    sc = Scene(client, make_table(client), seed=seed)
    if tray:
        sc.tray = make_tray(client)
    return sc


def random_quaternion(rng: np.random.Generator) -> np.ndarray:
    """Uniform random rotation (x, y, z, w)."""
    q = rng.normal(size=4)
    return q / np.linalg.norm(q)


def _drop_height(model: ObjectModel) -> float:
    return float(np.linalg.norm(model.mesh.vertices, axis=1).max()) + physics.DROP_CLEARANCE


def _resting_height(model: ObjectModel, quat: np.ndarray) -> float:
    """Height of the object's origin when its lowest point, in orientation `quat`, touches z = 0."""
    from model.geometry import quaternion_to_matrix

    return float(-(model.mesh.vertices @ quaternion_to_matrix(np.asarray(quat)).T)[:, 2].min())


def make_single_object_scene(model: ObjectModel, seed: int, tries: int = PLACEMENT_TRIES) -> Scene:
    """The table and one object, dropped in a random orientation at the centre, at rest.

    An object that does not come to rest in the workspace (a round one rolls away) is dropped
    again in a new seeded orientation, up to `tries` drops in all; `placement_tries` says how many
    it took. When none rests, the last scene is returned: the caller checks `in_workspace`."""
    for attempt in range(tries):
        # Drop 0 draws from the seed itself and falls from the height of the object's largest radius,
        # so a scene that rests at once is what it always was. A re-drop is gentler: the lowest point
        # of the object starts just above the table, so it has little energy to roll away with.
        rng = np.random.default_rng(seed if attempt == 0 else [seed, attempt])
        quat = random_quaternion(rng)
        height = _drop_height(model) if attempt == 0 else _resting_height(model, quat) + 0.002
        sc = empty_scene(seed)
        body = spawn(sc.client, model, [0, 0, height], quat)
        sc.bodies.append(body)
        sc.models.append(model)
        sc.placement_tries = attempt + 1
        physics.settle(sc.client, [body])
        if sc.in_workspace(body) or attempt == tries - 1:
            return sc
        sc.close()


def make_clutter_scene(models: list[ObjectModel], seed: int, orientations: list | None = None) -> Scene:
    """Objects (the paper: 7 different ones) dropped one by one into the tray, settled.

    Each is dropped physics.CLUTTER_DROP_CLEARANCE above the pile so far, over a random spot of a disc
    of CLUTTER_RADIUS at the tray's centre, in a random orientation (or the given quaternions, one
    per model); the walls keep most of what rolls or bounces. An object that ends outside the tray
    anyway (it bounced over a wall, or a later drop knocked it out) is dropped again, as a single
    object that rolls away is (`redrops` counts them), up to PLACEMENT_TRIES drops of it: the scene
    is the pile of all the objects in the tray, and a scene must not fail for what its making did.
    One that is still outside stays in the scene (the evaluator sees what a camera sees, and removes
    it as fallen out)."""
    if not models:
        raise ValueError("a clutter scene needs at least one object")
    rng = np.random.default_rng(seed)
    sc = empty_scene(seed, tray=True)
    drops = [0] * len(models)

    def drop(i: int, draw: np.random.Generator, others: list[int]) -> int:
        r, a = CLUTTER_RADIUS * np.sqrt(draw.uniform()), draw.uniform(0, 2 * np.pi)
        top = max((p.getAABB(b, physicsClientId=sc.client)[1][2] for b in others), default=0.0)
        start = [r * np.cos(a), r * np.sin(a), top + _drop_height(models[i]) + physics.CLUTTER_DROP_CLEARANCE]
        quat = random_quaternion(draw)  # drawn either way, so given orientations change nothing else
        drops[i] += 1
        return spawn(sc.client, models[i], start, quat if orientations is None else orientations[i])

    for i, model in enumerate(models):
        sc.bodies.append(drop(i, rng, sc.bodies))
        sc.models.append(model)
        physics.settle(sc.client, sc.bodies, max_steps=720)
        # A re-drop draws from its own stream, so a scene whose objects all stayed in is what it always was.
        while outside := [k for k, b in enumerate(sc.bodies) if not sc.in_workspace(b) and drops[k] < PLACEMENT_TRIES]:
            for k in outside:
                p.removeBody(sc.bodies[k], physicsClientId=sc.client)
                others = [b for j, b in enumerate(sc.bodies) if j != k]
                sc.bodies[k] = drop(k, np.random.default_rng([seed, k, drops[k]]), others)
            physics.settle(sc.client, sc.bodies, max_steps=720)
    physics.settle(sc.client, sc.bodies)
    sc.redrops = sum(drops) - len(models)
    return sc


def placed_clutter_scene(models: list[ObjectModel], poses: np.ndarray, seed: int) -> Scene:
    """The tray with each model at its pose (N, 7) as make_clutter_scene left it, without stepping the
    physics: a pile settled before, its poses kept (scene_dataset.SCENE_STORE)."""
    if len(models) != len(poses):
        raise ValueError(f"{len(models)} models but {len(poses)} poses")
    sc = empty_scene(seed, tray=True)
    for model, pose in zip(models, poses):
        sc.bodies.append(spawn(sc.client, model, pose[:3], pose[3:7]))
        sc.models.append(model)
    return sc


def object_pose_matrix(pose: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """(7,) pose -> (R, t) with world = R @ object + t."""
    from model.geometry import quaternion_to_matrix

    return quaternion_to_matrix(np.asarray(pose[3:7])), np.asarray(pose[:3], dtype=np.float64)
