"""The side of a grasped object one camera did not see, guessed by symmetry.

From one viewpoint the far half of a can, a mug or a lying cylinder is missing from the cloud, and a
grasp that fits the seen half may put its far finger inside the unseen one. Most things a hand picks
up are roughly symmetric about some plane behind their seen surface (a cylinder about a plane through its
axis, a box about its middle), as the mirroring shape completion of Bohg et al. (ICRA 2011) assumes.

In clutter the objects touch, and a cloud does not split into objects by gaps. So the guess is made per
grasp, of what lies between and around its open fingers (the closing region grown by REGION_GROWTH: one
object, or the touching parts of a few):
1. the mirror plane's normal is the horizontal line of sight turned about the vertical by each of
   PLANE_HEADINGS_DEG (a lying cylinder is symmetric about the vertical plane through its axis, whichever
   way it lies), and for each also that normal leant onto the line of sight (seen from above, a lying
   can's hidden half is its underside). Each normal's planes are placed from the points' centroid
   outwards in PLANE_STEP steps, and judged by their mirror image: a plane that puts more than
   MAX_SEEN_FREE of the moved points where the camera saw free space (in front of the first surface along
   their line of sight, or below the lowest object point, where the objects rest) is out; of the rest,
   the normal whose best plane puts the largest share in space the camera could not see wins, and of its
   planes the nearest within NEAR_BEST of that share (past the plane of symmetry the share falls slowly,
   so the best share alone lies too far out). Visibility decides: a standing cylinder's plane lands near
   its axis, a cup's whose inner far wall is seen, in its middle;
2. the mirrored points that lie behind a seen surface (more than SURFACE_THICKNESS) are the guess.
   Directions in which nothing was seen get no guess.
A grasp whose open hand holds a guessed point is refused (with no clearance added: the guess lies a few
millimetres inside the far side it stands for, as the plane steps and NEAR_BEST place it). It only ever
adds occupied space where nothing was seen: a grasp may be lost, none is gained.
"""

from __future__ import annotations

import numpy as np

from .geometry import Grasps
from .gripper import DEFAULT_GRIPPER, GripperSpec, grasp_frame_coordinates, gripper_collides
from .occlusion import SURFACE_THICKNESS, OcclusionMap

VOXEL = 0.003  # m: points are thinned to one per voxel first (the guess needs no more; it bounds the cost)
SEARCH_VOXEL = 0.0045  # m: and to one per voxel of this to judge the mirror planes, most of the cost
# m: the region mirrored is the closing region grown by this beyond the fingertips and to either side of the
# fingers' width: a slab one finger wide holds too little of a round body for its symmetry to show.
REGION_GROWTH = 0.03
MIN_POINTS = 10  # thinned points in that region: fewer is a speck (a handle's tip, noise), no guess
PLANE_STEP = 0.003  # m: the mirror plane is searched in these steps along the line of sight
MAX_PLANE_SEARCH = 0.1  # m: beyond the centroid; the hand opens to 98.6 mm
# degrees: the mirror plane's normal from the horizontal line of sight. A lying cylinder is symmetric about the
# vertical plane through its axis, whichever way it lies; a normal square to the line of sight would show nothing.
PLANE_HEADINGS_DEG = (-60.0, -30.0, 0.0, 30.0, 60.0)
NEAR_BEST = 0.9  # see mirror_guess
MAX_SEEN_FREE = 0.02  # share of moved points allowed where the camera saw free space (noise, thin rims)


def thin(points: np.ndarray, voxel: float = VOXEL) -> np.ndarray:
    """One point (the first) per voxel of `voxel` metres."""
    if not len(points):
        return points
    keys = np.floor(points / voxel).astype(np.int64)
    _, first = np.unique(keys, axis=0, return_index=True)
    return points[np.sort(first)]


def mirror_guess(points: np.ndarray, camera, up, occlusion: OcclusionMap, floor: float | None = None) -> np.ndarray:
    """(G, 3) guessed points of the unseen side of `points` (K, 3), one object's or a few touching ones',
    seen from `camera` (3,); `up` (unit) is opposite to gravity; `occlusion` maps what the camera saw. An
    image point below `floor` (along `up`; default: the lowest of `points`) counts as one seen free: the
    objects rest on what lies under their lowest seen point."""
    if len(points) < MIN_POINTS:  # a speck
        return np.zeros((0, 3))
    floor = float((points @ up).min()) if floor is None else float(floor)
    sight = points.mean(0) - camera
    view = sight - (sight @ up) * up  # the horizontal line of sight
    if np.linalg.norm(view) < 1e-6 * max(np.linalg.norm(sight), 1e-9):  # from straight above (or inside): no side
        return np.zeros((0, 3))  # lies behind another
    sight /= np.linalg.norm(sight)
    view /= np.linalg.norm(view)
    side = np.cross(up, view)
    offsets = np.arange(0.0, MAX_PLANE_SEARCH, PLANE_STEP)
    coarse = thin(points, SEARCH_VOXEL)  # the planes are judged on fewer points
    best, best_share = None, 0.0  # (normal, plane depth) of the normal whose planes show the most
    turned = [np.cos(h) * view + np.sin(h) * side for h in np.radians(PLANE_HEADINGS_DEG)]  # away from the camera
    # Each heading's vertical plane (things seen from the side), then each one's plane square to the line of sight
    # turned as much (a lying can seen from above hides its underside).
    normals = turned + [(sight @ view) * t + (sight @ up) * up for t in turned]
    for normal in normals:
        normal = normal / np.linalg.norm(normal)
        depth = (coarse - camera) @ normal
        planes = depth.mean() + offsets
        moved, hidden, seen_free = _mirrored(coarse, camera, normal, planes, occlusion, up, floor)[1:]
        share = np.where(
            seen_free.sum(1) <= MAX_SEEN_FREE * moved.sum(1), hidden.sum(1) / np.maximum(moved.sum(1), 1), 0.0
        )
        if share.max() > best_share:
            # Past the plane of symmetry the image moves into the unseen space as well, so the share grows
            # slowly beyond it: the nearest plane within NEAR_BEST of this normal's best, not the best itself.
            best, best_share = (normal, planes[int(np.argmax(share >= NEAR_BEST * share.max()))]), share.max()
    if best is None:
        return np.zeros((0, 3))
    images, _, hidden, _ = _mirrored(points, camera, best[0], np.array([best[1]]), occlusion, up, floor)
    return images[0][hidden[0]]


def _mirrored(points, camera, normal, planes, occlusion: OcclusionMap, up, floor):
    """`points` (K, 3) mirrored about each plane (normal · (x − camera) = plane, for each of `planes` (P,)):
    (images (P, K, 3), moved, hidden, seen_free (P, K) bool). Moved: it moved more than SURFACE_THICKNESS
    (a point that lands on itself says nothing); hidden: moved, behind a seen surface and above `floor`;
    seen_free: moved, and in front of the first surface seen along its line of sight, or below `floor`."""
    depth = (points - camera) @ normal
    shift = 2.0 * (planes[:, None] - depth)
    images = points + shift[..., None] * normal
    behind = occlusion.depth_behind(images)
    moved = np.abs(shift) > SURFACE_THICKNESS
    below = images @ up < floor - SURFACE_THICKNESS
    with np.errstate(invalid="ignore"):  # NaN: nothing seen that way, so no claim either way
        hidden = (behind > SURFACE_THICKNESS) & moved & ~below
        seen_free = ((behind < -SURFACE_THICKNESS) | below) & moved
    return images, moved, hidden, seen_free


class HiddenSides:
    """The guess of `mirror_guess` for each grasp's closing region, over the object points `objects` (N, 3)
    of a cloud seen from `camera`; `occlusion` is the whole posted cloud's map (a neighbour or the table
    hides too)."""

    def __init__(self, objects: np.ndarray, camera, occlusion: OcclusionMap, up=(0.0, 0.0, 1.0)):
        self.points = thin(np.asarray(objects, dtype=np.float64).reshape(-1, 3))
        self.camera = np.asarray(camera, dtype=np.float64).reshape(3)
        up = np.asarray(up, dtype=np.float64).reshape(3)
        self.up = up / np.linalg.norm(up)
        self.occlusion = occlusion
        self.floor = float((self.points @ self.up).min()) if len(self.points) else 0.0  # what the objects rest on

    def guesses(self, grasps: Grasps, gripper: GripperSpec = DEFAULT_GRIPPER, opening=None) -> list[np.ndarray]:
        """Each grasp's guessed points: the unseen side of what lies between its fingers at `opening`
        (the closing region, grown by REGION_GROWTH beyond the tips and across the fingers' width)."""
        lower, upper = gripper.closing_box(opening)
        upper = upper + [REGION_GROWTH, 0.0, REGION_GROWTH]
        lower = lower - [0.0, 0.0, REGION_GROWTH]
        coords = grasp_frame_coordinates(self.points, grasps)  # (3, M, N)
        inside = np.all((coords >= lower[:, None, None]) & (coords <= upper[:, None, None]), axis=0)
        return [mirror_guess(self.points[row], self.camera, self.up, self.occlusion, self.floor) for row in inside]

    def collides(
        self, grasps: Grasps, gripper: GripperSpec = DEFAULT_GRIPPER, opening=None, margin: float = 0.0
    ) -> np.ndarray:
        """(M,) bool: the open hand (boxes grown by `margin`) holds a point of the grasp's own guess."""
        out = np.zeros(len(grasps), dtype=bool)
        for m, guess in enumerate(self.guesses(grasps, gripper, opening)):
            if len(guess):
                out[m] = gripper_collides(guess, grasps[m : m + 1], gripper, opening, margin)[0]
        return out
