"""The one parallel-jaw gripper definition and its geometric tests (numpy, and scipy's k-d tree).

Everything that needs the gripper's shape reads it from here: ground-truth labels, C2F target
assignment, the collision filter of the service and the simulated gripper in PyBullet; so do
those that need the pre-grasp backoff (`PRE_GRASP_BACKOFF`).

Gripper body in the grasp frame (x = approach, y = closing, z = x × y; origin at the centre of
the closing region), for an opening w:

    closing region   x in [-D/2, D/2]           |y| <= w/2             |z| <= H/2
    finger (each)    x in [-D/2, D/2]           w/2 < |y| <= w/2 + T    |z| <= H/2
    palm             x in [-D/2 - P, -D/2)      |y| <= w/2 + T          |z| <= H/2

with D = finger_depth, T = finger_thickness, H = finger_height, P = palm_depth.
"""

from __future__ import annotations

import functools
from dataclasses import asdict, dataclass
from itertools import chain

import numpy as np
from scipy.spatial import cKDTree

from .geometry import Grasps


@dataclass(frozen=True)
class GripperSpec:
    # The paper's TOYO CHS2-S68 opens to 98.6 mm between the finger pads.
    max_opening: float = 0.0986
    # Length of the finger pads along the approach axis: how deep an object can sit in the hand.
    finger_depth: float = 0.04
    # Finger size across the closing direction (y) and along z.
    finger_thickness: float = 0.01
    finger_height: float = 0.02
    # Palm: the block that joins the fingers, behind the closing region.
    palm_depth: float = 0.02

    def to_dict(self) -> dict:
        return asdict(self)

    def boxes(self, opening: float | None = None) -> dict[str, tuple[np.ndarray, np.ndarray]]:
        """Axis-aligned boxes (lower, upper corners) of the body parts in the grasp frame."""
        w = self.max_opening if opening is None else float(opening)
        d, t, h, p = self.finger_depth, self.finger_thickness, self.finger_height, self.palm_depth
        return {
            "left_finger": (np.array([-d / 2, w / 2, -h / 2]), np.array([d / 2, w / 2 + t, h / 2])),
            "right_finger": (np.array([-d / 2, -w / 2 - t, -h / 2]), np.array([d / 2, -w / 2, h / 2])),
            "palm": (np.array([-d / 2 - p, -w / 2 - t, -h / 2]), np.array([-d / 2, w / 2 + t, h / 2])),
        }

    def closing_box(self, opening: float | None = None) -> tuple[np.ndarray, np.ndarray]:
        w = self.max_opening if opening is None else float(opening)
        half = np.array([self.finger_depth / 2, w / 2, self.finger_height / 2])
        return -half, half


DEFAULT_GRIPPER = GripperSpec()

# m: the pre-grasp pose lies this far behind the grasp along the approach; the hand moves straight in
# from there. The labeller checks that path for collisions and the simulated gripper drives it.
PRE_GRASP_BACKOFF = 0.05


def grasp_frame_coordinates(points: np.ndarray, grasps: Grasps) -> np.ndarray:
    """(3, M, N): the x, y and z of each of N world points in each of M grasp frames, Rᵀ (p − t).
    One matrix product (the grasp axes stacked as rows), so large batches stay fast."""
    points = np.asarray(points, dtype=np.float64).reshape(-1, 3)
    axes = grasps.rotation.transpose(2, 0, 1)  # (3, M, 3): axis k of grasp m
    offset = np.einsum("kmj,mj->km", axes, grasps.position)
    coords = (axes.reshape(-1, 3) @ points.T).reshape(3, len(grasps), len(points))
    return coords - offset[..., None]


def _in_box(coords: np.ndarray, lower: np.ndarray, upper: np.ndarray) -> np.ndarray:
    """(M, N) bool from (3, M, N) coordinates, one axis at a time (cheaper than a stacked test)."""
    inside = (coords[0] >= lower[0]) & (coords[0] <= upper[0])
    for k in (1, 2):
        inside &= coords[k] >= lower[k]
        inside &= coords[k] <= upper[k]
    return inside


# 1 M point-grasp pairs per chunk: (3, M, N) float64 stays ~24 MB; 15-25% faster than 4 M here.
def _chunks(m: int, n: int, budget: int = 1_000_000):
    step = max(1, budget // max(n, 1))
    for start in range(0, m, step):
        yield slice(start, min(m, start + step))


def in_closing_region(
    coords: np.ndarray, gripper: GripperSpec = DEFAULT_GRIPPER, opening: float | None = None
) -> np.ndarray:
    """(M, N) bool from grasp_frame_coordinates: for callers that need the coordinates too."""
    return _in_box(coords, *gripper.closing_box(opening))


def closing_region_mask(
    points: np.ndarray, grasps: Grasps, gripper: GripperSpec = DEFAULT_GRIPPER, opening: float | None = None
) -> np.ndarray:
    """(M, N) bool: point n lies in grasp m's closing region (at the given or maximum opening)."""
    out = np.zeros((len(grasps), len(points)), dtype=bool)
    for s in _chunks(len(grasps), len(points)):
        out[s] = in_closing_region(grasp_frame_coordinates(points, grasps[s]), gripper, opening)
    return out


# Spheres that stand in for a box in the k-d tree: the box is cut into cells no longer than this
# per axis (the fingers are 1 cm thick along y, and so are the palm's cells).
SPHERE_CELL = np.array([0.02, 0.01, 0.02])  # m
SLACK = 1e-9  # m: far above float64 rounding, far below any part's size


def _cell_spheres(boxes) -> tuple[np.ndarray, float, float]:
    """The boxes [(lower, upper), ...] cut into equal cells of at most SPHERE_CELL: (cell centres
    (C, 3), a radius about each centre that holds its cell, a radius each cell holds)."""
    centres, outer, inner = [], 0.0, np.inf
    for lower, upper in boxes:
        n = np.maximum(1, np.ceil((upper - lower) / SPHERE_CELL - 1e-6)).astype(int)
        size = (upper - lower) / n
        axes = [lower[k] + size[k] * (np.arange(n[k]) + 0.5) for k in range(3)]
        centres.append(np.stack(np.meshgrid(*axes, indexing="ij"), -1).reshape(-1, 3))
        outer, inner = max(outer, float(np.linalg.norm(size / 2))), min(inner, float(size.min() / 2))
    return np.concatenate(centres), outer + SLACK, inner - SLACK


@functools.lru_cache(maxsize=64)
def _body_cells(gripper: GripperSpec, opening: float | None, margin: float):
    """(the body's boxes grown by margin, their _cell_spheres): the same for every request with
    the same opening, so made once (read-only)."""
    boxes = [(lo - margin, hi + margin) for lo, hi in gripper.boxes(opening).values()]
    return boxes, _cell_spheres(boxes)


def _world(grasps: Grasps, local: np.ndarray) -> np.ndarray:
    """(M·C, 3): grasp-frame points `local` (C, 3) in the world frame, grasp-major."""
    return (grasps.position[:, None, :] + np.einsum("mij,cj->mci", grasps.rotation, local)).reshape(-1, 3)


class CloudIndex:
    """A cloud prepared for collision tests of many grasps (`collides`), built once per cloud.

    A k-d tree over the points: each box of the gripper is cut into cells of at most SPHERE_CELL;
    a point within the sphere inside a cell is a hit and no point within the spheres around the
    cells is a miss (tree queries, no coordinates). Only the grasps left undecided get the box test,
    over the points in those spheres, with a grasp's coordinates the matrix product of
    grasp_frame_coordinates (so they round alike): the answers are those of testing every point in
    every grasp frame. `region` (lower, upper corners): only the points in that box grown by
    `reach` are kept, for a caller that knows where all the grasps it will ask about lie.
    """

    def __init__(self, points: np.ndarray, region: tuple[np.ndarray, np.ndarray] | None = None, reach: float = 0.0):
        points = np.asarray(points).reshape(-1, 3)  # cropped in its own dtype (the float64 bounds compare exactly)
        if region is not None and len(points):
            lo, hi = np.asarray(region[0], dtype=np.float64) - reach, np.asarray(region[1], dtype=np.float64) + reach
            inside = (points[:, 0] >= lo[0]) & (points[:, 0] <= hi[0])
            for k in (1, 2):  # one axis at a time: cheaper than a stacked (N, 3) test
                inside &= (points[:, k] >= lo[k]) & (points[:, k] <= hi[k])
            points = points[inside]
        self.points = np.asarray(points, dtype=np.float64)
        self._tree = None

    def __len__(self) -> int:
        return len(self.points)

    @property
    def tree(self) -> cKDTree:
        if self._tree is None:  # built on first use: a cloud no grasp asks about costs nothing
            self._tree = cKDTree(self.points, balanced_tree=False, compact_nodes=False)
        return self._tree

    def _any_within(self, grasps: Grasps, local: np.ndarray, radius: float) -> np.ndarray:
        """(M,) bool: some point lies within `radius` of one of the grasp-frame points `local`."""
        if len(grasps) == 0:
            return np.zeros(0, dtype=bool)
        d, _ = self.tree.query(_world(grasps, local), k=1, distance_upper_bound=radius)
        return np.isfinite(d).reshape(len(grasps), -1).any(1)

    def _coordinates(self, grasps: Grasps, local: np.ndarray, radius: float):
        """The points within `radius` of some grasp-frame point of `local`, per grasp: (pairs' grasp
        index (P,), grasp-frame coordinates (3, P)); a point may appear more than once for a grasp."""
        near = self.tree.query_ball_point(_world(grasps, local), radius, return_sorted=False)
        counts = np.fromiter(map(len, near), dtype=np.int64, count=len(near)).reshape(len(grasps), -1).sum(1)
        point = np.fromiter(chain.from_iterable(near), dtype=np.int64, count=int(counts.sum()))
        axes = grasps.rotation.transpose(2, 0, 1)  # (3, M, 3), as in grasp_frame_coordinates
        offset = np.einsum("kmj,mj->km", axes, grasps.position)
        coords = np.empty((3, len(point)))
        ends = np.cumsum(counts)
        for m in np.flatnonzero(counts):  # one matrix product per grasp, as the dense product rounds
            s = slice(ends[m] - counts[m], ends[m])
            coords[:, s] = axes[:, m, :] @ self.points[point[s]].T
        grasp = np.repeat(np.arange(len(grasps)), counts)
        return grasp, coords - offset[:, grasp]

    def collides(
        self, grasps: Grasps, gripper: GripperSpec = DEFAULT_GRIPPER, opening: float | None = None, margin: float = 0.0
    ) -> np.ndarray:
        """(M,) bool: as gripper_collides(the points, grasps, gripper, opening, margin)."""
        return self._in_boxes(grasps, _body_cells(gripper, opening, margin))

    def _in_boxes(self, grasps: Grasps, cells) -> np.ndarray:
        """(M,) bool: some point lies in one of the boxes of `cells` (_body_cells' form) in the grasp's frame."""
        boxes, (centres, outer, inner) = cells
        out = np.zeros(len(grasps), dtype=bool)
        finite = np.flatnonzero(np.isfinite(grasps.position).all(1) & np.isfinite(grasps.rotation).all((1, 2)))
        if len(self.points) == 0 or len(finite) == 0:
            return out  # a non-finite grasp has no coordinates that lie in a box
        if len(finite) < len(grasps):
            out[finite] = self._in_boxes(grasps[finite], cells)
            return out
        if inner > 0:
            out |= self._any_within(grasps, centres, inner)  # a point well inside a box: a hit
        rest = np.flatnonzero(~out)
        undecided = rest[self._any_within(grasps[rest], centres, outer)]  # else no point near: a miss
        if len(undecided):
            grasp, coords = self._coordinates(grasps[undecided], centres, outer)
            hit = np.zeros(len(grasp), dtype=bool)
            for lo, hi in boxes:
                hit |= _in_box(coords, lo, hi)
            out[undecided[np.unique(grasp[hit])]] = True
        return out


def hand_corners(grasps: Grasps, gripper: GripperSpec = DEFAULT_GRIPPER) -> np.ndarray:
    """(M, 24, 3) world corners of the open hand's boxes (the lowest says how near the table it reaches)."""
    corners = []
    for lo, hi in gripper.boxes().values():
        for mask in np.ndindex(2, 2, 2):
            corners.append(np.where(np.array(mask, dtype=bool), hi, lo))
    local = np.array(corners)  # (24, 3)
    return local @ grasps.rotation.transpose(0, 2, 1) + grasps.position[:, None, :]


def hand_hull(gripper: GripperSpec = DEFAULT_GRIPPER, opening: float | None = None, sweep: float = 0.0):
    """(lower, upper) corners, grasp frame, of the one box that holds the open hand's fingers, palm and the
    closing region between the fingers, swept `sweep` back along the approach (its way in from a pre-grasp
    pose that far behind)."""
    parts = [*gripper.boxes(opening).values(), gripper.closing_box(opening)]
    lower, upper = np.min([lo for lo, _ in parts], 0), np.max([hi for _, hi in parts], 0)
    lower[0] -= sweep
    return lower, upper


def hull_enters_boxes(grasps: Grasps, boxes, lower: np.ndarray, upper: np.ndarray) -> np.ndarray:
    """(M,) bool: the grasp-frame box (lower, upper), placed at each grasp, overlaps one of the world-axis-aligned
    `boxes` [(lower, upper), ...] (touching counts). Exact for solids, whatever the points: the separating-axis
    test of two boxes (the 3 world axes, the grasp's 3 axes and their 9 cross products)."""
    out = np.zeros(len(grasps), dtype=bool)
    if len(grasps) == 0 or len(boxes) == 0:
        return out
    lower, upper = np.asarray(lower, dtype=np.float64), np.asarray(upper, dtype=np.float64)
    axes = grasps.rotation  # (M, 3, 3): column j is the grasp's axis j
    half = (upper - lower) / 2
    centre = grasps.position + axes @ ((upper + lower) / 2)  # (M, 3)
    world = np.eye(3)
    crosses = np.cross(world[None, :, None, :], axes.transpose(0, 2, 1)[:, None, :, :]).reshape(len(grasps), 9, 3)
    candidates = np.concatenate([np.broadcast_to(world, (len(grasps), 3, 3)), axes.transpose(0, 2, 1), crosses], 1)
    # Each axis L (M, 15, 3): the hull's radius along it, sum_j half_j |L . axis_j|.
    hull_radius = np.abs(candidates @ axes) @ half  # (M, 15)
    for lo, hi in boxes:
        lo, hi = np.asarray(lo, dtype=np.float64), np.asarray(hi, dtype=np.float64)
        box_radius = np.abs(candidates) @ ((hi - lo) / 2)  # (M, 15)
        gap = np.abs(np.einsum("mli,mi->ml", candidates, (hi + lo) / 2 - centre))
        # A near-zero cross product (parallel axes) gives 0 > 0: never a false separation.
        out |= ~(gap > hull_radius + box_radius + SLACK).any(1)
    return out


def body_reach(gripper: GripperSpec = DEFAULT_GRIPPER, opening: float | None = None, margin: float = 0.0) -> float:
    """A distance per axis from a grasp's position beyond which no point can touch its body: the
    `reach` for CloudIndex's `region`."""
    boxes = gripper.boxes(opening).values()
    return max(float(np.linalg.norm(np.maximum(np.abs(lo), np.abs(hi)))) for lo, hi in boxes) + abs(margin) * 2 + SLACK


def gripper_collides(
    points: np.ndarray,
    grasps: Grasps,
    gripper: GripperSpec = DEFAULT_GRIPPER,
    opening: float | None = None,
    margin: float = 0.0,
) -> np.ndarray:
    """(M,) bool: the open gripper's fingers or palm contain any point (boxes grown by margin).
    For several grasp sets on one cloud, build one CloudIndex and call its `collides`."""
    where = grasps.position[np.isfinite(grasps.position).all(1)]
    if len(where) == 0:
        return np.zeros(len(grasps), dtype=bool)  # a non-finite grasp has no coordinates in a box
    reach = body_reach(gripper, opening, margin)
    return CloudIndex(points, (where.min(0), where.max(0)), reach).collides(grasps, gripper, opening, margin)


def _closing_regions(points: np.ndarray, grasps: Grasps, gripper: GripperSpec):
    """Yields (slice of grasps, their grasp-frame coordinates of the nearby points (3, m, n), which of those lie in
    the closing region at full opening (m, n)) for the grasps a chunk at a time.

    The coordinates are grasp_frame_coordinates' (same rounding), taken one grasp at a time: a
    (3, 3) × (3, N) product stays on one BLAS thread, where the stacked product of many grasps
    spreads over threads that a busy machine makes wait (tens of ms instead of one)."""
    lower, upper = gripper.closing_box()
    points = np.asarray(points, dtype=np.float64).reshape(-1, 3)
    # Only the points within reach of some grasp can lie in a closing region.
    lo, hi = (
        grasps.position.min(0) - np.linalg.norm(upper) - SLACK,
        grasps.position.max(0) + np.linalg.norm(upper) + SLACK,
    )
    inside = (points[:, 0] >= lo[0]) & (points[:, 0] <= hi[0])
    for k in (1, 2):
        inside &= (points[:, k] >= lo[k]) & (points[:, k] <= hi[k])
    near = np.ascontiguousarray(points[inside].T)
    axes = grasps.rotation.transpose(2, 0, 1)  # (3, M, 3), as in grasp_frame_coordinates
    offset = np.einsum("kmj,mj->km", axes, grasps.position)
    for s in _chunks(len(grasps), near.shape[1]):
        coords = np.empty((3, s.stop - s.start, near.shape[1]))
        for m in range(s.start, s.stop):
            coords[:, m - s.start] = axes[:, m, :] @ near
        coords -= offset[:, s, None]
        yield s, coords, _in_box(coords, lower, upper)


def held_counts(points: np.ndarray, grasps: Grasps, gripper: GripperSpec = DEFAULT_GRIPPER) -> np.ndarray:
    """(M,) int: the points in each grasp's closing region at full opening, as closing_region_mask(...).sum(1)."""
    out = np.zeros(len(grasps), dtype=np.int64)
    if len(grasps) == 0 or len(points) == 0:
        return out
    for s, _, inside in _closing_regions(points, grasps, gripper):
        out[s] = inside.sum(axis=1)
    return out


def required_opening(
    points: np.ndarray, grasps: Grasps, gripper: GripperSpec = DEFAULT_GRIPPER, margin: float = 0.0
) -> np.ndarray:
    """(M,) opening each grasp needs: twice the widest |y| of the points in its closing region
    (at full opening) plus `margin` per side, capped at the maximum; the maximum when empty."""
    out = np.full(len(grasps), gripper.max_opening)
    if len(grasps) == 0 or len(points) == 0:
        return out
    for s, coords, inside in _closing_regions(points, grasps, gripper):
        half = np.where(inside, np.abs(coords[1]), -np.inf).max(axis=1, initial=-np.inf)
        out[s] = np.where(np.isfinite(half), np.minimum(2 * (half + margin), gripper.max_opening), gripper.max_opening)
    return out
