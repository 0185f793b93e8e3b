"""Ground-truth grasps of one object, GPG-style, on its full mesh (world frame, numpy only).

Candidates (all seeded):
1. surface points with outward normals are sampled on the outer mesh surface (`ObjectModel`);
2. at an anchor point the closing axis is the normal tilted by a random angle (up to
   `max_tilt_deg`, so both antipodal and non-antipodal candidates arise), the approach axis a
   random direction orthogonal to it (not from below the table), and a random hand depth;
3. the hand is re-centred between the outermost object points of its closing region, as
   closing fingers would meet the object.
Rejected (neither good nor bad): the open gripper (fingers at maximum opening and palm, boxes
grown by `collision_margin`) collides with the object, or with it along the straight approach
from the pre-grasp pose `backoff` behind; any part of the hand dips below the table top; fewer
than `min_enclosed` object points in the closing region. Collision and enclosure are exactly
`model.gripper.gripper_collides` and `in_closing_region` (the box test of `closing_region_mask`),
the service's own filters.
Label: good when both contact patches (object points within `patch` of each finger's first
contact) have a mean normal inside the friction cone of half-angle atan(mu) about the closing
line; bad when one of them lies outside the wider cone atan(bad_mu) and one finger meets only
an edge or a point (patch narrower than `bad_max_patch`); neither (dropped) otherwise.
`width` is the opening the grasp needs (distance between the contacts).

`label_object(model, pose, params)` returns these analytic labels (the candidates).

Physics (`LabelParams.physics`, on by default since labeller version 5): the analytic labels are
candidates, executed by the project's sim gripper on the object at rest alone on the table
(`verify.py`; sim_gripper.SimGripper.execute with lighter settings whose verdicts agree with the
full execution, bench/bench_labels.py --agreement):
- good: an analytic good candidate whose open hand clears the object and the table along the
  approach at `collision_perturbations` perturbed poses (the collision test above), and that
  succeeds at its own pose and at `perturbations` poses moved by `perturb_offset` and turned by
  `perturb_tilt_deg` (seeded), every one of them;
- bad: an analytic good candidate that fails at its own pose (a hard negative: it looks right),
  then analytic bad candidates that fail at their own pose;
- dropped (neither): a good candidate that holds at its pose but fails a perturbed one (fragile),
  and an analytic bad candidate that holds (physics says it is not bad).
With `judge_undecided` the candidates the analytic test leaves undecided are tried too, after the
analytic good ones and only for what they left of the `physics_good` budget; one becomes a good
label when it holds at its own pose and at `undecided_perturbations` perturbed ones (more than an
analytic good one must survive; ones that fail are not kept).
Candidates are tried in a seeded random order until `physics_good` good and `physics_bad` bad
labels are found or the candidates run out. `object_labels` is the labeller (analytic, then
physics when on); `cached_labels` caches it per object, pose, parameters, gripper, physics
settings and LABELLER_VERSION (same seed, same labels).
"""

from __future__ import annotations

import hashlib
import json
from dataclasses import asdict, dataclass, field
from pathlib import Path

import numpy as np

from model.fileio import savez_atomic
from model.geometry import Grasps, rotation_from_approach_closing
from model.gripper import (
    DEFAULT_GRIPPER,
    PRE_GRASP_BACKOFF,
    GripperSpec,
    grasp_frame_coordinates,
    gripper_collides,
    hand_corners,
    in_closing_region,
)

from .objects import ObjectModel, ObjectSpec, cache_dir, content_key
from .scene import object_pose_matrix
from .store import BundleStore

LABELLER_VERSION = 5  # part of every cache key: bump whenever labels would change (5: verified by physics)


@dataclass(frozen=True)
class LabelParams:
    # Antipodal test: good when both contact normals lie within atan(mu) of the closing line, bad
    # when one lies beyond atan(bad_mu); in between a grasp is neither (not kept). mu = 0.4 (22°)
    # is a margin below the simulated finger friction 0.5; bad_mu = tan 60° is clearly outside.
    # Physics (validate_labels) shows why the gap: with a squeeze that just holds the object,
    # grasps with contacts at 25-60° succeed a third to a half of the time: they blur both classes.
    mu: float = 0.4
    bad_mu: float = 1.732
    bad_max_patch: float = 0.002  # m: a bad grasp's narrower contact patch spans less (x + z extent)
    n_points: int = 1200  # surface points for collision, enclosure and contacts (~5 mm apart)
    n_coarse: int = 250  # of them, the subset for the cheap first pass
    n_anchors: int = 1500  # anchor points per round
    n_approach: int = 4  # approach directions tried per anchor
    max_tilt_deg: float = 60.0  # closing axis drawn within this angle of the anchor's normal
    collision_margin: float = 0.002  # m: the hand's boxes grow by this for the collision test
    table_clearance: float = 0.003  # m: the hand stays this far above the table top
    backoff: float = PRE_GRASP_BACKOFF  # m: pre-grasp distance behind the grasp along the approach
    min_enclosed: int = 10  # object points the closing region must hold
    patch: float = 0.002  # m: contact patch depth
    min_contact_depth: float = 0.006  # m: a good grasp's contacts reach this far in from the fingertips
    target_good: int = 500  # stop sampling once this many good grasps are found
    max_bad: int = 300  # keep at most this many bad ones (seeded subsample)
    batch: int = 250  # hands per full check
    max_rounds: int = 20  # enough for 500 good on nearly every random_urdfs object (~2 s each)
    # Physics verification of the candidates above (module docstring).
    physics: bool = True
    physics_good: int = 50  # verified good labels kept per object (at most): the build-time budget (docs/dataset.md)
    physics_bad: int = 50  # physics-failed labels kept per object (at most)
    perturbations: int = 2  # perturbed executions a good label must also survive
    perturb_offset: float = 0.005  # m
    perturb_tilt_deg: float = 5.0
    # Before physics, good candidates whose open hand hits the object or the table on the approach
    # at any of this many perturbed poses are dropped (cheap; in physics they fail by a contact
    # before closing, which 2 perturbed executions alone caught too rarely: validation, 9 of 14
    # failures of good labels).
    collision_perturbations: int = 12
    # Lighter execution for verification (ExecutionParams otherwise the evaluator's, physics.py's
    # constants): a close just long enough for the fingers' travel, a shorter hold and fewer
    # solver iterations; bench/bench_labels.py --agreement measures the agreement. Measured to
    # change verdicts, so left as the evaluator's: the lift (objects slide in the fingers while
    # rising, and success, risen by half the lift, depends on its length); the approach path (a
    # 2 cm one passed 9 of 60 executions on one object that the 5 cm one failed: perturbed poses
    # hit the object anywhere on it); the approach speed (0.5 m/s passed 11 of 120 executions on
    # two objects that 0.1 m/s stops with a contact before closing).
    sim_close_settle: float = 0.1  # s the fingers squeeze after their longest travel (from the maximum opening)
    sim_hold_time: float = 0.5  # s
    sim_solver_iterations: int = 50
    # Physics also judges the candidates the antipodal test leaves undecided (neither good nor
    # bad), after the analytic good ones and only while fewer than physics_good of those held: on
    # meshes where few analytic good candidates clear their perturbed poses (the held-out lego)
    # physics holds grasps with contacts 27-53 degrees off the closing line that the test never
    # proposes. Off by default: the training datasets' labels were made without it.
    judge_undecided: bool = False
    # Perturbed executions an undecided candidate must survive: more than an analytic good one,
    # since nothing but physics vouches for it.
    undecided_perturbations: int = 4
    seed: int = 0

    def to_dict(self) -> dict:
        """The parameters as stored and hashed. The undecided candidates' fields came after labels
        were stored and enter only when judge_undecided is on, so labels made without it keep their
        keys (their store entries stay valid)."""
        d = asdict(self)
        return d if self.judge_undecided else {k: v for k, v in d.items() if k not in _UNDECIDED_FIELDS}


_UNDECIDED_FIELDS = ("judge_undecided", "undecided_perturbations")


@dataclass
class Labels:
    grasps: Grasps  # world frame; score = the larger contact angle to the closing line, degrees
    good: np.ndarray  # (G,) bool
    n_candidates: int  # candidates sampled in all (before rejection)
    n_executed: int = 0  # grasp executions in physics that decided these labels
    # Analytic candidates neither good nor bad, for physics to judge (label_object keeps them
    # only with LabelParams.judge_undecided; never stored)
    undecided: Grasps = field(default_factory=Grasps.empty)

    @property
    def n_good(self) -> int:
        return int(self.good.sum())

    @property
    def n_bad(self) -> int:
        return int((~self.good).sum())


def _perpendicular_basis(v: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Two unit vectors orthogonal to each row of v and to each other."""
    helper = np.where(np.abs(v[:, [0]]) < 0.9, [[1.0, 0, 0]], [[0, 1.0, 0]])
    e1 = np.cross(v, helper)
    e1 /= np.linalg.norm(e1, axis=1, keepdims=True)
    return e1, np.cross(v, e1)


def _candidates(
    points, normals, rng, params: LabelParams, gripper: GripperSpec, table_z: float | None, max_tilt_deg: float
) -> Grasps:
    n = params.n_anchors * params.n_approach
    idx = rng.integers(len(points), size=n)
    anchor, normal = points[idx], normals[idx]
    # Closing axis: the normal tilted by a random angle about a random perpendicular axis.
    e1, e2 = _perpendicular_basis(normal)
    tilt = np.deg2rad(max_tilt_deg) * np.sqrt(rng.uniform(size=(n, 1)))  # uniform over the cap's area
    phi = rng.uniform(0, 2 * np.pi, size=(n, 1))
    closing = np.cos(tilt) * normal + np.sin(tilt) * (np.cos(phi) * e1 + np.sin(phi) * e2)
    # Approach: a random direction orthogonal to the closing axis within 90° of the most downward
    # one there is (on a table, hands come from the upper half-space; any when closing is vertical).
    f1, f2 = _perpendicular_basis(closing)
    down = np.array([0.0, 0.0, -1.0]) + closing[:, [2]] * closing  # -z minus its closing component
    down_ok = np.linalg.norm(down, axis=1, keepdims=True) > 1e-3
    f1 = np.where(down_ok, down / np.maximum(np.linalg.norm(down, axis=1, keepdims=True), 1e-9), f1)
    f2 = np.cross(closing, f1)
    psi = rng.uniform(-np.pi / 2, np.pi / 2, size=(n, 1))
    approach = np.cos(psi) * f1 + np.sin(psi) * f2
    # The anchor lies on the +y side of the open hand, a random way in (a hand set wide
    # around the anchor would take in far parts of the object too), at a random hand depth.
    d = gripper.finger_depth / 2 - 0.004
    depth = rng.uniform(-d, d, size=(n, 1))
    inset = rng.uniform(0.005, gripper.max_opening / 2 - 0.006, size=(n, 1))
    centre = anchor - closing * inset + approach * depth
    keep = approach[:, 2] < 0.3  # approaches from below the table would hit it anyway
    g = Grasps(centre[keep], rotation_from_approach_closing(approach[keep], closing[keep]), gripper.max_opening, 0.0)
    if table_z is not None:
        # Cheap pre-filter before any point test: re-centring later moves the hand by at most
        # half the opening along the closing axis, so this only drops hands that must hit the table.
        # Hands from above may still be pulled back (_pull_back), so only the others are dropped.
        slack = np.abs(g.closing[:, 2]) * gripper.max_opening / 2
        clear = hand_corners(g, gripper)[:, :, 2].min(1) + slack > table_z + params.table_clearance
        g = g[np.flatnonzero(clear | (g.approach[:, 2] < -0.1))]
    return g


def _extremes(mask: np.ndarray, y: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    return np.where(mask, y, -np.inf).max(1), np.where(mask, y, np.inf).min(1)


def _pull_back(g: Grasps, gripper: GripperSpec, table_z: float, clearance: float) -> np.ndarray:
    """Moves hands that dip below the table back along their approach (as GPG pushes a hand only
    as deep as it is free); returns which hands are now clear of the table (g is changed)."""
    deficit = table_z + clearance - hand_corners(g, gripper)[:, :, 2].min(1)
    az = g.approach[:, 2]
    movable = az < -0.1  # approaching from above: backing off raises the hand
    delta = np.where((deficit > 0) & movable, deficit / np.maximum(-az, 1e-9), 0.0)
    g.position = g.position - delta[:, None] * g.approach
    return (deficit <= 0) | (movable & (delta <= gripper.finger_depth))


def _recentre(points: np.ndarray, g: Grasps, gripper: GripperSpec, min_enclosed: int):
    """Centres each hand between the outermost enclosed points along its closing axis; returns
    the hands that enclose enough points (g is changed) and their masks before the move."""
    coords = grasp_frame_coordinates(points, g)
    mask = in_closing_region(coords, gripper)
    ok = mask.sum(1) >= min_enclosed
    ymax, ymin = _extremes(mask, coords[1])
    shift = np.where(ok, (np.where(ok, ymax, 0) + np.where(ok, ymin, 0)) / 2, 0.0)
    g.position = g.position + g.closing * shift[:, None]
    return ok


def _collision_free(
    points, g: Grasps, gripper: GripperSpec, params: LabelParams, table_z: float | None, shifts
) -> np.ndarray:
    """The open hand is free of the object (and the table) at each shift back along the approach."""
    ok = np.ones(len(g), dtype=bool)
    for s in shifts:
        idx = np.flatnonzero(ok)
        if len(idx) == 0:
            break
        back = Grasps(g.position[idx] - s * g.approach[idx], g.rotation[idx], g.width[idx], 0.0)
        free = ~gripper_collides(points, back, gripper, margin=params.collision_margin)
        if table_z is not None:
            free &= hand_corners(back, gripper)[:, :, 2].min(1) > table_z + params.table_clearance - 1e-9
        ok[idx] = free
    return ok


def _approach_shifts(params: LabelParams, gripper: GripperSpec) -> np.ndarray:
    """Shifts back along the approach, spaced by no more than the palm depth: they sweep the whole
    straight approach path."""
    step = min(gripper.palm_depth, gripper.finger_depth)
    return np.unique(np.append(np.arange(0.0, params.backoff, step), params.backoff))


def _feasible(points, g: Grasps, params: LabelParams, gripper: GripperSpec, table_z: float | None) -> Grasps:
    """The hands that, centred on what they enclose and pushed only as deep as the table allows,
    are free of the object and the table at the grasp and along the approach."""
    g = g[np.flatnonzero(_recentre(points, g, gripper, params.min_enclosed))]
    if table_z is not None:
        g = g[np.flatnonzero(_pull_back(g, gripper, table_z, params.table_clearance))]
    g = g[np.flatnonzero(_collision_free(points, g, gripper, params, table_z, _approach_shifts(params, gripper)))]
    # Pulling back changed what the fingers meet: centre once more and re-check the grasp pose.
    g = g[np.flatnonzero(_recentre(points, g, gripper, params.min_enclosed))]
    return g[np.flatnonzero(_collision_free(points, g, gripper, params, table_z, [0.0]))]


def _label_batch(points, normals, g: Grasps, params: LabelParams, gripper: GripperSpec, table_z: float | None):
    """Full check of candidate hands: the feasible ones and their good and bad masks (a hand
    neither good nor bad is undecided)."""
    g = _feasible(points, g, params, gripper, table_z)
    # Contacts: the outermost enclosed points on each side and the patches behind them.
    coords = grasp_frame_coordinates(points, g)
    x, y, zc = coords  # (M, N) each: approach, closing, third axis
    mask = in_closing_region(coords, gripper)
    ymax, ymin = _extremes(mask, y)
    left = mask & (y >= ymax[:, None] - params.patch)
    right = mask & (y <= ymin[:, None] + params.patch)
    n_left = left.astype(np.float64) @ normals  # summed normals of each patch, (M, 3)
    n_right = right.astype(np.float64) @ normals
    cos_cone = np.cos(np.arctan(params.mu))
    cos_l = np.sum(n_left * g.closing, 1) / np.maximum(np.linalg.norm(n_left, axis=1), 1e-12)
    cos_r = -np.sum(n_right * g.closing, 1) / np.maximum(np.linalg.norm(n_right, axis=1), 1e-12)
    worst = np.minimum(cos_l, cos_r)
    # Each finger must meet the object at least min_contact_depth in from its tip: a grasp held
    # by the fingertips alone pivots out under gravity (physics says so, see validate_labels).
    reach = gripper.finger_depth / 2 - params.min_contact_depth
    deep = (np.where(left, x, np.inf).min(1) <= reach) & (np.where(right, x, np.inf).min(1) <= reach)
    good = (worst >= cos_cone) & deep
    # Bad: outside the wide cone, and one finger meets only an edge or a point (its patch spans
    # less than bad_max_patch): a pad pressing a real area of face still holds often (physics).

    def span(side):
        return sum(np.where(side, c, -np.inf).max(1) - np.where(side, c, np.inf).min(1) for c in (x, zc))

    narrow = np.minimum(span(left), span(right)) < params.bad_max_patch
    bad = (worst <= np.cos(np.arctan(params.bad_mu))) & narrow & ~good
    g.width = ymax - ymin
    # score: the larger of the two contact angles to the closing line, degrees (for analysis)
    g.score = np.rad2deg(np.arccos(np.clip(worst, -1, 1)))
    return g, good, bad


def _surface(model: ObjectModel, pose: np.ndarray | None, params: LabelParams) -> tuple[np.ndarray, np.ndarray]:
    """The labeller's surface points and normals, in the world frame at pose (None: object frame)."""
    pts, nrm = model.sample_surface(params.n_points, seed=params.seed)
    if pose is None:
        return pts, nrm
    R, t = object_pose_matrix(pose)
    return pts @ R.T + t, nrm @ R.T


def label_object(
    model: ObjectModel,
    pose: np.ndarray | None = None,
    params: LabelParams = LabelParams(),
    gripper: GripperSpec = DEFAULT_GRIPPER,
    table_z: float | None = 0.0,
) -> Labels:
    """Labelled grasps of the object resting at pose ((7,) position + quaternion; None: object
    frame, no table) in the world frame. Deterministic for the same inputs."""
    rng = np.random.default_rng(params.seed)
    pts, nrm = _surface(model, pose, params)
    if pose is None:
        table_z = None
    goods, bads, undecided, n_cand, n_good, n_bad = [], [], [], 0, 0, 0
    for _ in range(params.max_rounds):
        # Once there are enough bad grasps, tilt less: the candidates are then mostly antipodal
        # (only what is sampled changes; the test stays the same). Not earlier: bad labels from
        # little-tilted candidates are mostly edge artefacts that physics holds (32% vs 27%).
        tilt = params.max_tilt_deg if n_bad < params.max_bad else np.rad2deg(np.arctan(params.mu))
        g = _candidates(pts, nrm, rng, params, gripper, table_z, tilt)
        n_cand += params.n_anchors * params.n_approach
        # A coarse pass on a random subset of the points (the sample is in random order) drops
        # most hopeless hands cheaply; survivors are checked in full, batch by batch, until
        # there are enough of both classes.
        g = _feasible(pts[: params.n_coarse], g, params, gripper, table_z)
        for start in range(0, len(g), params.batch):
            b, good, bad = _label_batch(
                pts, nrm, g[np.arange(start, min(start + params.batch, len(g)))], params, gripper, table_z
            )
            goods.append(b[np.flatnonzero(good)])
            bads.append(b[np.flatnonzero(bad)])
            if params.judge_undecided:
                undecided.append(b[np.flatnonzero(~good & ~bad)])
            n_good, n_bad = n_good + int(good.sum()), n_bad + int(bad.sum())
            if n_good >= params.target_good and n_bad >= params.max_bad:
                break
        if n_good >= params.target_good:
            break
    good_g, bad_g = Grasps.concatenate(goods), Grasps.concatenate(bads)
    if len(good_g) > params.target_good:
        good_g = good_g[np.sort(rng.choice(len(good_g), params.target_good, replace=False))]
    if len(bad_g) > params.max_bad:
        bad_g = bad_g[np.sort(rng.choice(len(bad_g), params.max_bad, replace=False))]
    grasps = Grasps.concatenate([good_g, bad_g])
    open_g = Grasps.concatenate(undecided)
    if len(open_g) > params.target_good:
        open_g = open_g[np.sort(rng.choice(len(open_g), params.target_good, replace=False))]
    return Labels(grasps, np.arange(len(grasps)) < len(good_g), n_cand, undecided=open_g)


def verify_labels(
    model: ObjectModel,
    pose: np.ndarray,
    candidates: Labels,
    params: LabelParams = LabelParams(),
    gripper: GripperSpec = DEFAULT_GRIPPER,
) -> Labels:
    """The candidates judged by physics (module docstring); deterministic for the same inputs."""
    from .verify import GraspWorld, light_execution, verify_grasps

    rng = np.random.default_rng([params.seed, 1])  # a stream of its own, apart from the sampling's
    n_decided, k = len(candidates.grasps), params.perturbations
    g = Grasps.concatenate([candidates.grasps, candidates.undecided])  # undecided ones after the decided
    clear = _clear_when_perturbed(model, pose, g, np.flatnonzero(candidates.good), params, gripper)
    good_order = rng.permutation(clear)
    bad_order = rng.permutation(np.flatnonzero(~candidates.good))
    executed = 0
    with GraspWorld(model, pose, *light_execution(params, gripper), gripper=gripper) as world:

        def run(order, perturbations, need, count):
            """Executes the grasps of `order` chunk by chunk until `need` of them had `count`
            leading successes; returns those and the ones that failed at their own pose."""
            nonlocal executed
            found, failed, start = [], [], 0
            while start < len(order) and len(found) < need:
                chunk = order[start : start + min(20, need - len(found) + 2)]  # small: stop soon after enough
                start += len(chunk)
                n = verify_grasps(
                    world,
                    g.position[chunk],
                    g.rotation[chunk],
                    perturbations,
                    params.perturb_offset,
                    params.perturb_tilt_deg,
                    rng,
                )
                executed += int(np.minimum(n + 1, perturbations + 1).sum())
                found += chunk[n == count].tolist()
                failed += chunk[n == 0].tolist()
            return found, failed

        held, failed = run(good_order, k, params.physics_good, k + 1)
        if len(held) < params.physics_good and len(candidates.undecided):
            # Undecided candidates fill what the analytic good ones left of the budget; one that
            # fails is not kept as bad (the bad class stays what looked good or clearly bad).
            undecided = np.arange(n_decided, len(g))
            open_order = rng.permutation(_clear_when_perturbed(model, pose, g, undecided, params, gripper))
            u = params.undecided_perturbations
            held += run(open_order, u, params.physics_good - len(held), u + 1)[0]
        failed += run(bad_order, 0, params.physics_bad - len(failed), 0)[0]
    keep = held[: params.physics_good] + failed[: params.physics_bad]
    good = np.arange(len(keep)) < min(len(held), params.physics_good)
    kept = g[np.array(keep, dtype=np.int64)] if keep else Grasps.empty()
    return Labels(kept, good, candidates.n_candidates, executed)


def _clear_when_perturbed(
    model: ObjectModel, pose: np.ndarray, g: Grasps, idx: np.ndarray, params: LabelParams, gripper: GripperSpec
) -> np.ndarray:
    """The grasps of idx whose open hand stays free of the object and the table along the whole
    approach at `collision_perturbations` perturbed poses (the labeller's collision test, seeded):
    a hand that hits them when a little off fails in physics with a contact before closing."""
    from .verify import perturbed

    n = params.collision_perturbations
    if n == 0 or len(idx) == 0:
        return idx
    rng = np.random.default_rng([params.seed, 3])
    pos, rot = perturbed(g.position[idx], g.rotation[idx], n, params.perturb_offset, params.perturb_tilt_deg, rng)
    hands = Grasps(pos.reshape(-1, 3), rot.reshape(-1, 3, 3), gripper.max_opening, 0.0)
    pts = _surface(model, pose, params)[0]
    free = _collision_free(pts, hands, gripper, params, 0.0, _approach_shifts(params, gripper))
    return idx[free.reshape(len(idx), n).all(1)]


def object_labels(
    model: ObjectModel, pose: np.ndarray, params: LabelParams = LabelParams(), gripper: GripperSpec = DEFAULT_GRIPPER
) -> Labels:
    """The labeller: analytic labels (label_object), judged by physics when params.physics."""
    candidates = label_object(model, pose, params, gripper)
    return verify_labels(model, pose, candidates, params, gripper) if params.physics else candidates


def physics_settings() -> dict:
    """What the physics verdicts depend on besides the labeller's own parameters (physics.py's
    constants and the evaluator's execution), for the cache key and the dataset's build_params."""
    from . import physics
    from .sim_gripper import ExecutionParams

    constants = {k: getattr(physics, k) for k in dir(physics) if k.isupper()}
    return {"physics": constants, "execution": asdict(ExecutionParams())}


def _labels_key(object_key: str, pose: np.ndarray, params: LabelParams, gripper: GripperSpec, decimals: int) -> str:
    # "grasp_npz": files before Grasps.to_npz's layout had other keys, so they are not looked up.
    blob = json.dumps(
        [
            object_key,
            np.round(pose, decimals).tolist(),
            params.to_dict(),
            gripper.to_dict(),
            physics_settings() if params.physics else None,
            LABELLER_VERSION,
            "grasp_npz",
        ]
    )
    return hashlib.sha256(blob.encode()).hexdigest()[:16]


def cache_path(spec: ObjectSpec, pose: np.ndarray, params: LabelParams, gripper: GripperSpec = DEFAULT_GRIPPER) -> Path:
    """The local cache's file of these labels (written by cached_labels)."""
    return cache_dir() / "labels" / f"{spec.name}-{_labels_key(content_key(spec), pose, params, gripper, 9)}.npz"


def store_key(spec: ObjectSpec, pose: np.ndarray, params: LabelParams, gripper: GripperSpec = DEFAULT_GRIPPER) -> str:
    """The label store's name of these labels: from the mesh's bytes (objects.content_key), not its path, and
    the resting pose to the micrometre, so a rebuild on another machine finds them."""
    return f"{spec.name}-{_labels_key(content_key(spec), pose, params, gripper, 6)}"


LABEL_FIELDS = (
    "grasp_position",
    "grasp_rotation",
    "grasp_width",
    "grasp_score",
    "grasp_good",
    "n_candidates",
    "n_executed",
)


def label_arrays(labels: Labels) -> dict[str, np.ndarray]:
    """The arrays of a cache file or a store entry (LABEL_FIELDS)."""
    arrays = labels.grasps.to_npz() | {"grasp_good": labels.good}
    return arrays | {"n_candidates": np.asarray(labels.n_candidates), "n_executed": np.asarray(labels.n_executed)}


def _labels_from(arrays, source: str) -> Labels:
    grasps = Grasps.from_npz(arrays, source=source)
    return Labels(grasps, np.asarray(arrays["grasp_good"]), int(arrays["n_candidates"]), int(arrays["n_executed"]))


# The committed labels: evaluator/data/labels, or $GDN_LABEL_STORE (export_labels writes its bundles)
LABEL_STORE = BundleStore("GDN_LABEL_STORE", "labels")


def stored_labels(
    spec: ObjectSpec, pose: np.ndarray, params: LabelParams, gripper: GripperSpec = DEFAULT_GRIPPER
) -> Labels | None:
    """These labels from the label store, or None when it lacks them."""
    found = LABEL_STORE.get(store_key(spec, pose, params, gripper))
    return None if found is None else _labels_from(*found)


def cached_labels(
    model: ObjectModel, pose: np.ndarray, params: LabelParams = LabelParams(), gripper: GripperSpec = DEFAULT_GRIPPER
) -> Labels:
    """object_labels, cached on disk per object, pose, parameters, gripper, physics settings and
    LABELLER_VERSION: from the local cache, else the committed label store, else judged now (and cached)."""
    path = cache_path(model.spec, pose, params, gripper)
    if path.exists():
        with np.load(path) as z:
            return _labels_from(z, str(path))
    stored = stored_labels(model.spec, pose, params, gripper)
    if stored is not None:
        return stored
    labels = object_labels(model, pose, params, gripper)
    savez_atomic(path, **label_arrays(labels))
    return labels
