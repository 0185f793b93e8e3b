"""How square each finger would meet the surface it closes on, estimated from the posted points.

A parallel hand holds what it squeezes only where the surface under each pad faces the pad within the
friction cone: at mu 0.5 the contact normal may lean at most atan(0.5) = 26.6 degrees off the closing
axis. Beyond that the squeeze pushes the object out of the hand (off-centre on a round body, on a
cone's slope, on a rim's corner) and it stays on the table when the hand lifts. In the simulated
clutter scenes this is most drops: the contacts of a dropped grasp lean past the cone, those of a held
one almost never do (scripts/replay_clutter.py measures both).

For each grasp and each finger, the points between the open fingers that the closing finger meets first
are those within CONTACT_BAND of the extreme y (along the closing axis) on its side. The side is judged
only where the seen surface goes on outwards from there: a point next to the pad (within NORMAL_RADIUS
of its footprint) lies between OUTWARD_SEEN and NORMAL_RADIUS farther out along the closing axis. Then
the finger lands on a slope that widens beyond it, and the slope was seen. Where nothing seen lies
beyond (a face square to the pad, or the rim of what one view saw, with a face nobody saw behind it),
nothing is known against the grasp. A point's surface normal is the axis of least spread of its
neighbours within NORMAL_RADIUS. The points are the objects' (the detector gives the workspace crop less
the keep-out boxes): a table seen densely beside a thin object would tilt its edge normals past the cone
and, lying beyond the edge, make a side judged that the object's own points leave unjudged. A seen
surface nearly parallel to the closing axis (|cos| below SLIDING_COS) is not where the finger lands: the
pad slides along it (a box's top face, where the pad's edge crosses it) and meets whatever lies beyond,
unseen. A judged finger's alignment is the median |cos| between the closing axis and the normals of its
other contacts.
"""

from __future__ import annotations

import numpy as np
from scipy.spatial import cKDTree

from .geometry import Grasps
from .gripper import DEFAULT_GRIPPER, GripperSpec, grasp_frame_coordinates

CONTACT_BAND = 0.002  # m: points this close to a side's extreme y are where its finger lands
NORMAL_RADIUS = 0.008  # m: the neighbourhood a normal is fitted to (a finger pad is 20 mm tall)
NORMAL_NEIGHBOURS = 16  # at most this many nearest neighbours within NORMAL_RADIUS fit a normal
MIN_NEIGHBOURS = 6  # fewer fit no plane: the point is not judged
OUTWARD_SEEN = 0.002  # m: the seen surface must reach this far beyond the first contact to be judged
SLIDING_COS = 0.5  # a surface more than 60 degrees off square to the pad: the finger slides along it
GRASP_BLOCK = 64  # grasps per (3, grasps, points) coordinate block
# The simulated (and a typical rubber-padded) finger's friction against household goods is mu 0.5: a
# contact normal within atan(0.5) = 26.6 degrees of the closing axis holds.
MIN_PAD_COS = float(np.cos(np.arctan(0.5)))


class SurfaceNormals:
    """Unit normals (sign arbitrary) of a cloud's points, fitted on demand and kept: NaN where fewer than
    MIN_NEIGHBOURS points lie within NORMAL_RADIUS."""

    def __init__(self, points: np.ndarray, radius: float = NORMAL_RADIUS):
        self.points, self.radius = points, radius
        self.tree = cKDTree(points)
        self.normals = np.full(points.shape, np.nan)
        self.fitted = np.zeros(len(points), dtype=bool)

    def __getitem__(self, idx: np.ndarray) -> np.ndarray:
        todo = np.unique(idx[~self.fitted[idx]])
        if len(todo):
            k = min(NORMAL_NEIGHBOURS, len(self.points))
            dist, nb = self.tree.query(self.points[todo], k=k, distance_upper_bound=self.radius)
            dist, nb = dist.reshape(len(todo), k), nb.reshape(len(todo), k)
            found = np.isfinite(dist)
            enough = found.sum(1) >= MIN_NEIGHBOURS
            nb = np.where(found, nb, todo[:, None])  # a missing neighbour counts as the point itself ...
            weight = found[..., None].astype(float)  # ... with no weight
            local = self.points[nb] * weight
            mean = local.sum(1) / np.maximum(weight.sum(1), 1)
            spread = (self.points[nb] - mean[:, None]) * weight
            axes = np.linalg.eigh(np.einsum("kni,knj->kij", spread, spread))[1]
            self.normals[todo] = np.where(enough[:, None], axes[:, :, 0], np.nan)  # the axis of least spread
            self.fitted[todo] = True
        return self.normals[idx]


def pad_alignment(
    points: np.ndarray,
    grasps: Grasps,
    gripper: GripperSpec = DEFAULT_GRIPPER,
    opening: float | None = None,
    normals: SurfaceNormals | None = None,
    band: float = CONTACT_BAND,
    outward: float = OUTWARD_SEEN,
    sliding: float = SLIDING_COS,
) -> np.ndarray:
    """(G, 2) median |cos| between the closing axis and the surface normals where each finger (+y, -y)
    lands; NaN where a side is not judged. `normals`: the cloud's SurfaceNormals, if they exist."""
    points = np.asarray(points, dtype=np.float64).reshape(-1, 3)
    out = np.full((len(grasps), 2), np.nan)
    if not len(points) or not len(grasps):
        return out
    normals = SurfaceNormals(points) if normals is None else normals
    radius = normals.radius
    upper = gripper.closing_box(opening)[1]
    reach = float(np.linalg.norm(upper)) + radius  # the closing box's circumsphere and its neighbours
    near = np.flatnonzero(
        np.all((points >= grasps.position.min(0) - reach) & (points <= grasps.position.max(0) + reach), axis=1)
    )
    if not len(near):
        return out
    for start in range(0, len(grasps), GRASP_BLOCK):
        block = grasps[start : start + GRASP_BLOCK]
        x, y, z = grasp_frame_coordinates(points[near], block)  # each (grasps, points)
        beside = (np.abs(x) <= upper[0] + radius) & (np.abs(z) <= upper[2] + radius)  # next to a pad
        inside = (np.abs(x) <= upper[0]) & (np.abs(z) <= upper[2]) & (np.abs(y) <= upper[1])
        for side, sign in enumerate((1.0, -1.0)):
            s = sign * y  # outwards along this finger's closing direction
            first = np.where(inside, s, -np.inf).max(1, keepdims=True)
            beyond = beside & (s > first + outward) & (s <= first + radius)
            judged = np.flatnonzero(inside.any(1) & beyond.any(1))
            for g in judged:
                contacts = near[inside[g] & (s[g] >= first[g] - band)]
                cos = np.abs(normals[contacts] @ block.rotation[g][:, 1])
                cos = cos[np.isfinite(cos) & (cos >= sliding)]
                if len(cos):
                    out[start + g, side] = float(np.median(cos))
    return out


class PadCheck:
    """The antipodal test of a posted cloud (its normals fitted once, as needed): `misaligned` marks the
    grasps where a judged finger would land on a surface leaning beyond the friction cone."""

    def __init__(self, points: np.ndarray, min_cos: float = MIN_PAD_COS):
        self.points = np.asarray(points, dtype=np.float64).reshape(-1, 3)
        self.normals = SurfaceNormals(self.points) if len(self.points) else None
        self.min_cos = min_cos

    def misaligned(self, grasps: Grasps, gripper: GripperSpec = DEFAULT_GRIPPER, opening=None) -> np.ndarray:
        if self.normals is None:
            return np.zeros(len(grasps), dtype=bool)
        alignment = pad_alignment(self.points, grasps, gripper, opening, normals=self.normals)
        return (np.nan_to_num(alignment, nan=1.0) < self.min_cos).any(axis=1)
