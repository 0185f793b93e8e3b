"""One grasp attempt in a PyBullet scene, shared by the single-object and clutter tasks.

    render one depth view -> POST /detect -> drop infeasible grasps -> execute the best one

The camera sees the objects and the table. The service gets the whole scene cloud with a
workspace crop above the table top, so the network sees the objects only while its collision
check (collision_check=true: the gripper body, opened to the maximum and grown by --clearance,
against every posted point) also tests the hand against the visible table and the other objects.
When no grasp keeps that clearance (flat objects), the attempt asks again with the 2 mm margin of
the client's own test. Client side, with the same collision test (model.gripper), grasps are
dropped whose approach points upwards (the hand would come from below the table) or whose straight
approach from the pre-grasp pose hits the cloud. With --clear-environment (the default), the
service is also given keep-out boxes, the table top and the tray's walls: solids no grasp's open
hand enters, where it closes or on its way in.
The sim gripper of the world executes the first feasible grasp in the service's ranking.
Each attempt also takes a picture for the report (`Attempt.picture`); the task keeps the ones
the report needs (`save_picture`).
"""

from __future__ import annotations

import copy
import textwrap
import time
from dataclasses import dataclass, field, fields
from pathlib import Path

import numpy as np
import pybullet as p
from scipy.spatial import cKDTree

from model.geometry import Grasps
from model.gripper import closing_region_mask, gripper_collides

from .results import verdict
from .world import camera, physics, scene
from .world.labels import LabelParams
from .world.objects import spawn
from .world.sim_gripper import SimGripper

TABLE_MARGIN = 0.10  # m: table points kept around the objects' footprint (where a hand can hit it)
TABLE_POINTS = 3000  # at most this many table points posted (~4 mm apart over the footprint)
MAX_APPROACH_UP = 0.0  # approach · z above this means the hand comes from below the table
COLLISION_MARGIN = LabelParams().collision_margin  # the margin the ground-truth labels keep, 2 mm
# m: the clearance the service's collision check keeps around the open hand (--clearance). The camera sees one side
# of each object: a grasp that fills the hand, or passes a finger a hair from a neighbour, meets what it did not see.
CLEARANCE = 0.006
# How an attempt asks for grasps (protocol_params). 2: the service's collision check keeps COLLISION_MARGIN, and
# --clear-environment gives it keep-out boxes (detect_options); 3: the check keeps --clearance instead, and an attempt
# asks again with COLLISION_MARGIN when nothing keeps it (attempt); 4: the service's antipodal test drops grasps
# whose fingers would land on a seen slope beyond the friction cone (--antipodal-check, on by default); 5: that test
# judges the objects' points only (the workspace crop less the keep-out boxes), not the table beside them. The
# service changed, not the request: the number tells a protocol-4 folder from one made since. 6: the camera's
# position goes with each cloud, so the service also drops grasps whose fingers sweep the space just behind a
# seen surface (--camera-position, on by default; --no-camera-position asks as protocol 5 did). 7: the antipodal
# test also judges a finger sliding on a seen face by that face's outline (--outline-check, on by default;
# --no-outline-check asks as protocol 6 did). 8: the service backs flat objects' grasps off by 5 mm
# first, then 1, 2 and 3 cm (model.detector.BACKOFF_STEPS); every flag is recorded on or off since. 9: the
# service takes keep-out boxes as solids that the open hand, at the grasp and on its way in, may not enter (until 8:
# no posted point in one between the open fingers), so a finger cannot slip between a sparse table's points.
PROTOCOL = 9
# m: --clear-environment's keep-out boxes are a tray's walls grown by this, so every point seen on a wall
# (depth quantisation puts some 0.7 mm off its face) lies in one
FIXTURE_MARGIN = 0.0015
PICTURE_SIZE = (640, 480)  # pixels of a report picture
# What an attempt records beside its reason (`Attempt`): how a failed one failed, and what the service warned of;
# a clutter row carries them too
ATTEMPT_DETAILS = ("touched", "contact_unseen_by", "closed_on", "warnings")


def worker_context(config: dict) -> dict:
    """A sim task's per-worker state (the `setup` of single and clutter): HTTP client, object models."""
    from . import object_sets
    from .client import GraspClient

    client = GraspClient(config["url"])
    info = client.model_info()
    return {
        "client": client,
        "models": object_sets.ModelCache(object_sets.specs_from_dicts(config["objects"])),
        "top_k": config["top_k"],
        "clear_environment": bool(config.get("clear_environment", False)),
        "clearance": float(config.get("clearance", CLEARANCE)),
        "camera_position": bool(config.get("camera_position", False)),
        "antipodal_check": bool(config.get("antipodal_check", False)),
        "outline_check": bool(config.get("outline_check", False)),
        "complete_hidden": bool(config.get("complete_hidden", False)),
        "min_points": int(info.get("min_points", 1)),
        "images": Path(config["out"]) / "images",
    }


def render_scene_cloud(
    client: int, camera_pose: np.ndarray, seed: int, walls: tuple = ()
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """(object points, their body ids, table points) of one view, world frame.

    Object points are cropped as the dataset's are (camera.in_workspace_mask: workspace, table removed); table
    points are kept around the objects' footprint, where a hand could hit the table. Points of
    the `walls` bodies (a tray's) are obstacles too: they join the table points, never objects."""
    depth, seg = camera.render_depth(client, camera_pose, segmentation=True)
    pts = camera.depth_to_points(depth, camera_pose)
    ids = seg[np.isfinite(depth)]  # depth_to_points keeps the finite pixels in this order
    lo, hi = camera.WORKSPACE
    on_wall = np.isin(ids, walls)
    keep = camera.in_workspace_mask(pts) & ~on_wall
    objects, body_ids = pts[keep], ids[keep]
    if len(objects):
        lo_xy, hi_xy = objects[:, :2].min(0) - TABLE_MARGIN, objects[:, :2].max(0) + TABLE_MARGIN
    else:
        lo_xy, hi_xy = lo[:2], hi[:2]
    near = np.all((pts[:, :2] >= lo_xy) & (pts[:, :2] <= hi_xy), axis=1) & (np.abs(pts[:, 2]) <= camera.TABLE_CLEARANCE)
    table = camera.subsample(pts[near], TABLE_POINTS, seed)
    if on_wall.any():
        table = np.concatenate([table, camera.subsample(pts[on_wall], TABLE_POINTS, seed)])
    return objects.astype(np.float32), body_ids, table.astype(np.float32)


def grasp_dict(grasps: Grasps, i: int) -> dict:
    return {
        "rank": int(i),
        "position": grasps.position[i],
        "rotation": grasps.rotation[i],
        "quaternion": grasps.quaternion()[i],
        "width": float(grasps.width[i]),
        "score": float(grasps.score[i]),
    }


def approach_clear(
    cloud: np.ndarray, grasps: Grasps, backoff: float, steps: int = 5, margin: float = COLLISION_MARGIN
) -> np.ndarray:
    """(M,) bool: the open hand (boxes grown by `margin`) is free of the cloud at `steps` poses along
    the straight approach from the pre-grasp pose (`backoff` behind) to the grasp, the path the sim
    gripper travels; any contact on it fails the grasp."""
    clear = np.ones(len(grasps), dtype=bool)
    for s in np.linspace(backoff, 0.0, steps):
        back = Grasps(grasps.position - s * grasps.approach, grasps.rotation, grasps.width, grasps.score)
        clear &= ~gripper_collides(cloud, back, margin=margin)
    return clear


def grasped_body(points: np.ndarray, body_ids: np.ndarray, grasps: Grasps) -> int:
    """The body a grasp is meant for: most of the cloud points in its closing region (else the nearest)."""
    inside = closing_region_mask(points, grasps)[0]
    if inside.any():
        values, counts = np.unique(body_ids[inside], return_counts=True)
        return int(values[np.argmax(counts)])
    return int(body_ids[np.argmin(np.linalg.norm(points - grasps.position[0], axis=1))])


@dataclass
class Attempt:
    """What one attempt did: a part of a trial's record (`to_record` leaves out what did not happen)."""

    outcome: str  # success / failure
    reason: str  # the sim gripper's verdict, or why nothing was executed (too_few_points, no_grasp_detected, ...)
    points_sent: int
    table_points: int
    timings: dict  # render_s, detect_s (a list, so clutter's attempts concatenate), execute_s
    n_grasps: int | None = None
    n_feasible: int | None = None
    grasp_sent: dict | None = None  # the service's best
    grasp_executed: dict | None = None  # the best feasible one
    target_body: int | None = None
    lift_height: float | None = None
    touched: list[str] | None = None  # what the hand touched before closing (a contact failure): `touched_names`
    # ... and how far the nearest of those contacts lies from every posted point (m): far means the camera
    # did not see the surface the hand hit, so no check on the posted cloud could have seen it coming
    contact_unseen_by: float | None = None
    # An empty grasp's: what each finger rests on once closed (`touched_names`; [] a finger that met nothing)
    closed_on: list[list[str]] | None = None
    # The codes of the service's warnings on the answer the attempt used (backed_off, collision_budget_spent, ...)
    warnings: list[str] | None = None
    picture: np.ndarray | None = field(default=None, repr=False)  # RGB at the grasp (hand open); not in the record
    # What the service saw and answered (for evaluator.view); not in the record
    cloud: np.ndarray | None = field(default=None, repr=False)
    grasps: Grasps | None = field(default=None, repr=False)

    @property
    def success(self) -> bool:
        return self.outcome == "success"

    def to_record(self) -> dict:
        kept = (f.name for f in fields(self) if f.name not in ("picture", "cloud", "grasps"))
        return {k: copy.deepcopy(v) for k in kept if (v := getattr(self, k)) is not None}


def protocol_params(args) -> dict:
    """The run parameters of how an attempt asks for and filters grasps, so a folder never mixes two ways:
    PROTOCOL (folders without it were run before protocol 2), --clear-environment, --clearance,
    --antipodal-check, --camera-position and --outline-check, each recorded on or off (--complete-hidden only
    when on). A flag left off asks as an earlier protocol did (--no-outline-check as 6, also
    --no-camera-position as 5, also --no-antipodal-check as 3), but folders of earlier protocols do not resume:
    the service's keep-out test they were run with is gone (protocol 9)."""
    clearance = CLEARANCE if getattr(args, "clearance", None) is None else float(args.clearance)
    antipodal = bool(getattr(args, "antipodal_check", True))
    camera = bool(getattr(args, "camera_position", True))
    outlines = antipodal and camera and bool(getattr(args, "outline_check", True))  # it extends protocol 6
    params = {
        "protocol": PROTOCOL,
        "clear_environment": bool(args.clear_environment),
        "clearance": clearance,
        "antipodal_check": antipodal,
        "camera_position": camera,
        "outline_check": outlines,
    }
    if camera and getattr(args, "complete_hidden", False):  # only when on; the guess needs the camera's position
        params["complete_hidden"] = True
    return params


def detect_options(sc, clear_environment: bool, clearance: float = CLEARANCE) -> dict:
    """The service's options for an attempt in scene `sc`: the collision check keeping `clearance` around the
    open hand (at least the 2 mm of the client's own approach test, so the service's top_k are grasps that test
    can pass), and a crop above the table top, so the network sees the objects (and a tray's walls). With
    clear_environment, also keep-out boxes, the table top and a tray's walls (grown by FIXTURE_MARGIN): the
    service drops grasps whose open hand, at the grasp or on its way in, enters one."""
    lo, hi = camera.WORKSPACE
    box_min, box_max = [lo[0], lo[1], camera.TABLE_CLEARANCE], hi.tolist()
    options = {
        "collision_check": True,
        "collision_margin": clearance,
        "workspace_min": box_min,
        "workspace_max": box_max,
    }
    if not clear_environment:
        return options
    # The table: below the crop, over the workspace and the margin of table points posted around the objects.
    m = TABLE_MARGIN
    boxes = [[lo[0] - m, lo[1] - m, -1.0, hi[0] + m, hi[1] + m, camera.TABLE_CLEARANCE]]
    if sc.tray is not None:
        for centre, half in zip(*scene.tray_walls()):
            c, h = np.asarray(centre), np.asarray(half) + FIXTURE_MARGIN
            boxes.append([*(c - h).tolist(), *(c + h).tolist()])
    return options | {"keep_out": [v for box in boxes for v in box]}


def feasible_grasps(cloud: np.ndarray, grasps: Grasps, backoff: float) -> np.ndarray:
    """Indices, in ranking order, of the grasps the sim gripper may execute: the approach does not point
    upwards and the straight approach is free of the posted `cloud`."""
    ok = (grasps.approach[:, 2] <= MAX_APPROACH_UP) & approach_clear(cloud, grasps, backoff)
    return np.flatnonzero(ok)


def attempt(ctx: dict, sc, hand: SimGripper, camera_pose: np.ndarray, seed: int, look_at=None) -> Attempt:
    """One attempt in scene `sc` with a worker's context `ctx` (`worker_context`): render, detect,
    filter, execute the best feasible grasp. The attempt's `picture` shows the scene with the open
    hand at the executed grasp (or, when none was executed, the scene around `look_at`): the task
    decides whether to keep it."""
    client, top_k, min_points = ctx["client"], ctx["top_k"], ctx["min_points"]
    t0 = time.perf_counter()
    walls = () if sc.tray is None else (sc.tray,)
    objects, body_ids, table = render_scene_cloud(sc.client, camera_pose, seed, walls)
    out = Attempt("failure", "", len(objects), len(table), {"render_s": time.perf_counter() - t0, "detect_s": []})
    look_at = objects.mean(0) if look_at is None and len(objects) else look_at

    def nothing_executed(reason: str) -> Attempt:
        out.reason, out.picture = reason, snapshot(sc, None, look_at)
        return out

    if len(objects) < min_points:
        return nothing_executed("too_few_points")
    cloud = np.concatenate([objects, table])
    camera_position = {"camera_position": camera_pose[:3, 3].tolist()} if ctx["camera_position"] else {}
    antipodal = {"antipodal_check": True} if ctx["antipodal_check"] else {}
    if ctx["outline_check"]:  # recorded only with the antipodal test, which it extends
        antipodal["outline_check"] = True
    completion = {"complete_hidden": True} if ctx["complete_hidden"] else {}  # recorded only with the camera

    def ask(clearance: float):
        options = detect_options(sc, ctx["clear_environment"], clearance) | camera_position | antipodal | completion
        det = client.detect(cloud, top_k=top_k, **options)
        out.timings["detect_s"].append(det.latency_s)
        return det

    det = ask(ctx["clearance"])
    if ctx["clearance"] > COLLISION_MARGIN and not kept_clearance(det):
        # Nothing keeps the clearance (a flat object: the fingertips reach the table): rather than a grasp backed
        # off farther, which holds less of the object, one with the approach test's own margin.
        det = ask(COLLISION_MARGIN)
    out.warnings = sorted({w["code"] for w in det.warnings}) or None
    g = det.grasps
    out.cloud, out.grasps = cloud, g
    out.n_grasps = len(g)
    if len(g) == 0:
        return nothing_executed("no_grasp_detected")
    out.grasp_sent = grasp_dict(g, 0)
    feasible = feasible_grasps(cloud, g, hand.params.backoff)
    out.n_feasible = len(feasible)
    if len(feasible) == 0:
        return nothing_executed("no_feasible_grasp")
    i = int(feasible[0])
    out.grasp_executed = grasp_dict(g, i)
    out.target_body = grasped_body(objects, body_ids, g[i])
    out.picture = snapshot(sc, out.grasp_executed)
    t0 = time.perf_counter()
    result = hand.execute(g.position[i], g.rotation[i], out.target_body)
    out.timings["execute_s"] = time.perf_counter() - t0
    out.outcome = "success" if result.success else "failure"
    out.reason, out.lift_height = result.reason, result.lift_height
    if result.touched:
        out.touched = touched_names(sc, result.touched, out.target_body)
        out.contact_unseen_by = float(cKDTree(cloud).query(np.asarray(result.contact_points))[0].min())
    if result.closed_on is not None:
        out.closed_on = [touched_names(sc, finger, out.target_body) for finger in result.closed_on]
    return out


def kept_clearance(det) -> bool:
    """Whether the service found grasps free at the asked margin: some, and not moved back (`backed_off`)."""
    return len(det.grasps) > 0 and not any(w.get("code") == "backed_off" for w in det.warnings)


def touched_names(sc, bodies, target: int) -> list[str]:
    """What the hand touched, in words: "target", "table", "tray" or "object <name>" (a neighbour)."""
    names = {sc.table: "table", target: "target"}
    if sc.tray is not None:
        names[sc.tray] = "tray"
    names.update({b: f"object {m.name}" for b, m in zip(sc.bodies, sc.models) if b != target})
    return sorted(names.get(b, f"body {b}") for b in bodies)


def picture_title(rec: dict) -> str:
    """A picture's title: what was tried and how it ended."""
    g = rec.get("grasp_executed")
    grasp = f" (rank {g['rank']}, score {g['score']:.2f}, width {1000 * g['width']:.0f} mm)" if g else ""
    return f"{verdict(rec)}{grasp}"


def snapshot(sc, grasp: dict | None, look_at=None, size=PICTURE_SIZE) -> np.ndarray:
    """An RGB picture for the report: the scene with the open hand placed at `grasp` (or, with no
    grasp, the scene around `look_at`).

    It is drawn in a world of its own (a copy of the table and the objects at their poses, and a
    hand), because moving the scene's own hand into the objects and back changes what the
    simulation does next: a picture must never change a result. (A picture for people, not a
    sensor: PyBullet's own look-at camera; no cloud is made of it.)
    """
    client = physics.connect()
    try:
        scene.make_table(client)
        if sc.tray is not None:
            scene.make_tray(client)
        for body, model in zip(sc.bodies, sc.models):
            pose = sc.pose(body)
            spawn(client, model, pose[:3], pose[3:])
        if grasp is not None:
            hand = SimGripper(client)
            p.resetBasePositionAndOrientation(
                hand.body, list(grasp["position"]), list(grasp["quaternion"]), physicsClientId=client
            )
            target = np.asarray(grasp["position"], dtype=np.float64)
        else:
            target = np.asarray([0.0, 0.0, 0.05] if look_at is None else look_at, dtype=np.float64)
        # close enough that the fingers and the object fill the picture
        view = p.computeViewMatrix(list(target + [0.2, -0.2, 0.2]), list(target), [0, 0, 1])
        proj = p.computeProjectionMatrixFOV(45, size[0] / size[1], 0.05, 3.0)
        _, _, rgb, _, _ = p.getCameraImage(
            size[0],
            size[1],
            view,
            proj,
            renderer=p.ER_TINY_RENDERER,
            flags=p.ER_NO_SEGMENTATION_MASK,
            physicsClientId=client,
        )
    finally:
        physics.disconnect(client)
    return np.asarray(rgb, dtype=np.uint8).reshape(size[1], size[0], 4)[:, :, :3]


def save_picture(path: Path, rgb: np.ndarray, title: str) -> None:
    """The picture, pixel for pixel, as a JPEG with a title (up to 2 lines) above it, readable at full size."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    h, w = rgb.shape[:2]
    head = 60  # pixels of title
    fig = plt.figure(figsize=(w / 100, (h + head) / 100), dpi=100)
    ax = fig.add_axes((0, 0, 1, h / (h + head)))
    ax.imshow(rgb)
    ax.set_axis_off()
    fig.text(
        0.5, 1 - 0.5 * head / (h + head), "\n".join(textwrap.wrap(title, 72)[:2]), ha="center", va="center", fontsize=12
    )
    path.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(path, dpi=100, format="jpeg", pil_kwargs={"quality": 85})
    plt.close(fig)
