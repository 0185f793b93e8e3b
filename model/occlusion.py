"""Space a single camera could not see, and grasps whose fingers sweep through it.

A cloud from one viewpoint says nothing about what lies behind its surfaces. In clutter that is where
a neighbour hides: in the evaluator's clutter scenes almost every contact before closing is a finger
meeting another object at a surface no posted point lies on. Given where the camera was, the space
just behind each line of sight's first surface is unknown, and a finger that sweeps through it may
meet something there; farther behind, the space is more likely empty (objects a hand can take are a
few centimetres deep), and a far finger of a grasp across an object sits there by design.

OcclusionMap bins the posted points by direction from the camera (a gnomonic projection about the
cloud's mean direction, cells of OCCLUSION_CELL radians) and keeps each cell's nearest range in a dense grid.
A query point lies `depth_behind` metres behind the first surface on its line of sight (NaN where no point was
seen in its direction: nothing is known, so nothing is claimed). `finger_sweep` samples the space the
two fingers sweep on their straight way in from the pre-grasp pose.
"""

from __future__ import annotations

import numpy as np

from .geometry import Grasps, plane_axes
from .gripper import DEFAULT_GRIPPER, PRE_GRASP_BACKOFF, GripperSpec

# rad: cells of the range map. About 2 pixels of a 640×480 camera with a 45° field of view, so a dense
# object surface fills its cells, and 3 mm at 0.7 m: a silhouette is blurred by no more than that.
OCCLUSION_CELL = 0.004
# m: behind the first surface, this much is the surface itself (depth noise, the cell's slant).
SURFACE_THICKNESS = 0.005
# m: the default band behind the first surface in which a finger may not pass (occlusion_depth).
OCCLUSION_DEPTH = 0.03
MAX_OCCLUSION_DEPTH = 0.1
# degrees: directions farther than this from the cloud's mean direction, along either image axis, are not mapped
# (a 140° field of view: wider than depth cameras see). It bounds the grid to about 1,400 × 1,400 cells.
MAX_OFF_AXIS_DEG = 70.0
MAX_OFF_AXIS = float(np.tan(np.radians(MAX_OFF_AXIS_DEG)))
SWEEP_STEP = 0.01  # m: spacing of the samples along the approach


class OcclusionMap:
    """The nearest range seen in each direction from `camera` (3,), over `points` (N, 3), same frame.

    The cells form one dense grid over the seen directions' bounding box, so a lookup is an index, not a
    search. Directions more than MAX_OFF_AXIS_DEG from the cloud's mean direction (along either image axis)
    are left out: no depth camera sees that wide, and it bounds the grid (a query there gets NaN, no claim)."""

    def __init__(self, points: np.ndarray, camera, cell: float = OCCLUSION_CELL):
        self.camera = np.asarray(camera, dtype=np.float64).reshape(3)
        self.cell = float(cell)
        rel = np.asarray(points, dtype=np.float64).reshape(-1, 3) - self.camera
        ranges = np.linalg.norm(rel, axis=1)
        rel, ranges = rel[ranges > 0], ranges[ranges > 0]
        mean = (rel / ranges[:, None]).sum(0) if len(rel) else np.array([0.0, 0.0, 1.0])
        norm = np.linalg.norm(mean)
        self.axis = mean / norm if norm > 0 else np.array([0.0, 0.0, 1.0])
        self.u, self.v = plane_axes(self.axis)
        i, j, ok = self._cells(rel)
        i, j, ranges = i[ok], j[ok], ranges[ok]
        # One cell of NaN all round, where a query outside the seen directions is sent (no claim).
        self.origin = np.array([i.min() - 1, j.min() - 1]) if len(i) else np.zeros(2, dtype=np.int64)
        shape = (i.max() - i.min() + 3, j.max() - j.min() + 3) if len(i) else (1, 1)
        self.nearest = np.full(shape, np.nan)  # NaN: nothing seen in that cell
        flat = (i - self.origin[0]) * shape[1] + (j - self.origin[1])
        order = np.lexsort((ranges, flat))  # by cell, nearest first
        flat, ranges = flat[order], ranges[order]
        first = np.r_[True, flat[1:] != flat[:-1]] if len(flat) else np.zeros(0, dtype=bool)
        self.nearest.flat[flat[first]] = ranges[first]

    def _cells(self, rel: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """Each direction's cell (i, j), and whether it lies within MAX_OFF_AXIS_DEG of the axis (so in front)."""
        forward = rel @ self.axis
        ok = forward > 1e-9
        safe = np.where(ok, forward, 1.0)
        x, y = (rel @ self.u) / safe, (rel @ self.v) / safe
        ok &= (np.abs(x) <= MAX_OFF_AXIS) & (np.abs(y) <= MAX_OFF_AXIS)
        i = np.floor(np.where(ok, x, 0.0) / self.cell).astype(np.int64)
        j = np.floor(np.where(ok, y, 0.0) / self.cell).astype(np.int64)
        return i, j, ok

    def depth_behind(self, query: np.ndarray) -> np.ndarray:
        """(…,) metres each query point (…, 3) lies behind the nearest surface seen in its direction
        (negative: in front of it, seen to be free); NaN where nothing was seen in that direction."""
        query = np.asarray(query, dtype=np.float64)
        shape = query.shape[:-1]
        rel = query.reshape(-1, 3) - self.camera
        i, j, ok = self._cells(rel)
        rows, cols = self.nearest.shape
        i = np.where(ok, np.clip(i - self.origin[0], 0, rows - 1), 0)  # off the map: to its NaN border
        j = np.where(ok, np.clip(j - self.origin[1], 0, cols - 1), 0)
        return (np.linalg.norm(rel, axis=1) - self.nearest[i, j]).reshape(shape)

    def swept_unseen(
        self,
        grasps: Grasps,
        depth: float = OCCLUSION_DEPTH,
        gripper: GripperSpec = DEFAULT_GRIPPER,
        opening: float | None = None,
    ) -> np.ndarray:
        """(M,) bool: a finger of the open hand passes, on its way in, through space from
        SURFACE_THICKNESS to `depth` behind a seen surface."""
        samples = finger_sweep(gripper, opening)  # (S, 3), grasp frame
        world = np.einsum("mij,sj->msi", grasps.rotation, samples) + grasps.position[:, None, :]
        behind = self.depth_behind(world)
        with np.errstate(invalid="ignore"):  # NaN (unseen direction) compares False: no claim
            return ((behind > SURFACE_THICKNESS) & (behind < depth)).any(axis=1)


def finger_sweep(gripper: GripperSpec = DEFAULT_GRIPPER, opening: float | None = None) -> np.ndarray:
    """(S, 3) points, grasp frame, on both fingers' inner and outer faces (three heights) over the length
    each finger travels from the pre-grasp pose, PRE_GRASP_BACKOFF behind, to the grasp."""
    boxes = gripper.boxes(opening)
    samples = []
    for name in ("left_finger", "right_finger"):
        lo, hi = boxes[name]
        xs = np.arange(hi[0], lo[0] - PRE_GRASP_BACKOFF - 1e-9, -SWEEP_STEP)  # from the tip back
        ys = np.array([lo[1], hi[1]])
        zs = np.array([lo[2], 0.0, hi[2]])
        samples.append(np.stack(np.meshgrid(xs, ys, zs, indexing="ij"), -1).reshape(-1, 3))
    return np.concatenate(samples)
